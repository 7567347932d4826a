"""Hybrid whole-body action decoder: denoises arm and base action chunks given the visual tokens.

Tokens (paper eqs. 5-6): z_i^arm = phi_arm(A_i^arm) + e_i^temp + e^arm, z_i^base likewise,
interleaved [a_1, b_1, a_2, b_2, ...]. Each block: AdaLN FFN -> query-level Top-K
cross-attention over the visual tokens (eqs. 8-9; per query and head, mask-based, ANDed with
key validity) -> self-attention under M_ij = 1[ceil(i/2) >= ceil(j/2)] (eq. 10) -> AdaLN FFN.
Condition c = phi_t(k) + phi_s(S_t) (eq. 7). Separate output heads for arm and base.

Action representations (the paper's ablation), one switch:
* hybrid: the above.
* single_stream: one token per step from the concatenated [arm; base] action, causal over steps,
  one input projection and one head.
* ordered_stream: interleaved [b_1, a_1, b_2, a_2, ...] under a strictly causal token mask, so
  the arm at step i is conditioned on the base at steps <= i but not the reverse (WB-VIMA's
  base-then-arm ordering).

`prepare` computes everything that does not depend on the noisy actions or the diffusion step
(per-block cross-attention keys/values, the state embedding) once per observation; `denoise`
runs one denoising step from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch's conventional alias)
from torch import nn

REPRESENTATIONS = ("hybrid", "single_stream", "ordered_stream")


# ---------------------------------------------------------------------------- attention masks
def timestep_block_mask(
    horizon: int, tokens_per_step: int = 2, *, within_step: str = "all"
) -> torch.Tensor:
    """(L, L) bool attention mask, True = query i may attend to key j, L = horizon * tokens_per_step.

    Token i belongs to step i // tokens_per_step (0-based). Across steps attention is causal;
    within a step it is bidirectional (`within_step="all"`, the paper's
    M_ij = 1[ceil(i/2) >= ceil(j/2)] with 1-based i, j) or causal (`"causal"`).
    """
    idx = torch.arange(horizon * tokens_per_step)
    step = idx // tokens_per_step
    earlier = step[None, :] < step[:, None]
    same = step[None, :] == step[:, None]
    if within_step == "all":
        return earlier | same
    if within_step == "causal":
        return earlier | (same & (idx[None, :] <= idx[:, None]))
    raise ValueError(f"within_step must be 'all' or 'causal', got {within_step!r}")


def action_self_mask(representation: str, horizon: int) -> torch.Tensor:
    """The self-attention mask of an action representation (see the module docstring)."""
    if representation == "hybrid":
        return timestep_block_mask(horizon, 2, within_step="all")
    if representation == "ordered_stream":
        return timestep_block_mask(horizon, 2, within_step="causal")
    if representation == "single_stream":
        return timestep_block_mask(horizon, 1)
    raise ValueError(
        f"action_representation must be one of {REPRESENTATIONS}, got {representation!r}"
    )


def topk_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    top_k: int | None,
    key_valid: torch.Tensor | None = None,
    dropout_p: float = 0.0,
) -> torch.Tensor:
    """Attention where each query (and head) attends only to its top_k highest-scoring valid keys.

    Args:
        q: (B, h, Q, dh); k, v: (B, h, N, dh).
        top_k: keys kept per query; None or >= N is full attention over the valid keys.
        key_valid: (B, N) bool, False keys are never attended (a query needs >= 1 valid key).

    The selection is a boolean mask for F.scaled_dot_product_attention (no gathered copies of
    K/V: memory stays O(B h Q N) bools); gradients flow through the kept scores as in the
    gather formulation, the choice of indices is not differentiated.
    """
    N = k.shape[-2]
    valid = None if key_valid is None else key_valid[:, None, None, :]
    if top_k is None or top_k >= N:
        mask = valid
    else:
        with torch.no_grad():
            # Unscaled: 1 / sqrt(dh) does not change which keys rank highest.
            scores = q @ k.transpose(-2, -1)
            if valid is not None:
                scores = scores.masked_fill(~valid, float("-inf"))
            mask = _topk_mask(scores, top_k)
            if valid is not None:
                # top_k may exceed a row's valid keys: the selection then includes -inf ones.
                mask &= valid
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout_p)


def _topk_mask(scores: torch.Tensor, top_k: int) -> torch.Tensor:
    """Bool mask of each row's `top_k` highest scores (last dim).

    On CPU (float32 / float64) the row's k-th largest score comes from numpy's introselect
    (`np.partition`) and the mask is `scores >= it`: ~3x faster than `torch.topk` for the
    decoder's (B, h, Q, N) scores on one core. It equals the topk mask unless a row holds ties at
    its k-th value, where every tied key is kept (topk would keep an arbitrary subset of them).
    """
    N = scores.shape[-1]
    if scores.device.type == "cpu" and scores.dtype in (torch.float32, torch.float64):
        s = scores.detach().contiguous()
        kth = np.partition(s.numpy(), N - top_k, axis=-1)[..., N - top_k : N - top_k + 1]
        return s >= torch.from_numpy(kth)
    idx = scores.topk(top_k, dim=-1, sorted=False).indices
    return torch.zeros_like(scores, dtype=torch.bool).scatter_(-1, idx, True)


# -------------------------------------------------------------------------------- layers
def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN: x * (1 + scale) + shift, with (B, d) modulation broadcast over tokens."""
    return x * (1 + scale[:, None]) + shift[:, None]


class TimestepEmbedder(nn.Module):
    """Diffusion step k -> d: sinusoidal features (as DiT) then a two-layer MLP."""

    def __init__(self, dim: int, freq_dim: int = 256, max_period: float = 10000.0) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.max_period = max_period
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def sinusoidal(self, t: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(
            -math.log(self.max_period)
            * torch.arange(half, device=t.device, dtype=torch.float32)
            / half
        )
        args = t.float()[:, None] * freqs[None]
        emb = torch.cat((torch.cos(args), torch.sin(args)), dim=-1)
        if self.freq_dim % 2:
            emb = F.pad(emb, (0, 1))
        return emb

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        emb = self.sinusoidal(t)
        return self.mlp(emb.to(self.mlp[0].weight.dtype))


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.act(self.fc1(x))))


class TopKCrossAttention(nn.Module):
    """Action queries over visual keys; `kv` is separate so it can be computed once per observation."""

    def __init__(self, dim: int, num_heads: int, top_k: int | None, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.top_k = top_k
        self.dropout = dropout
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        return x.reshape(B, N, self.num_heads, C // self.num_heads).transpose(1, 2)

    def kv(self, visual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, d) visual tokens -> keys and values, each (B, h, N, d / h)."""
        return self._heads(self.k_proj(visual)), self._heads(self.v_proj(visual))

    def forward(
        self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], key_valid: torch.Tensor | None
    ) -> torch.Tensor:
        B, L, C = x.shape
        q = self._heads(self.q_proj(x))
        out = topk_attention(
            q, kv[0], kv[1], self.top_k, key_valid, self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).reshape(B, L, C))


class MaskedSelfAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out_proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, L, C = x.shape
        qkv = self.qkv(x).reshape(B, L, 3, self.num_heads, C // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).reshape(B, L, C))


class DecoderBlock(nn.Module):
    """AdaLN FFN -> Top-K cross-attention -> masked self-attention -> AdaLN FFN."""

    def __init__(
        self, dim: int, num_heads: int, mlp_ratio: float, top_k: int | None, dropout: float
    ) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        # The AdaLN norms carry no affine parameters: the condition provides scale and shift.
        self.norm_ff1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ff1 = FeedForward(dim, hidden, dropout)
        self.norm_cross = nn.LayerNorm(dim, eps=1e-6)
        self.cross_attn = TopKCrossAttention(dim, num_heads, top_k, dropout)
        self.norm_self = nn.LayerNorm(dim, eps=1e-6)
        self.self_attn = MaskedSelfAttention(dim, num_heads, dropout)
        self.norm_ff2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ff2 = FeedForward(dim, hidden, dropout)
        # shift, scale, gate for each of the two FFNs.
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        kv: tuple[torch.Tensor, torch.Tensor],
        key_valid: torch.Tensor | None,
        self_mask: torch.Tensor,
    ) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = self.adaln(c).chunk(6, dim=-1)
        x = x + g1[:, None] * self.ff1(modulate(self.norm_ff1(x), sh1, sc1))
        x = x + self.cross_attn(self.norm_cross(x), kv, key_valid)
        x = x + self.self_attn(self.norm_self(x), self_mask)
        return x + g2[:, None] * self.ff2(modulate(self.norm_ff2(x), sh2, sc2))


@dataclass
class DecoderContext:
    """What the decoder needs from one observation, reused across denoising steps."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]
    key_valid: torch.Tensor | None
    state_emb: torch.Tensor


# ------------------------------------------------------------------------------- decoder
class HybridWholeBodyDecoder(nn.Module):
    """Predicts clean (or noise, per the diffusion config) arm and base chunks.

    Args:
        dim: d. arm_dim, base_dim: action subspace sizes. state_dim: proprio size.
        horizon: h, steps per chunk.
        num_blocks, num_heads, mlp_ratio, top_k, dropout: per the config.
        representation: "hybrid", "single_stream" or "ordered_stream".
        state_hidden_dim: hidden width of phi_s. timestep_freq_dim: sinusoidal size of phi_t.
    """

    def __init__(
        self,
        dim: int,
        arm_dim: int,
        base_dim: int,
        state_dim: int,
        horizon: int,
        *,
        num_blocks: int = 24,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        top_k: int | None = 64,
        representation: str = "hybrid",
        state_hidden_dim: int = 2048,
        timestep_freq_dim: int = 256,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if representation not in REPRESENTATIONS:
            raise ValueError(
                f"representation must be one of {REPRESENTATIONS}, got {representation!r}"
            )
        self.dim = dim
        self.arm_dim = arm_dim
        self.base_dim = base_dim
        self.horizon = horizon
        self.representation = representation
        if representation == "single_stream":
            self.action_in = nn.Linear(arm_dim + base_dim, dim)
            self.action_out = nn.Linear(dim, arm_dim + base_dim)
        else:
            self.arm_in = nn.Linear(arm_dim, dim)
            self.base_in = nn.Linear(base_dim, dim)
            self.arm_embed = nn.Parameter(torch.zeros(dim))
            self.base_embed = nn.Parameter(torch.zeros(dim))
            self.arm_out = nn.Linear(dim, arm_dim)
            self.base_out = nn.Linear(dim, base_dim)
        self.temporal_embed = nn.Parameter(torch.zeros(horizon, dim))
        self.timestep_embed = TimestepEmbedder(dim, timestep_freq_dim)
        self.state_embed = nn.Sequential(
            nn.Linear(state_dim, state_hidden_dim), nn.SiLU(), nn.Linear(state_hidden_dim, dim)
        )
        self.blocks = nn.ModuleList(
            DecoderBlock(dim, num_heads, mlp_ratio, top_k, dropout) for _ in range(num_blocks)
        )
        self.final_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.final_adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.register_buffer(
            "self_mask", action_self_mask(representation, horizon), persistent=False
        )
        self._init_weights()

    def _init_weights(self) -> None:
        # DiT's recipe: Xavier linears, AdaLN modulations and output heads at zero, so every
        # block starts as (nearly) the identity and the first prediction is 0.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for emb in (
            self.temporal_embed,
            getattr(self, "arm_embed", None),
            getattr(self, "base_embed", None),
        ):
            if emb is not None:
                nn.init.normal_(emb, std=0.02)
        for mlp in (self.timestep_embed.mlp, self.state_embed):
            nn.init.normal_(mlp[0].weight, std=0.02)
            nn.init.normal_(mlp[2].weight, std=0.02)
        for block in self.blocks:
            nn.init.zeros_(block.adaln[-1].weight)
            nn.init.zeros_(block.adaln[-1].bias)
        nn.init.zeros_(self.final_adaln[-1].weight)
        nn.init.zeros_(self.final_adaln[-1].bias)
        heads = (
            [self.action_out]
            if self.representation == "single_stream"
            else [self.arm_out, self.base_out]
        )
        for head in heads:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    @property
    def num_tokens(self) -> int:
        return self.horizon * (1 if self.representation == "single_stream" else 2)

    # ---------------------------------------------------------------- tokens in and out
    def _tokens(self, arm: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        B, H = arm.shape[:2]
        temp = self.temporal_embed[:H]
        if self.representation == "single_stream":
            return self.action_in(torch.cat((arm, base), dim=-1)) + temp
        za = self.arm_in(arm) + temp + self.arm_embed
        zb = self.base_in(base) + temp + self.base_embed
        pair = (za, zb) if self.representation == "hybrid" else (zb, za)
        return torch.stack(pair, dim=2).reshape(B, 2 * H, self.dim)

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B = x.shape[0]
        if self.representation == "single_stream":
            out = self.action_out(x)
            return out[..., : self.arm_dim], out[..., self.arm_dim :]
        pairs = x.reshape(B, -1, 2, self.dim)
        arm_i, base_i = (0, 1) if self.representation == "hybrid" else (1, 0)
        return self.arm_out(pairs[:, :, arm_i]), self.base_out(pairs[:, :, base_i])

    # ------------------------------------------------------------------------ forward
    def prepare(
        self, visual: torch.Tensor, key_valid: torch.Tensor | None, state: torch.Tensor
    ) -> DecoderContext:
        """Per-observation part: cross-attention K/V of every block and the state embedding."""
        kv = [block.cross_attn.kv(visual) for block in self.blocks]
        return DecoderContext(kv=kv, key_valid=key_valid, state_emb=self.state_embed(state))

    def denoise(
        self, arm: torch.Tensor, base: torch.Tensor, timestep: torch.Tensor, ctx: DecoderContext
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One prediction: noisy (B, H, arm_dim), (B, H, base_dim) at diffusion steps (B,)."""
        H = arm.shape[1]
        if self.horizon != H or base.shape[1] != H:
            raise ValueError(
                f"expected action chunks of {self.horizon} steps, got {H} and {base.shape[1]}"
            )
        c = self.timestep_embed(timestep) + ctx.state_emb
        x = self._tokens(arm, base)
        for block, kv in zip(self.blocks, ctx.kv, strict=True):
            x = block(x, c, kv, ctx.key_valid, self.self_mask)
        shift, scale = self.final_adaln(c).chunk(2, dim=-1)
        return self._split(modulate(self.final_norm(x), shift, scale))

    def forward(
        self,
        arm: torch.Tensor,
        base: torch.Tensor,
        timestep: torch.Tensor,
        visual: torch.Tensor,
        key_valid: torch.Tensor | None,
        state: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.denoise(arm, base, timestep, self.prepare(visual, key_valid, state))
