"""GeoHAT policy: DINOv2 + LoRA, Fourier spatial encoder, gated fusion, hybrid whole-body decoder.

Public API (imported lazily, so loading a training config does not import torch):
GeoHATPolicy, PolicyConfig, load_train_config, DEFAULT_TRAINING.

One file per component: vit.py (backbone with the official DINOv2 names), lora.py, fourier.py,
fusion.py, decoder.py, diffusion.py, geohat.py (the policy), config.py.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "GeoHATPolicy": "geohat_data.policy.geohat",
    "PolicyConfig": "geohat_data.policy.config",
    "load_train_config": "geohat_data.policy.config",
    "DEFAULT_TRAINING": "geohat_data.policy.config",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'geohat_data.policy' has no attribute {name!r}")
