"""A training run's configuration, typed: `TrainingConfig` is the `training` section of a
pipelines/train/*.yaml file (optimizer, schedule, EMA, steps and intervals, and the loader knobs
as a `dataset.DatasetConfig`); `load_train_config` loads a whole file (the `model` section is
`policy.config.PolicyConfig`), validated against schemas/train.schema.json, every default filled.

Defaults are written once, in these dataclasses (the loader's in DatasetConfig); the YAML keeps
its flat layout (training/horizon, training/crop_size, ...), and `TrainingConfig.to_dict()` is
the dict a checkpoint stores as its `training_config`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from geohat_data.config import (
    ConfigError,
    deep_merge,
    load_with_base,
    resolve_pipeline,
    validate_against,
)
from geohat_data.dataset import DatasetConfig

SCHEMA = "train"


@dataclass(frozen=True)
class OptimizerConfig:
    name: str = "adamw"
    lr: float = 1.0e-4
    weight_decay: float = 1.0e-6
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1.0e-8


@dataclass(frozen=True)
class SchedulerConfig:
    """diffusers' `get_scheduler` name (cosine: linear warmup, then cosine to 0)."""

    name: str = "cosine"
    warmup_steps: int = 500


@dataclass(frozen=True)
class EMAConfig:
    """diffusers' EMAModel with the power-law warmup (decay = 1 - (1 + step / inv_gamma) ** -power,
    capped at max_value): diffusion_policy's and the paper's EMA (power 0.75)."""

    enabled: bool = True
    power: float = 0.75
    inv_gamma: float = 1.0
    min_value: float = 0.0
    max_value: float = 0.9999
    update_after_step: int = 0


def _training_data_default() -> DatasetConfig:
    # Training crops randomly and reads both cameras; the rest are the loader's defaults.
    return DatasetConfig(random_crop=True, cameras=("head", "wrist"))


@dataclass(frozen=True)
class TrainingConfig:
    """The `training` section. `data` holds its loader knobs (DatasetConfig.TRAINING_KEYS,
    flat in the YAML); `seed` seeds the run and the data order alike."""

    batch_size: int = 64
    max_steps: int = 30000
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    lr_scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)
    ema: EMAConfig = field(default_factory=EMAConfig)
    grad_clip_norm: float | None = None
    precision: str = "auto"
    n_action_steps: int = 8
    val_every_steps: int = 1000
    checkpoint_every_steps: int = 1000
    log_every_steps: int = 50
    # One worker hides batch building behind the training step (bench/bench_loader.py: 1.5-1.9x
    # over in-process with a 10 ms step, 2 workers no better on 2 CPUs); the main process builds
    # batches itself whenever that worker falls behind and a CPU is free.
    num_workers: int = 1
    data: DatasetConfig = field(default_factory=_training_data_default)

    def __post_init__(self) -> None:
        if self.n_action_steps > self.data.horizon:
            raise ConfigError(
                f"training/n_action_steps {self.n_action_steps} exceeds training/horizon "
                f"{self.data.horizon}"
            )

    @property
    def seed(self) -> int:
        return self.data.seed

    @classmethod
    def from_dict(cls, section: Mapping[str, Any] | None) -> TrainingConfig:
        """From a (partial) training section: missing keys take the defaults."""
        d = deep_merge(cls().to_dict(), dict(section or {}))
        data = DatasetConfig.from_training(d)
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name == "data":
                continue
            value = d[f.name]
            sub = {"optimizer": OptimizerConfig, "lr_scheduler": SchedulerConfig, "ema": EMAConfig}
            if f.name in sub:
                value = sub[f.name](**{k: _plain_tuple(v) for k, v in value.items()})
            kwargs[f.name] = value
        return cls(**kwargs, data=data)

    def to_dict(self) -> dict[str, Any]:
        """The flat section, as YAML states it and checkpoints store it (lists, not tuples)."""
        out: dict[str, Any] = {"seed": self.seed}
        for f in fields(self):
            if f.name == "data":
                continue
            value = getattr(self, f.name)
            if f.name in ("optimizer", "lr_scheduler", "ema"):
                value = {g.name: _plain_list(getattr(value, g.name)) for g in fields(value)}
            out[f.name] = value
        out.update(self.data.training_values())
        return out

    def replace(self, **changes: Any) -> TrainingConfig:
        """A copy with `changes`, given as training-section keys (e.g. batch_size, horizon)."""
        return TrainingConfig.from_dict({**self.to_dict(), **changes})


def _plain_tuple(x: Any) -> Any:
    return tuple(x) if isinstance(x, list) else x


def _plain_list(x: Any) -> Any:
    return list(x) if isinstance(x, tuple) else x


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """Command-line `--set KEY=VALUE` items -> {dotted key: value}; values are YAML (numbers,
    null, true, lists). Raises ConfigError naming an item that is not KEY=VALUE or whose value
    does not parse."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(
                f"--set expects KEY=VALUE (e.g. model.geometry.input=none), got {item!r}"
            )
        try:
            parsed = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: cannot parse the value: {exc}") from exc
        if isinstance(parsed, str):
            # YAML 1.1 reads 1e-3 (no dot) as a string; a number is what was meant.
            with contextlib.suppress(ValueError):
                parsed = float(parsed)
        out[key.strip()] = parsed
    return out


def apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any], source: str) -> None:
    """Set dotted keys ({"model.fusion": "addition", "training.max_steps": 100}) in place."""
    for dotted, value in overrides.items():
        keys = dotted.split(".")
        node = data
        for i, key in enumerate(keys[:-1]):
            child = node.setdefault(key, {})
            if not isinstance(child, dict):
                raise ConfigError(
                    f"{source}: override {dotted!r}: {'/'.join(keys[: i + 1])} is not a mapping"
                )
            node = child
        node[keys[-1]] = value


def load_train_config(
    name_or_path: str | Path, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Load `pipelines/train/<name>.yaml` (or a path), validate it, fill every default. A file
    with a `base` key is its base file with its own keys merged on top.

    Args:
        name_or_path: a bare name ("geohat_cpu_tiny") or a YAML/JSON file path.
        overrides: dotted keys applied before validation, e.g. {"model.fusion": "addition",
            "training.max_steps": 100} (the ablation switches from a command line).

    Returns:
        {"description": str, "model": complete PolicyConfig.to_dict(), "training": complete
        TrainingConfig.to_dict()}; the result validates against the schema again.

    Raises:
        ConfigError naming the file and the key at fault.
    """
    from geohat_data.policy.config import PolicyConfig

    path = resolve_pipeline("train", name_or_path)
    data = load_with_base("train", path)
    if overrides:
        apply_overrides(data, overrides, str(path))
    validate_against(data, SCHEMA, str(path))
    try:
        model = PolicyConfig.from_dict(data["model"], source=str(path)).to_dict()
        training = TrainingConfig.from_dict(data.get("training")).to_dict()
    except (ConfigError, ValueError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    return {"description": data.get("description", ""), "model": model, "training": training}
