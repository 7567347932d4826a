"""DINOv2 backbone: official parameter names, strict loading, positional interpolation, LoRA."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch's conventional alias)
from safetensors.torch import save_file

from geohat_data.policy import GeoHATPolicy, PolicyConfig
from geohat_data.policy.lora import LoRALinear, apply_lora, freeze_except_lora, lora_parameters
from geohat_data.policy.vit import DinoVisionTransformer, load_dinov2_weights, official_keys
from geohat_data.training.config import load_train_config


def official_shapes(
    dim: int, depth: int, grid: int, mlp_hidden: int, patch: int = 14
) -> dict[str, tuple]:
    """The key -> shape table of a released DINOv2 checkpoint (hub models: block_chunks=0,
    LayerScale, MLP FFN, no registers), written from the published architecture."""
    shapes = {
        "cls_token": (1, 1, dim),
        "pos_embed": (1, 1 + grid * grid, dim),
        "mask_token": (1, dim),
        "patch_embed.proj.weight": (dim, 3, patch, patch),
        "patch_embed.proj.bias": (dim,),
        "norm.weight": (dim,),
        "norm.bias": (dim,),
    }
    for i in range(depth):
        b = f"blocks.{i}."
        shapes.update(
            {
                b + "norm1.weight": (dim,),
                b + "norm1.bias": (dim,),
                b + "attn.qkv.weight": (3 * dim, dim),
                b + "attn.qkv.bias": (3 * dim,),
                b + "attn.proj.weight": (dim, dim),
                b + "attn.proj.bias": (dim,),
                b + "ls1.gamma": (dim,),
                b + "norm2.weight": (dim,),
                b + "norm2.bias": (dim,),
                b + "mlp.fc1.weight": (mlp_hidden, dim),
                b + "mlp.fc1.bias": (mlp_hidden,),
                b + "mlp.fc2.weight": (dim, mlp_hidden),
                b + "mlp.fc2.bias": (dim,),
                b + "ls2.gamma": (dim,),
            }
        )
    return shapes


def random_weights(shapes: dict[str, tuple], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(s, generator=g) * 0.05 for k, s in shapes.items()}


SMALL = dict(embed_dim=32, depth=2, num_heads=4, mlp_ratio=4.0, patch_size=14, pretrain_grid=5)


def small_vit(lora: bool = True) -> DinoVisionTransformer:
    vit = DinoVisionTransformer(**SMALL)
    if lora:
        apply_lora(vit, rank=4, alpha=4.0, dropout=0.1)
    return vit


def test_vitb14_of_the_paper_config_has_exactly_the_official_keys_and_shapes() -> None:
    cfg = PolicyConfig.from_dict(load_train_config("geohat_paper")["model"])
    with torch.device("meta"):
        policy = GeoHATPolicy(cfg, 31, 11, 2)
    backbone = policy.backbone
    own = {
        k: tuple(v.shape) for k, v in backbone.state_dict().items() if k in official_keys(backbone)
    }
    expected = official_shapes(768, 12, 37, 3072)
    assert own == expected
    assert own["pos_embed"] == (1, 1370, 768)
    # The other keys are exactly the LoRA adapters on the 12 qkv and 12 proj projections.
    extra = sorted(set(backbone.state_dict()) - set(expected))
    assert len(extra) == 12 * 2 * 2 and all(
        ".attn.qkv.lora_" in k or ".attn.proj.lora_" in k for k in extra
    )
    assert policy.parameter_counts()["backbone"] == sum(math.prod(s) for s in expected.values())


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_official_state_dict_loads_strictly(tmp_path: Path, suffix: str) -> None:
    weights = random_weights(official_shapes(32, 2, 5, 128))
    path = tmp_path / f"dinov2{suffix}"
    if suffix == ".pth":
        torch.save(weights, path)
    else:
        save_file(weights, str(path))
    vit = small_vit()
    lora_before = [p.detach().clone() for p in lora_parameters(vit)]
    load_dinov2_weights(vit, path)
    sd = vit.state_dict()
    for k, v in weights.items():
        assert torch.equal(sd[k], v), k
    # The adapters are not in the file and keep their values (B = 0: a no-op update).
    for before, after in zip(lora_before, lora_parameters(vit), strict=True):
        assert torch.equal(before, after)


def test_strict_load_names_missing_unexpected_and_misshapen_keys(tmp_path: Path) -> None:
    good = random_weights(official_shapes(32, 2, 5, 128))
    vit = small_vit()

    bad = dict(good)
    del bad["blocks.1.ls2.gamma"]
    torch.save(bad, tmp_path / "missing.pth")
    with pytest.raises(ValueError, match=r"missing 1: \['blocks.1.ls2.gamma'\]") as err:
        load_dinov2_weights(vit, tmp_path / "missing.pth")
    assert "missing.pth" in str(err.value)

    bad = {**good, "head.weight": torch.zeros(3)}
    torch.save(bad, tmp_path / "extra.pth")
    with pytest.raises(ValueError, match="unexpected 1: \\['head.weight'\\]"):
        load_dinov2_weights(vit, tmp_path / "extra.pth")

    # A ViT-B/14 pos_embed (37 x 37 grid) into a model built for another grid.
    bad = {**good, "pos_embed": torch.zeros(1, 1370, 32)}
    torch.save(bad, tmp_path / "shape.pth")
    with pytest.raises(
        ValueError, match="pos_embed: file \\(1, 1370, 32\\) vs model \\(1, 26, 32\\)"
    ):
        load_dinov2_weights(vit, tmp_path / "shape.pth")

    # Chunked-block naming (blocks.0.0....) is not the hub layout: every block key is wrong.
    chunked = {
        (k.replace("blocks.", "blocks.0.", 1) if k.startswith("blocks.") else k): v
        for k, v in good.items()
    }
    torch.save(chunked, tmp_path / "chunked.pth")
    with pytest.raises(ValueError, match="missing 28"):
        load_dinov2_weights(vit, tmp_path / "chunked.pth")


def test_missing_weights_file_names_the_path(tmp_path: Path) -> None:
    path = tmp_path / "nowhere" / "dinov2_vitb14_pretrain.pth"
    with pytest.raises(FileNotFoundError, match=str(path)):
        load_dinov2_weights(small_vit(), path)
    cfg = PolicyConfig.from_dict(
        load_train_config("geohat_cpu_tiny", {"model.vision.weights": str(path)})["model"]
    )
    with pytest.raises(FileNotFoundError, match="dinov2_vitb14_pretrain.pth"):
        GeoHATPolicy(cfg, 31, 11, 2)


def test_policy_without_weights_warns_and_with_weights_loads_them(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    overrides = {f"model.vision.{k}": v for k, v in SMALL.items()}
    cfg = PolicyConfig.from_dict(load_train_config("geohat_cpu_tiny", overrides)["model"])
    with caplog.at_level(logging.WARNING, logger="geohat_data.policy.geohat"):
        GeoHATPolicy(cfg, 31, 11, 2)
    assert "random init" in caplog.text

    weights = random_weights(official_shapes(32, 2, 5, 128), seed=3)
    torch.save(weights, tmp_path / "w.pth")
    cfg = PolicyConfig.from_dict(
        load_train_config(
            "geohat_cpu_tiny", {**overrides, "model.vision.weights": str(tmp_path / "w.pth")}
        )["model"]
    )
    policy = GeoHATPolicy(cfg, 31, 11, 2)
    assert torch.equal(
        policy.backbone.state_dict()["blocks.1.mlp.fc2.weight"], weights["blocks.1.mlp.fc2.weight"]
    )


def reference_forward(
    sd: dict[str, torch.Tensor], x: torch.Tensor, heads: int, patch: int
) -> torch.Tensor:
    """DINOv2's forward written out from the raw tensors (explicit softmax attention)."""
    B = x.shape[0]
    tok = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=patch)
    tok = tok.flatten(2).transpose(1, 2)
    tok = torch.cat((sd["cls_token"].expand(B, -1, -1), tok), 1) + sd["pos_embed"]
    D = tok.shape[-1]
    depth = len({k.split(".")[1] for k in sd if k.startswith("blocks.")})
    for i in range(depth):
        p = f"blocks.{i}."
        h = F.layer_norm(tok, (D,), sd[p + "norm1.weight"], sd[p + "norm1.bias"], eps=1e-6)
        qkv = F.linear(h, sd[p + "attn.qkv.weight"], sd[p + "attn.qkv.bias"])
        q, k, v = qkv.reshape(B, -1, 3, heads, D // heads).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(D // heads), dim=-1)
        a = (att @ v).transpose(1, 2).reshape(B, -1, D)
        tok = tok + sd[p + "ls1.gamma"] * F.linear(
            a, sd[p + "attn.proj.weight"], sd[p + "attn.proj.bias"]
        )
        h = F.layer_norm(tok, (D,), sd[p + "norm2.weight"], sd[p + "norm2.bias"], eps=1e-6)
        h = F.linear(
            F.gelu(F.linear(h, sd[p + "mlp.fc1.weight"], sd[p + "mlp.fc1.bias"])),
            sd[p + "mlp.fc2.weight"],
            sd[p + "mlp.fc2.bias"],
        )
        tok = tok + sd[p + "ls2.gamma"] * h
    tok = F.layer_norm(tok, (D,), sd["norm.weight"], sd["norm.bias"], eps=1e-6)
    return tok[:, 1:]


def test_forward_matches_the_written_out_reference_at_the_native_grid(tmp_path: Path) -> None:
    weights = random_weights(official_shapes(32, 2, 5, 128), seed=1)
    torch.save(weights, tmp_path / "w.pth")
    vit = small_vit().eval()
    load_dinov2_weights(vit, tmp_path / "w.pth")
    x = torch.randn(2, 3, 70, 70)
    out = vit(x)
    assert out.shape == (2, 25, 32)
    torch.testing.assert_close(
        out, reference_forward(weights, x, heads=4, patch=14), atol=1e-5, rtol=1e-4
    )


def test_pos_embed_is_interpolated_from_37x37_to_9x9_as_dinov2_does() -> None:
    vit = DinoVisionTransformer(embed_dim=8, depth=1, num_heads=2, pretrain_grid=37)
    rows = torch.arange(37.0)[:, None].expand(37, 37)
    cols = torch.arange(37.0)[None, :].expand(37, 37)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(37, 37, 6, generator=g)
    field = torch.cat((torch.stack((rows, cols), dim=-1), noise), dim=-1)  # (37, 37, 8)
    with torch.no_grad():
        vit.pos_embed[0, 1:] = field.reshape(-1, 8)
        vit.pos_embed[0, 0] = 7.0
    pos = vit.interpolate_pos_encoding(9, 9, torch.float32)
    assert pos.shape == (1, 82, 8)
    assert torch.all(pos[0, 0] == 7.0)
    grid = pos[0, 1:].reshape(9, 9, 8)
    # The hub models' call: bicubic, scale_factor (9 + 0.1) / 37, no antialias, (h, w) order.
    src = field.permute(2, 0, 1)[None]
    official = F.interpolate(
        src, scale_factor=(9.1 / 37, 9.1 / 37), mode="bicubic", antialias=False
    )
    torch.testing.assert_close(grid, official[0].permute(1, 2, 0), atol=0, rtol=0)
    by_size = F.interpolate(src, size=(9, 9), mode="bicubic", antialias=False)[0].permute(1, 2, 0)
    assert (grid - by_size).abs().max() > 0.2
    # Geometrically: output i samples near (i + 0.5) * 37 / 9.1 - 0.5 of the 37-grid (bicubic
    # with a = -0.75 bends a linear ramp by a few hundredths).
    expected = (torch.arange(9.0) + 0.5) * 37 / 9.1 - 0.5
    torch.testing.assert_close(grid[..., 0], expected[:, None].expand(9, 9), atol=0.1, rtol=0)
    torch.testing.assert_close(grid[..., 1], expected[None, :].expand(9, 9), atol=0.1, rtol=0)
    # A 126 px image gives 81 patch tokens through the interpolated embedding.
    assert vit(torch.randn(1, 3, 126, 126)).shape == (1, 81, 8)
    with pytest.raises(ValueError, match="multiple of the 14 px"):
        vit(torch.randn(1, 3, 128, 128))


def test_lora_wraps_qkv_and_proj_starts_as_identity_and_trains_only_adapters() -> None:
    torch.manual_seed(0)
    plain = DinoVisionTransformer(**SMALL).eval()
    adapted = DinoVisionTransformer(**SMALL)
    adapted.load_state_dict(plain.state_dict())
    names = apply_lora(adapted, rank=16, alpha=16.0, dropout=0.1)
    assert sorted(names) == sorted(
        f"blocks.{i}.attn.{t}" for i in range(2) for t in ("qkv", "proj")
    )
    qkv = adapted.blocks[0].attn.qkv
    assert (
        isinstance(qkv, LoRALinear)
        and qkv.lora_A.shape == (16, 32)
        and qkv.lora_B.shape == (96, 16)
    )
    assert qkv.lora_dropout.p == 0.1 and qkv.scaling == 1.0
    adapted.eval()
    x = torch.randn(2, 3, 70, 70)
    torch.testing.assert_close(adapted(x), plain(x))

    freeze_except_lora(adapted)
    trainable = {n for n, p in adapted.named_parameters() if p.requires_grad}
    assert trainable == {
        f"blocks.{i}.attn.{t}.lora_{m}" for i in range(2) for t in ("qkv", "proj") for m in "AB"
    }
    adapted.train()
    adapted(x).square().mean().backward()
    assert adapted.blocks[0].attn.qkv.weight.grad is None
    assert adapted.blocks[0].attn.qkv.lora_B.grad is not None
    assert adapted.blocks[0].attn.qkv.lora_B.grad.abs().sum() > 0

    # A non-zero update changes the output by exactly (alpha / r) B A x on that projection.
    lin = adapted.blocks[0].attn.proj
    with torch.no_grad():
        lin.lora_B.normal_()
    lin.eval()
    h = torch.randn(5, 32)
    expected = h @ lin.weight.T + lin.bias + (h @ lin.lora_A.T @ lin.lora_B.T) * lin.scaling
    torch.testing.assert_close(lin(h), expected)


def test_policy_freezes_the_backbone_but_not_lora_or_the_rest() -> None:
    overrides = {f"model.vision.{k}": v for k, v in SMALL.items()}
    overrides.update({"model.vision.freeze": True, "model.vision.lora": {"rank": 4}})
    cfg = PolicyConfig.from_dict(load_train_config("geohat_cpu_tiny", overrides)["model"])
    policy = GeoHATPolicy(cfg, 31, 11, 2)
    trainable = {id(p) for p in policy.trainable_parameters()}
    for name, p in policy.backbone.named_parameters():
        assert (id(p) in trainable) == (".lora_" in name), name
    for module in (policy.visual_proj, policy.fourier, policy.fusion, policy.decoder):
        assert all(id(p) in trainable for p in module.parameters())
    counts = policy.parameter_counts()
    assert counts["lora"] == 2 * (4 * (32 + 96) + 4 * (32 + 32))
    assert counts["trainable"] == counts["total"] - counts["backbone"]


def test_fully_frozen_backbone_runs_without_autograd_but_the_rest_trains() -> None:
    overrides = {f"model.vision.{k}": v for k, v in SMALL.items()}
    overrides.update({"model.vision.freeze": True, "model.vision.lora": {"rank": 0}})
    cfg = PolicyConfig.from_dict(load_train_config("geohat_cpu_tiny", overrides)["model"])
    policy = GeoHATPolicy(cfg, 31, 11, 2)
    assert policy.parameter_counts()["lora"] == 0
    assert not any(p.requires_grad for p in policy.backbone.parameters())
    seen = []
    policy.backbone.register_forward_hook(lambda m, i, out: seen.append(out.requires_grad))
    obs = {
        "rgb": {c: torch.zeros(2, 3, 70, 70, dtype=torch.uint8) for c in ("head", "wrist")},
        "pointmap": {c: torch.rand(2, 70, 70, 3) for c in ("head", "wrist")},
        "pointmap_valid": {c: torch.ones(2, 70, 70, dtype=torch.bool) for c in ("head", "wrist")},
    }
    tokens, _ = policy.encode_observation(obs)
    assert seen == [False] and tokens.requires_grad
    tokens.sum().backward()
    assert policy.visual_proj.weight.grad is not None
