"""GeoHAT policy: DINOv2 + LoRA, Fourier spatial encoder, gated fusion, hybrid whole-body decoder.

Public API (imported lazily, so loading a training config does not import torch):
GeoHATPolicy, PolicyConfig, make_policy (the training config loader is training.config).

One file per component: vit.py (backbone with the official DINOv2 names), lora.py, fourier.py,
fusion.py, decoder.py, diffusion.py, geohat.py (the policy), config.py, factory.py (the one
seam that builds a policy from a run's meta).
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "GeoHATPolicy": "geohat_data.policy.geohat",
    "PolicyConfig": "geohat_data.policy.config",
    "make_policy": "geohat_data.policy.factory",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'geohat_data.policy' has no attribute {name!r}")
