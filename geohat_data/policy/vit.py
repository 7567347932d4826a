"""DINOv2 vision transformer with the official parameter names, so released weights load strictly.

The module tree mirrors facebookresearch/dinov2's hub models (``block_chunks=0``, no register
tokens, MLP FFN, LayerScale): ``cls_token``, ``pos_embed``, ``mask_token``,
``patch_embed.proj``, ``blocks.<i>.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1,
mlp.fc2, ls2.gamma}``, ``norm``. The positional embedding is interpolated to the input's patch
grid exactly as the hub models do (bicubic, scale factor (n + 0.1) / grid, no antialiasing), so
a 126 x 126 image gives the same 81 patch tokens as the official code.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch's conventional alias)
from torch import nn

# DINOv2's interpolation kludge (facebookresearch/dino issue 8), kept for bit-compatibility.
INTERPOLATE_OFFSET = 0.1


class PatchEmbed(nn.Module):
    """Non-overlapping patch_size x patch_size patches -> embed_dim tokens (row-major)."""

    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection (official layout)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, layerscale_init: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim, layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layerscale_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT; `forward` returns the normalized patch tokens (B, N, embed_dim).

    Args:
        embed_dim, depth, num_heads, mlp_ratio, patch_size: architecture (ViT-B/14: 768, 12,
            12, 4.0, 14).
        pretrain_grid: side of the positional-embedding grid (37 for the released 518 px models).
        layerscale_init: LayerScale init value for random init (hub models use 1.0).
    """

    def __init__(
        self,
        embed_dim: int = 768,
        depth: int = 12,
        num_heads: int = 12,
        mlp_ratio: float = 4.0,
        patch_size: int = 14,
        pretrain_grid: int = 37,
        layerscale_init: float = 1.0,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_size = patch_size
        self.pretrain_grid = pretrain_grid
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pretrain_grid * pretrain_grid, embed_dim))
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio, layerscale_init) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        # Unused here (masked-image training only), but part of the released state dict.
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def interpolate_pos_encoding(
        self, grid_h: int, grid_w: int, dtype: torch.dtype
    ) -> torch.Tensor:
        """(1, 1 + grid_h * grid_w, D) positional embedding for a grid_h x grid_w patch grid."""
        M = self.pretrain_grid
        if grid_h == M and grid_w == M:
            return self.pos_embed.to(dtype)
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        dim = pos.shape[-1]
        patch_pos = F.interpolate(
            patch_pos.reshape(1, M, M, dim).permute(0, 3, 1, 2),
            scale_factor=((grid_h + INTERPOLATE_OFFSET) / M, (grid_w + INTERPOLATE_OFFSET) / M),
            mode="bicubic",
            antialias=False,
        )
        if tuple(patch_pos.shape[-2:]) != (grid_h, grid_w):
            raise RuntimeError(f"pos_embed interpolation gave {tuple(patch_pos.shape[-2:])}")
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
        return torch.cat((cls_pos, patch_pos), dim=1).to(dtype)

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalized images -> (B, 1 + N, D) normalized tokens, CLS first."""
        _, _, H, W = x.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image {H}x{W} is not a multiple of the {p} px patch size")
        tokens = self.patch_embed(x)
        tokens = torch.cat(
            (self.cls_token.expand(tokens.shape[0], -1, -1).to(tokens.dtype), tokens), 1
        )
        tokens = tokens + self.interpolate_pos_encoding(H // p, W // p, tokens.dtype)
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalized images -> (B, N, D) normalized patch tokens (no CLS)."""
        return self.forward_tokens(x)[:, 1:]


def official_keys(model: nn.Module) -> list[str]:
    """State-dict keys of `model` that a released DINOv2 file has (everything but LoRA)."""
    return [k for k in model.state_dict() if ".lora_" not in k]


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a .pth/.pt (a plain state dict, as released) or a .safetensors file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"DINOv2 weights not found: {path} (give the local path of dinov2_vitb14_pretrain.pth "
            f"or a .safetensors export in model.vision.weights)"
        )
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: cannot read as a torch state dict: {exc}") from exc
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path}: expected a flat state dict of tensors (name -> tensor)")
    return sd


def load_dinov2_weights(model: DinoVisionTransformer, path: str | Path) -> None:
    """Load released DINOv2 weights into `model` strictly: the file must hold exactly the
    official keys with exactly the model's shapes (LoRA parameters are not in it and keep
    their values). Raises ValueError naming the file and the keys at fault."""
    sd = read_state_dict(path)
    own = model.state_dict()
    expected = official_keys(model)
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in own or ".lora_" in k]
    wrong = [
        f"{k}: file {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
        for k in expected
        if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or wrong:
        parts = [f"{path}: does not match the backbone's official DINOv2 parameters"]
        if missing:
            parts.append(
                f"  missing {len(missing)}: {missing[:8]}{' ...' if len(missing) > 8 else ''}"
            )
        if unexpected:
            parts.append(
                f"  unexpected {len(unexpected)}: {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}"
            )
        if wrong:
            parts.append(
                f"  shape mismatch {len(wrong)}: {wrong[:8]}{' ...' if len(wrong) > 8 else ''}"
            )
        raise ValueError("\n".join(parts))
    result = model.load_state_dict(sd, strict=False)
    # Only LoRA parameters may be left out; the checks above guarantee it, this guards them.
    if result.unexpected_keys or any(".lora_" not in k for k in result.missing_keys):
        raise RuntimeError(f"{path}: load left keys out: {result}")
