"""Fourier spatial encoder: one geometric token per ViT patch from the PointMap.

Per patch i (same 14 x 14 layout and row-major order as the ViT's patch tokens): p_i = mean of
the valid PointMap points, v_i = valid ratio, psi(p) = [sin(2^k pi p), cos(2^k pi p)] for
k < B bands and each coordinate, F_g^i = MLP([p_i; psi(p_i); v_i]) (paper eq. 1). The patch
statistics are geohat_data.geometry.patch_statistics, the same function the data tools use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from geohat_data.geometry import PATCH_SIZE, patch_statistics


def fourier_features(points: torch.Tensor, num_bands: int) -> torch.Tensor:
    """psi(p): (..., 3) -> (..., 6 * num_bands), all sines (band-major) then all cosines."""
    if num_bands == 0:
        return points.new_zeros(*points.shape[:-1], 0)
    freqs = (2.0 ** torch.arange(num_bands, device=points.device, dtype=points.dtype)) * math.pi
    angles = (points[..., None, :] * freqs[:, None]).flatten(-2)
    return torch.cat((angles.sin(), angles.cos()), dim=-1)


class FourierSpatialEncoder(nn.Module):
    """(B, H, W, 3) PointMap + (B, H, W) validity -> (B, N, out_dim) geometric tokens and (B, N)
    valid ratios.

    Args:
        out_dim: d, the width of the fused tokens.
        num_bands: B sinusoidal bands per coordinate.
        hidden_dims: hidden widths of the MLP (GELU between layers).
        patch_size: patch side in pixels (the ViT's).
    """

    def __init__(
        self,
        out_dim: int,
        num_bands: int = 4,
        hidden_dims: Sequence[int] = (768, 1024),
        patch_size: int = PATCH_SIZE,
    ) -> None:
        super().__init__()
        self.num_bands = num_bands
        self.patch_size = patch_size
        self.in_dim = 3 + 6 * num_bands + 1
        layers: list[nn.Module] = []
        width = self.in_dim
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.GELU()]
            width = hidden
        layers.append(nn.Linear(width, out_dim))
        self.mlp = nn.Sequential(*layers)

    def patch_inputs(self, mean_point: torch.Tensor, valid_ratio: torch.Tensor) -> torch.Tensor:
        """[p; psi(p); v]: (..., N, 3) and (..., N) -> (..., N, in_dim)."""
        return torch.cat(
            (mean_point, fourier_features(mean_point, self.num_bands), valid_ratio[..., None]),
            dim=-1,
        )

    def statistics(
        self, pointmap: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-patch mean valid point (B, N, 3) and valid ratio (B, N), float32."""
        # float32 statistics whatever the autocast dtype: they are means of small coordinates.
        mean_point, valid_ratio = patch_statistics(
            pointmap.float(), valid.bool(), patch_size=self.patch_size
        )
        return mean_point.to(pointmap.device), valid_ratio.to(pointmap.device)

    def encode(self, mean_point: torch.Tensor, valid_ratio: torch.Tensor) -> torch.Tensor:
        """F_g from the patch statistics: (B, N, 3), (B, N) -> (B, N, out_dim)."""
        return self.mlp(self.patch_inputs(mean_point, valid_ratio))

    def forward(
        self, pointmap: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        mean_point, valid_ratio = self.statistics(pointmap, valid)
        return self.encode(mean_point, valid_ratio), valid_ratio
