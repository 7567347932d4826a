"""`RunMeta`: what ties a training run, its checkpoints and inference together, typed.

Every checkpoint stores `RunMeta.to_dict()` under checkpoint["geohat"] (plus the step and the EMA
state, see `module.GeoHATLitModule.checkpoint_payload`); `RunMeta.from_dict` reads it back, and
accepts every earlier version (version 1 is the first: this layout). A newer version than this
code knows is refused with a clear message.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from geohat_data.policy.config import PolicyConfig
from geohat_data.training.config import TrainingConfig

META_FORMAT = "geohat-policy"
META_VERSION = 1


class MetaVersionError(ValueError):
    """A checkpoint from a newer geohat-data, or not a GeoHAT checkpoint."""


@dataclass
class RunMeta:
    """A run's description.

    model / training: the configs it was trained with; state_dim, arm_dim, base_dim and
    camera_names: the policy's input and output sizes; rgb_dtype and image_size: the images it
    saw; pointmap: {"scale", "max_depth_m", "quant_scale"} of the training stores (quant_scale:
    their int16 fixed-scale PointMap codec, applied to live PointMaps); normalizers:
    GeoHATDataset.normalizers_dict() (state / action min-max, arm_dims, base_dims, embodiment);
    datasets: per store path, task, episodes, steps and the seeds of its episodes; split: the
    train / val split; policy: the policy class (`policy.factory.make_policy`); aux_dim: the
    training-only targets of the auxiliary head (training.aux_state; 0: none); init_from: the
    checkpoint a fine-tuning run started from (path, global_step, train_elapsed_s and its
    datasets; empty for a run from scratch)."""

    model: PolicyConfig
    training: TrainingConfig
    state_dim: int
    arm_dim: int
    base_dim: int
    camera_names: list[str]
    rgb_dtype: str = "uint8"
    image_size: list[int] = field(default_factory=lambda: [128, 128])
    pointmap: dict[str, Any] = field(default_factory=dict)
    normalizers: dict[str, Any] = field(default_factory=dict)
    datasets: list[dict[str, Any]] = field(default_factory=list)
    split: dict[str, Any] = field(default_factory=dict)
    config_name: str = ""
    description: str = ""
    policy: str = "geohat"
    aux_dim: int = 0
    init_from: dict[str, Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return self.training.data.horizon

    @property
    def n_action_steps(self) -> int:
        return self.training.n_action_steps

    @property
    def crop_size(self) -> int:
        return self.training.data.crop_size

    def to_dict(self) -> dict[str, Any]:
        """The plain-data form a checkpoint stores (version META_VERSION)."""
        return {
            "config_name": self.config_name,
            "description": self.description,
            "model_config": self.model.to_dict(),
            "training_config": self.training.to_dict(),
            "state_dim": int(self.state_dim),
            "arm_dim": int(self.arm_dim),
            "base_dim": int(self.base_dim),
            "camera_names": list(self.camera_names),
            "horizon": self.horizon,
            "n_action_steps": self.n_action_steps,
            "crop_size": self.crop_size,
            "rgb_dtype": self.rgb_dtype,
            "image_size": list(self.image_size),
            "pointmap": dict(self.pointmap),
            "normalizers": self.normalizers,
            "datasets": self.datasets,
            "split": self.split,
            "policy": self.policy,
            "aux_dim": int(self.aux_dim),
            "init_from": dict(self.init_from),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunMeta:
        """From a checkpoint payload (any version up to META_VERSION)."""
        fmt, version = d.get("format", META_FORMAT), int(d.get("version", 1))
        if fmt != META_FORMAT:
            raise MetaVersionError(f"not a GeoHAT policy checkpoint (format {fmt!r})")
        if version > META_VERSION:
            raise MetaVersionError(
                f"checkpoint format version {version} is newer than this geohat-data reads "
                f"({META_VERSION}): update geohat-data"
            )
        return cls(
            model=PolicyConfig.from_dict(d["model_config"]),
            training=TrainingConfig.from_dict(d["training_config"]),
            state_dim=int(d["state_dim"]),
            arm_dim=int(d["arm_dim"]),
            base_dim=int(d["base_dim"]),
            camera_names=list(d["camera_names"]),
            rgb_dtype=str(d.get("rgb_dtype", "uint8")),
            image_size=list(d.get("image_size", [128, 128])),
            pointmap=dict(d.get("pointmap", {})),
            normalizers=dict(d.get("normalizers", {})),
            datasets=list(d.get("datasets", [])),
            split=dict(d.get("split", {})),
            config_name=str(d.get("config_name", "")),
            description=str(d.get("description", "")),
            policy=str(d.get("policy", "geohat")),
            aux_dim=int(d.get("aux_dim", 0)),
            init_from=dict(d.get("init_from") or {}),
        )
