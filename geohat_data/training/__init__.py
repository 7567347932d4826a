"""GeoHAT training and evaluation: Lightning module and data module, checkpoints, `train`,
`evaluate`, and the `geohat-data train` / `evaluate` commands.

Public API (imported lazily: Lightning loads only with the training side, not for
`load_policy`): train, TrainResult, evaluate, EvalReport, EVAL_SEED_OFFSET, eval_seeds,
load_policy, RunnablePolicy, read_checkpoint, CheckpointError, GeoHATLitModule,
GeoHATDataModule, ObservationConverter.
"""

from __future__ import annotations

import sys
from importlib import import_module
from types import ModuleType
from typing import Any

_EXPORTS = {
    "train": "geohat_data.training.train",
    "TrainResult": "geohat_data.training.train",
    "evaluate": "geohat_data.sim.evaluate",
    "EvalReport": "geohat_data.sim.evaluate",
    "EVAL_SEED_OFFSET": "geohat_data.sim.evaluate",
    "eval_seeds": "geohat_data.sim.evaluate",
    "load_policy": "geohat_data.training.checkpoint",
    "RunnablePolicy": "geohat_data.training.checkpoint",
    "read_checkpoint": "geohat_data.training.checkpoint",
    "CheckpointError": "geohat_data.training.checkpoint",
    "GeoHATLitModule": "geohat_data.training.module",
    "GeoHATDataModule": "geohat_data.training.datamodule",
    "ObservationConverter": "geohat_data.sim.policy_input",
}
# Functions that share their name with their submodule (train.py: train, evaluate.py: evaluate).
_SHADOWED = {"train", "evaluate"}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'geohat_data.training' has no attribute {name!r}")


class _Package(ModuleType):
    def __setattr__(self, name: str, value: Any) -> None:
        # Importing a submodule binds it as an attribute of the package; for `train` and
        # `evaluate` that would hide the function of the same name from
        # `from geohat_data.training import train`. The submodule stays in sys.modules.
        if name in _SHADOWED and isinstance(value, ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
