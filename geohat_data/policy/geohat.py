"""GeoHATPolicy: observation -> fused visual tokens -> diffusion over arm/base action chunks.

Inputs are GeoHATDataset's batch format (see geohat_data/dataset.py): per camera `rgb`
(B, 3, C, C) uint8 or float in [0, 1], `pointmap` (B, C, C, 3), `pointmap_valid` (B, C, C);
`state` (B, S) normalized; for training `action_arm` (B, H, arm), `action_base` (B, H, base)
normalized to [-1, 1], `is_pad` (B, H) and, for a policy with an auxiliary head, `aux_target`
(B, K). Outputs are normalized actions; unnormalizing is the
caller's (the dataset's normalizers travel with a checkpoint).

Per control step, everything that does not depend on the noisy actions (ViT, Fourier encoder,
fusion, every block's cross-attention K/V, the state embedding) is computed once and reused by
the 10 DDIM steps; `predict_action(..., cache=False)` recomputes it at every step (benchmark
baseline, and the check that caching changes nothing).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geohat_data.policy.auxiliary import AuxiliaryHead
from geohat_data.policy.config import PolicyConfig
from geohat_data.policy.decoder import DecoderContext, HybridWholeBodyDecoder
from geohat_data.policy.diffusion import DiffusionSchedules
from geohat_data.policy.fourier import FourierSpatialEncoder
from geohat_data.policy.fusion import make_fusion
from geohat_data.policy.lora import apply_lora, freeze_except_lora, lora_parameters
from geohat_data.policy.vit import DinoVisionTransformer, load_dinov2_weights

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class GeoHATPolicy(nn.Module):
    """The GeoHAT diffusion policy.

    Args:
        cfg: PolicyConfig (or its dict form).
        state_dim: proprio size S. arm_dim, base_dim: action subspace sizes.
        camera_names: views, in token order (each gives N patch tokens, 2N with concatenation).
        horizon: action chunk length H.
        aux_dim: K training-only targets of the auxiliary head (0: no head); with
            `cfg.auxiliary.feed_decoder` its prediction also conditions the decoder.
        load_pretrained: load `cfg.vision.weights` if set (False when restoring a checkpoint,
            which already holds the backbone).
    """

    def __init__(
        self,
        cfg: PolicyConfig | Mapping[str, Any],
        state_dim: int,
        arm_dim: int,
        base_dim: int,
        camera_names: Sequence[str] = ("head", "wrist"),
        horizon: int = 16,
        *,
        aux_dim: int = 0,
        load_pretrained: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(cfg, PolicyConfig):
            cfg = PolicyConfig.from_dict(cfg)
        if not camera_names:
            raise ValueError("GeoHATPolicy needs at least one camera")
        self.cfg = cfg
        self.state_dim = int(state_dim)
        self.arm_dim = int(arm_dim)
        self.base_dim = int(base_dim)
        self.camera_names = tuple(camera_names)
        self.horizon = int(horizon)
        self.aux_dim = int(aux_dim)
        self.feeds_aux = self.aux_dim > 0 and cfg.auxiliary.feed_decoder
        d, v = cfg.hidden_dim, cfg.vision

        self.backbone = DinoVisionTransformer(
            embed_dim=v.embed_dim,
            depth=v.depth,
            num_heads=v.num_heads,
            mlp_ratio=v.mlp_ratio,
            patch_size=v.patch_size,
            pretrain_grid=v.pretrain_grid,
            layerscale_init=v.layerscale_init,
        )
        if v.lora.rank > 0:
            apply_lora(
                self.backbone,
                rank=v.lora.rank,
                alpha=v.lora.alpha,
                dropout=v.lora.dropout,
                targets=v.lora.targets,
            )
        self.visual_proj = nn.Linear(v.embed_dim, d)
        self.fourier = (
            FourierSpatialEncoder(d, cfg.geometry.num_bands, cfg.geometry.hidden_dims, v.patch_size)
            if cfg.uses_geometry
            else None
        )
        self.fusion = make_fusion(cfg.fusion if cfg.uses_geometry else "none", d)
        self.camera_embed = (
            nn.Parameter(torch.randn(len(self.camera_names), d) * 0.02)
            if cfg.camera_embedding
            else None
        )
        dc = cfg.decoder
        self.aux_head = AuxiliaryHead(d, self.aux_dim, dc.num_heads) if self.aux_dim else None
        self.decoder = HybridWholeBodyDecoder(
            d,
            self.arm_dim,
            self.base_dim,
            self.state_dim + (self.aux_dim if self.feeds_aux else 0),
            self.horizon,
            num_blocks=dc.num_blocks,
            num_heads=dc.num_heads,
            mlp_ratio=dc.mlp_ratio,
            top_k=dc.top_k,
            representation=dc.action_representation,
            state_hidden_dim=dc.state_hidden_dim,
            timestep_freq_dim=dc.timestep_freq_dim,
            dropout=dc.dropout,
        )
        self.diffusion = DiffusionSchedules(cfg.diffusion)
        self.register_buffer(
            "rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False
        )

        if v.weights and load_pretrained:
            self.load_backbone_weights(v.weights)
        elif not v.weights:
            logger.warning(
                "GeoHATPolicy: no DINOv2 weights given (model.vision.weights is null): the "
                "backbone starts from random init"
            )
        if v.freeze:
            freeze_except_lora(self.backbone)
        # Only DINOv2's masked-image pretraining uses it; kept for the official state dict.
        self.backbone.mask_token.requires_grad_(False)

    # ------------------------------------------------------------------ construction
    def init_args(self) -> dict[str, Any]:
        """Everything needed to rebuild this policy (plain data, for a checkpoint)."""
        return {
            "model": self.cfg.to_dict(),
            "state_dim": self.state_dim,
            "arm_dim": self.arm_dim,
            "base_dim": self.base_dim,
            "camera_names": list(self.camera_names),
            "horizon": self.horizon,
            "aux_dim": self.aux_dim,
        }

    @classmethod
    def from_init_args(
        cls, args: Mapping[str, Any], *, load_pretrained: bool = False
    ) -> GeoHATPolicy:
        """Rebuild from `init_args()` (weights then come from the checkpoint's state dict)."""
        return cls(
            PolicyConfig.from_dict(args["model"]),
            args["state_dim"],
            args["arm_dim"],
            args["base_dim"],
            camera_names=args["camera_names"],
            horizon=args["horizon"],
            aux_dim=int(args.get("aux_dim", 0)),
            load_pretrained=load_pretrained,
        )

    def load_backbone_weights(self, path: str | Path) -> None:
        """Strictly load released DINOv2 weights (.pth or .safetensors) into the backbone."""
        load_dinov2_weights(self.backbone, path)
        logger.info("GeoHATPolicy: loaded DINOv2 weights from %s", path)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters the optimizer should update (frozen backbone weights excluded)."""
        return [p for p in self.parameters() if p.requires_grad]

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component, plus totals; `backbone` excludes its LoRA adapters."""

        def n(params: Any) -> int:
            return sum(p.numel() for p in params)

        lora = n(lora_parameters(self.backbone))
        counts = {
            "backbone": n(self.backbone.parameters()) - lora,
            "lora": lora,
            "visual_proj": n(self.visual_proj.parameters()),
            "fourier": n(self.fourier.parameters()) if self.fourier is not None else 0,
            "fusion": n(self.fusion.parameters()),
            "camera_embed": self.camera_embed.numel() if self.camera_embed is not None else 0,
            "aux_head": n(self.aux_head.parameters()) if self.aux_head is not None else 0,
            "decoder": n(self.decoder.parameters()),
            "decoder_block": n(self.decoder.blocks[0].parameters())
            if len(self.decoder.blocks)
            else 0,
        }
        counts["total"] = n(self.parameters())
        counts["trainable"] = n(self.trainable_parameters())
        return counts

    # ------------------------------------------------------------------ observation side
    def _view(self, obs: Mapping[str, Any], key: str, cam: str, ndim: int) -> torch.Tensor:
        """obs[key][cam] as a tensor, checked to have `ndim` dims."""
        group = obs.get(key)
        if not isinstance(group, Mapping):
            raise ValueError(f"observation has no '{key}' dict of cameras (keys: {sorted(obs)})")
        if cam not in group:
            raise ValueError(f"observation['{key}'] has no camera '{cam}' (has {sorted(group)})")
        x = torch.as_tensor(group[cam])
        if x.ndim != ndim:
            raise ValueError(
                f"observation['{key}']['{cam}'] must have {ndim} dims, got {tuple(x.shape)}"
            )
        return x

    def _view_batch(self, obs: Mapping[str, Any], key: str, ndim: int) -> torch.Tensor:
        """obs[key][cam] for every camera, stacked camera-major: (V * B, ...)."""
        return torch.cat([self._view(obs, key, cam, ndim) for cam in self.camera_names], dim=0)

    def _normalized_rgb(self, rgb: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """ImageNet-normalized float RGB of (B, 3, H, W) uint8 (0..255) or float ([0, 1]) images,
        as one multiply-add per pixel (x * 1 / (255 std) - mean / std), written into `out` if
        given: a third of the passes over the images of (x / 255 - mean) / std."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be (B, 3, H, W) channels-first, got {tuple(rgb.shape)}")
        x = rgb.to(self.rgb_mean.device)
        inv_std = 1.0 / self.rgb_std
        scale = inv_std / 255.0 if x.dtype == torch.uint8 else inv_std
        x = x.float() if x.dtype != torch.float32 else x
        if out is None:
            return torch.addcmul(-self.rgb_mean * inv_std, x, scale)
        return torch.addcmul(-self.rgb_mean * inv_std, x, scale, out=out)

    def _normalized_views(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """Normalized RGB of every camera, camera-major (V * B, 3, H, W), each view written
        straight into its slice (no concatenated uint8 copy first)."""
        group = obs.get("rgb")
        if not isinstance(group, Mapping):
            raise ValueError(f"observation has no 'rgb' dict of cameras (keys: {sorted(obs)})")
        views = []
        for cam in self.camera_names:
            if cam not in group:
                raise ValueError(f"observation['rgb'] has no camera '{cam}' (has {sorted(group)})")
            x = torch.as_tensor(group[cam])
            if x.ndim != 4:
                raise ValueError(
                    f"observation['rgb']['{cam}'] must have 4 dims, got {tuple(x.shape)}"
                )
            views.append(x)
        shape = tuple(views[0].shape)
        if any(tuple(x.shape) != shape for x in views):
            raise ValueError(f"cameras' rgb differ in shape: {[tuple(x.shape) for x in views]}")
        B = shape[0]
        out = torch.empty(
            (len(views) * B, *shape[1:]), dtype=torch.float32, device=self.rgb_mean.device
        )
        for i, x in enumerate(views):
            self._normalized_rgb(x, out=out[i * B : (i + 1) * B])
        return out

    def encode_observation(self, obs: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Fused visual tokens of all views, (B, V * M, d), and their key validity (B, V * M)."""
        images = self._normalized_views(obs)
        V = len(self.camera_names)
        B = images.shape[0] // V
        if any(p.requires_grad for p in self.backbone.parameters()):
            features = self.backbone(images)
        else:
            # Frozen without adapters: keep no activations for a backward pass that never comes.
            with torch.no_grad():
                features = self.backbone(images)
        semantic = self.visual_proj(features)
        geometric = valid_ratio = None
        if self.fourier is not None:
            # Per view, then the small per-patch results joined: no concatenated copy of the
            # full-resolution PointMaps.
            stats = []
            for cam in self.camera_names:
                pointmap = self._view(obs, "pointmap", cam, 4).to(semantic.device)
                valid = self._view(obs, "pointmap_valid", cam, 3).to(semantic.device)
                if tuple(pointmap.shape[:3]) != (B, *images.shape[2:]) or tuple(valid.shape) != (
                    B,
                    *images.shape[2:],
                ):
                    raise ValueError(
                        f"pointmap {tuple(pointmap.shape)} / pointmap_valid {tuple(valid.shape)} "
                        f"of camera '{cam}' do not match rgb {(B, *images.shape[1:])} (expected "
                        "(B, H, W, 3) and (B, H, W))"
                    )
                stats.append(self.fourier.statistics(pointmap, valid))
            mean_point = torch.cat([m for m, _ in stats], dim=0)
            valid_ratio = torch.cat([r for _, r in stats], dim=0)
            geometric = self.fourier.encode(mean_point, valid_ratio).to(semantic.dtype)
        tokens, key_valid = self.fusion(semantic, geometric, valid_ratio)
        M, d = tokens.shape[1], tokens.shape[2]
        tokens = tokens.reshape(V, B, M, d)
        if self.camera_embed is not None:
            tokens = tokens + self.camera_embed[:, None, None, :].to(tokens.dtype)
        tokens = tokens.transpose(0, 1).reshape(B, V * M, d)
        key_valid = key_valid.reshape(V, B, M).transpose(0, 1).reshape(B, V * M)
        return tokens, key_valid

    def decoder_context(self, obs: Mapping[str, Any]) -> DecoderContext:
        """The observation encoded once for the decoder (visual tokens, key validity, state
        condition): what every denoising step of one prediction reuses."""
        return self._encode(obs, with_aux=self.feeds_aux)[0]

    def _encode(
        self, obs: Mapping[str, Any], with_aux: bool
    ) -> tuple[DecoderContext, torch.Tensor | None]:
        """The decoder context and, when `with_aux` (and the policy has the head), the auxiliary
        prediction (B, K)."""
        tokens, key_valid = self.encode_observation(obs)
        state = torch.as_tensor(obs["state"]).to(tokens.device).float()
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"state must be (B, {self.state_dim}), got {tuple(state.shape)}")
        aux = self.aux_head(tokens, key_valid) if with_aux and self.aux_head is not None else None
        cond = state
        if self.feeds_aux:
            fed = aux.float()
            if self.training and self.cfg.auxiliary.teacher_forcing and "aux_target" in obs:
                fed = torch.as_tensor(obs["aux_target"]).to(state.device).float()
            cond = torch.cat([state, fed], dim=1)
        # All-valid keys need no mask: None lets SDPA take its unmasked path.
        mask = None if bool(key_valid.all()) else key_valid
        return self.decoder.prepare(tokens, mask, cond), aux

    def predict_aux(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """The auxiliary head's (B, K) prediction of its normalized targets."""
        if self.aux_head is None:
            raise ValueError("this policy has no auxiliary head (trained without aux_state)")
        return self._encode(obs, with_aux=True)[1]

    # ------------------------------------------------------------------ training
    def compute_loss(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Diffusion loss of a dataset batch: {"loss", "loss_arm", "loss_base"} (scalars), and
        "loss_aux" with an auxiliary head.

        Arm and base chunks are noised independently at one diffusion step per sample; padded
        steps (is_pad) get weight 0. loss = arm_weight * loss_arm + base_weight * loss_base
        (+ auxiliary.weight * loss_aux, the MSE of the head's prediction of `aux_target`).
        """
        arm0 = torch.as_tensor(batch["action_arm"]).float()
        base0 = torch.as_tensor(batch["action_base"]).float()
        B, H = arm0.shape[:2]
        if arm0.shape[1:] != (self.horizon, self.arm_dim) or base0.shape[1:] != (
            self.horizon,
            self.base_dim,
        ):
            raise ValueError(
                f"action_arm / action_base must be (B, {self.horizon}, {self.arm_dim}) / "
                f"(B, {self.horizon}, {self.base_dim}), got {tuple(arm0.shape)} / {tuple(base0.shape)}"
            )
        if self.aux_head is not None:
            if "aux_target" not in batch:
                raise ValueError(
                    "this policy has an auxiliary head: the batch needs 'aux_target' (a "
                    "GeoHATDataset with the same aux_state)"
                )
            shape = tuple(torch.as_tensor(batch["aux_target"]).shape)
            if shape != (B, self.aux_dim):
                raise ValueError(f"aux_target must be (B, {self.aux_dim}), got {shape}")
        ctx, aux = self._encode(batch, with_aux=True)
        device = ctx.state_emb.device
        arm0, base0 = arm0.to(device), base0.to(device)
        t = self.diffusion.sample_timesteps(B, device, generator)
        noise_arm = _randn(arm0.shape, generator, device)
        noise_base = _randn(base0.shape, generator, device)
        pred_arm, pred_base = self.decoder.denoise(
            self.diffusion.add_noise(arm0, noise_arm, t),
            self.diffusion.add_noise(base0, noise_base, t),
            t,
            ctx,
        )
        is_pad = batch.get("is_pad")
        weight = (
            torch.ones(B, H, device=device)
            if is_pad is None
            else (~torch.as_tensor(is_pad, device=device).bool()).float()
        )
        loss_arm = _masked_mse(pred_arm, self.diffusion.target(arm0, noise_arm), weight)
        loss_base = _masked_mse(pred_base, self.diffusion.target(base0, noise_base), weight)
        loss = self.cfg.loss.arm_weight * loss_arm + self.cfg.loss.base_weight * loss_base
        out = {"loss": loss, "loss_arm": loss_arm, "loss_base": loss_base}
        if aux is not None:
            target = torch.as_tensor(batch["aux_target"]).to(device).float()
            out["loss_aux"] = (aux.float() - target).pow(2).mean()
            out["loss"] = loss + self.cfg.auxiliary.weight * out["loss_aux"]
        return out

    def forward(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        return self.compute_loss(batch)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_action(
        self,
        obs: Mapping[str, Any],
        generator: torch.Generator | None = None,
        cache: bool = True,
        noise_scale: float = 1.0,
    ) -> dict[str, torch.Tensor]:
        """DDIM sampling of normalized action chunks: {"action_arm": (B, H, arm), "action_base":
        (B, H, base)} in float32. Starts from N(0, I) drawn from `generator` (arm, then base),
        times `noise_scale` (1: the trained sampler; below 1 a lower-temperature start, 0 one
        deterministic chunk per observation; the same draws are consumed at any scale).
        Dropout follows the module's mode: call eval() first for deterministic actions. A policy
        with an auxiliary head also returns the head's prediction, "aux" (B, K) normalized: the
        values the decoder was conditioned on when the head feeds it, and otherwise still
        returned (the head costs one small MLP over tokens already encoded), so an evaluation
        can score a training-only head in the policy's own rollouts."""
        ctx, aux = self._encode(obs, with_aux=True)
        device = ctx.state_emb.device
        B = ctx.state_emb.shape[0]
        arm = _randn((B, self.horizon, self.arm_dim), generator, device) * noise_scale
        base = _randn((B, self.horizon, self.base_dim), generator, device) * noise_scale
        for i, t in enumerate(self.diffusion.inference_timesteps):
            if not cache and i > 0:
                ctx = self.decoder_context(obs)
            steps = torch.full((B,), t, device=device, dtype=torch.long)
            pred_arm, pred_base = self.decoder.denoise(arm, base, steps, ctx)
            arm = self.diffusion.step(pred_arm, t, arm)
            base = self.diffusion.step(pred_base, t, base)
        out = {"action_arm": arm, "action_base": base}
        if aux is not None:
            out["aux"] = aux.float()
        return out


def _randn(
    shape: Sequence[int], generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    if generator is None:
        return torch.randn(*shape, device=device)
    return torch.randn(*shape, generator=generator, device=generator.device).to(device)


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the steps with weight 1 (and all dims); 0 if none."""
    sq = (pred.float() - target.float()).pow(2).sum(dim=-1)
    denom = (weight.sum() * pred.shape[-1]).clamp(min=1.0)
    return (sq * weight).sum() / denom
