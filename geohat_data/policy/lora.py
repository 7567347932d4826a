"""LoRA adapters on a ViT's attention projections, keeping the official weight names loadable.

`LoRALinear` is an `nn.Linear` (same `weight` / `bias` names, so a released DINOv2 state dict
still loads into it) plus `lora_A` (r, in) and `lora_B` (out, r): y = W x + b + (alpha / r) B A
dropout(x). B starts at zero, so an adapted model computes exactly what the original did.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch's conventional alias)
from torch import nn


class LoRALinear(nn.Linear):
    """A frozen-able Linear with a trainable low-rank update."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        bias: bool = True,
        *,
        rank: int,
        alpha: float,
        dropout: float,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(in_features, out_features, bias=bias, device=device, dtype=dtype)
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.rank = rank
        self.scaling = alpha / rank
        self.lora_dropout = nn.Dropout(dropout)
        self.lora_A = nn.Parameter(torch.empty(rank, in_features, device=device, dtype=dtype))
        self.lora_B = nn.Parameter(torch.zeros(out_features, rank, device=device, dtype=dtype))
        # As in the LoRA reference code: A like a default Linear, B zero.
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    @classmethod
    def from_linear(cls, linear: nn.Linear, rank: int, alpha: float, dropout: float) -> LoRALinear:
        """Wrap `linear`, sharing its weight and bias Parameters (no copy)."""
        new = cls(
            linear.in_features,
            linear.out_features,
            bias=linear.bias is not None,
            rank=rank,
            alpha=alpha,
            dropout=dropout,
            device=linear.weight.device,
            dtype=linear.weight.dtype,
        )
        new.weight = linear.weight
        new.bias = linear.bias
        return new

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        update = F.linear(F.linear(self.lora_dropout(x), self.lora_A), self.lora_B)
        return F.linear(x, self.weight, self.bias) + update * self.scaling

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, rank={self.rank}, scaling={self.scaling:g}"


def apply_lora(
    model: nn.Module,
    *,
    rank: int,
    alpha: float,
    dropout: float,
    targets: Sequence[str] = ("qkv", "proj"),
) -> list[str]:
    """Replace every `attn.<target>` Linear of `model` by a LoRALinear; returns their names."""
    replaced = []
    wanted = {f"attn.{t}" for t in targets}
    for name, module in list(model.named_modules()):
        if not isinstance(module, nn.Linear) or isinstance(module, LoRALinear):
            continue
        if not any(name == w or name.endswith("." + w) for w in wanted):
            continue
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name)
        setattr(parent, child, LoRALinear.from_linear(module, rank, alpha, dropout))
        replaced.append(name)
    if not replaced:
        raise ValueError(f"apply_lora: no Linear named attn.{{{', '.join(targets)}}} in the model")
    return replaced


def lora_parameters(model: nn.Module) -> Iterable[nn.Parameter]:
    """The adapters' parameters (lora_A, lora_B of every LoRALinear)."""
    for module in model.modules():
        if isinstance(module, LoRALinear):
            yield module.lora_A
            yield module.lora_B


def freeze_except_lora(model: nn.Module) -> None:
    """requires_grad False everywhere in `model` except the LoRA parameters."""
    for p in model.parameters():
        p.requires_grad_(False)
    for p in lora_parameters(model):
        p.requires_grad_(True)
