"""Fusion of semantic (DINOv2) and geometric (Fourier) patch tokens into the visual tokens F_v.

Modes, all with one signature (F_s, F_g, v) -> (tokens, key_valid):
* gated (paper eqs. 2-3): gamma_i = sigmoid(w^T [F_s^i; F_g^i; v_i] + b), F_v^i = F_s^i + gamma_i
  F_g^i, with w in R^(2d+1) and b in R: 2d + 2 parameters.
* addition: F_s + F_g.
* concatenation: F_s and F_g side by side as 2N tokens (the decoder attends over twice the keys);
  geometric tokens of patches without any valid depth are marked invalid keys.
* none: F_s alone (the no-geometry ablation).
"""

from __future__ import annotations

import torch
from torch import nn

MODES = ("gated", "addition", "concatenation", "none")


def _all_valid(tokens: torch.Tensor) -> torch.Tensor:
    return torch.ones(tokens.shape[:-1], dtype=torch.bool, device=tokens.device)


class GatedFusion(nn.Module):
    """Reliability-aware per-token scalar gate (paper eqs. 2-3)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gate = nn.Linear(2 * dim + 1, 1)
        # gamma starts at 0.5 for every token: geometry half-injected until the gate learns.
        nn.init.zeros_(self.gate.weight)
        nn.init.zeros_(self.gate.bias)

    def gamma(
        self, semantic: torch.Tensor, geometric: torch.Tensor, valid_ratio: torch.Tensor
    ) -> torch.Tensor:
        """(..., N) gate values in [0, 1]."""
        v = valid_ratio[..., None].to(semantic.dtype)
        return torch.sigmoid(self.gate(torch.cat((semantic, geometric, v), dim=-1))).squeeze(-1)

    def forward(
        self, semantic: torch.Tensor, geometric: torch.Tensor, valid_ratio: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        gamma = self.gamma(semantic, geometric, valid_ratio)
        return semantic + gamma[..., None] * geometric, _all_valid(semantic)


class AdditionFusion(nn.Module):
    def forward(
        self, semantic: torch.Tensor, geometric: torch.Tensor, valid_ratio: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return semantic + geometric, _all_valid(semantic)


class ConcatenationFusion(nn.Module):
    def forward(
        self, semantic: torch.Tensor, geometric: torch.Tensor, valid_ratio: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        key_valid = torch.cat((_all_valid(semantic), valid_ratio > 0), dim=-1)
        return torch.cat((semantic, geometric), dim=-2), key_valid


class SemanticOnly(nn.Module):
    def forward(
        self,
        semantic: torch.Tensor,
        geometric: torch.Tensor | None,
        valid_ratio: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return semantic, _all_valid(semantic)


def make_fusion(mode: str, dim: int) -> nn.Module:
    """The fusion module of `mode` (one of MODES) at token width `dim`."""
    if mode == "gated":
        return GatedFusion(dim)
    if mode == "addition":
        return AdditionFusion()
    if mode == "concatenation":
        return ConcatenationFusion()
    if mode == "none":
        return SemanticOnly()
    raise ValueError(f"fusion mode must be one of {MODES}, got {mode!r}")

