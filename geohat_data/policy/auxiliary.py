"""The auxiliary head: low-dim targets (e.g. the object position in the base frame) predicted
from the fused visual tokens by one learned query's attention, trained beside the diffusion loss.

Not in the paper. It gives the encoder a direct signal for what its targets locate: with a
randomly initialized ViT and a cube a few pixels wide, a policy trained on the diffusion loss
alone was at 7 %, against 28 % with the cube's pose in its state (docs/learning_experiments.md,
E7 and E8).
"""

from __future__ import annotations

import torch
from torch import nn


class AuxiliaryHead(nn.Module):
    """(B, N, d) tokens and their (B, N) key validity -> (B, out_dim) predictions."""

    def __init__(self, dim: int, out_dim: int, num_heads: int) -> None:
        super().__init__()
        if out_dim < 1:
            raise ValueError(f"AuxiliaryHead needs out_dim >= 1, got {out_dim}")
        self.query = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, out_dim))

    def forward(self, tokens: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
        mask = None
        if key_valid is not None and not bool(key_valid.all()):
            mask = ~key_valid.bool()
            # A sample with no valid key would attend to nothing (NaN): let it see all of them.
            mask[mask.all(dim=1)] = False
        query = self.query.expand(tokens.shape[0], -1, -1).to(tokens.dtype)
        pooled, _ = self.attn(query, tokens, tokens, key_padding_mask=mask, need_weights=False)
        return self.mlp(self.norm(pooled[:, 0]))
