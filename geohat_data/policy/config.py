"""Policy configuration: the PolicyConfig dataclasses, the `model` section of a
pipelines/train/*.yaml file (validated by `schemas/train.schema.json`; the whole file is loaded
by `training.config.load_train_config`). Defaults are the paper's values, so a file only states
what it changes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

from geohat_data.config import ConfigError, validate_against

SCHEMA = "train"

FUSION_MODES = ("gated", "addition", "concatenation")
GEOMETRY_INPUTS = ("pointmap", "none")
ACTION_REPRESENTATIONS = ("hybrid", "single_stream", "ordered_stream")


@dataclass
class LoRAConfig:
    """Low-rank adapters on the backbone's attention projections (rank 0 = none)."""

    rank: int = 16
    alpha: float = 16.0
    dropout: float = 0.1
    targets: tuple[str, ...] = ("qkv", "proj")


@dataclass
class VisionConfig:
    """DINOv2-style ViT; defaults are ViT-B/14 as released (518 px, 37 x 37 positional grid)."""

    backbone: str = "dinov2"
    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pretrain_grid: int = 37
    layerscale_init: float = 1.0
    weights: str | None = None
    freeze: bool = True
    lora: LoRAConfig = field(default_factory=LoRAConfig)


@dataclass
class GeometryConfig:
    """Fourier spatial encoder over per-patch PointMap statistics."""

    input: str = "pointmap"
    num_bands: int = 4
    hidden_dims: tuple[int, ...] = (768, 1024)


@dataclass
class DecoderConfig:
    """Hybrid whole-body action decoder."""

    num_blocks: int = 24
    num_heads: int = 8
    mlp_ratio: float = 4.0
    top_k: int | None = 64
    action_representation: str = "hybrid"
    state_hidden_dim: int = 2048
    timestep_freq_dim: int = 256
    dropout: float = 0.0


@dataclass
class DiffusionConfig:
    """Noise schedule and sampler (diffusers DDPM for training, DDIM for inference)."""

    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0


@dataclass
class LossConfig:
    """lambda_arm and lambda_base of the paper's objective."""

    arm_weight: float = 1.0
    base_weight: float = 1.0


@dataclass
class AuxiliaryConfig:
    """The auxiliary head, built when the run has targets (training.aux_state): attention
    pooling over the fused visual tokens -> the K targets, trained with weight * MSE beside the
    diffusion loss (not in the paper: it makes the encoder find what the targets locate, e.g.
    the object). feed_decoder: the prediction joins the state condition of the decoder (at
    inference too), so the decoder is told what the head sees. teacher_forcing (with
    feed_decoder): in training steps the decoder is conditioned on the recorded targets
    instead, as a privileged-state policy is, and the head learns from its own loss only;
    validation and inference use the prediction."""

    weight: float = 1.0
    feed_decoder: bool = False
    teacher_forcing: bool = False


@dataclass
class PolicyConfig:
    """Every size and switch of GeoHATPolicy; `from_dict` / `to_dict` map to a YAML model section."""

    hidden_dim: int = 512
    vision: VisionConfig = field(default_factory=VisionConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    fusion: str = "gated"
    camera_embedding: bool = True
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    auxiliary: AuxiliaryConfig = field(default_factory=AuxiliaryConfig)

    def __post_init__(self) -> None:
        # Constraints between keys, which the schema cannot express.
        v, d = self.vision, self.decoder
        if v.embed_dim % v.num_heads:
            raise ConfigError(
                f"model/vision/embed_dim {v.embed_dim} is not a multiple of "
                f"model/vision/num_heads {v.num_heads}"
            )
        if self.hidden_dim % d.num_heads:
            raise ConfigError(
                f"model/hidden_dim {self.hidden_dim} is not a multiple of "
                f"model/decoder/num_heads {d.num_heads}"
            )
        if self.fusion not in FUSION_MODES:
            raise ConfigError(f"model/fusion must be one of {FUSION_MODES}, got {self.fusion!r}")
        if self.geometry.input not in GEOMETRY_INPUTS:
            raise ConfigError(
                f"model/geometry/input must be one of {GEOMETRY_INPUTS}, got {self.geometry.input!r}"
            )
        if d.action_representation not in ACTION_REPRESENTATIONS:
            raise ConfigError(
                f"model/decoder/action_representation must be one of {ACTION_REPRESENTATIONS}, "
                f"got {d.action_representation!r}"
            )
        if self.diffusion.num_inference_steps > self.diffusion.num_train_timesteps:
            raise ConfigError(
                f"model/diffusion/num_inference_steps {self.diffusion.num_inference_steps} exceeds "
                f"num_train_timesteps {self.diffusion.num_train_timesteps}"
            )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, source: str = "model config") -> PolicyConfig:
        """Validate a model section against the schema and fill the paper's defaults."""
        d = {} if d is None else dict(d)
        validate_against({"model": d}, SCHEMA, source)
        return _build(cls, d)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (lists, not tuples): YAML/JSON-serializable, `from_dict` round-trips it."""
        return _plain(asdict(self))

    @property
    def uses_geometry(self) -> bool:
        return self.geometry.input == "pointmap"


def _build(cls: type, d: Mapping[str, Any]) -> Any:
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in d:
            continue
        value = d[f.name]
        default = f.default_factory() if callable(f.default_factory) else f.default
        if is_dataclass(default) and isinstance(value, Mapping):
            value = _build(type(default), value)
        elif isinstance(default, tuple) and value is not None:
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x
