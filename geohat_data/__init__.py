"""geohat-data: datasets, demo collection and training for GeoHAT.

Public API (imported lazily, so `import geohat_data` stays light and torch loads only when
GeoHATDataset is used): GeoHATDataset, DatasetConfig, Normalizer, pointmap_from_depth, patch_statistics, EpisodeWriter,
open_store, validate_store, Embodiment, Episode, CameraFrames.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "GeoHATDataset": "geohat_data.dataset",
    "DatasetConfig": "geohat_data.dataset",
    "Normalizer": "geohat_data.normalize",
    "pointmap_from_depth": "geohat_data.geometry",
    "patch_statistics": "geohat_data.geometry",
    "EpisodeWriter": "geohat_data.store.writer",
    "open_store": "geohat_data.store.reader",
    "validate_store": "geohat_data.store.validate",
    "Embodiment": "geohat_data.embodiment",
    "Episode": "geohat_data.episode",
    "CameraFrames": "geohat_data.episode",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'geohat_data' has no attribute {name!r}")
