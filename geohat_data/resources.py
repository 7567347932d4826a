"""Locate the project's declarative files (`pipelines/`, `schemas/`), in a checkout or installed.

`pipelines/` and `schemas/` sit at the repository's top level and are installed as the data
packages `geohat_data.pipelines` and `geohat_data.schemas` (see pyproject.toml), so the same
lookup works for an editable install, a wheel and a plain source checkout.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

_CHECKOUT_ROOT = Path(__file__).resolve().parent.parent


def _data_dir(name: str) -> Path:
    try:
        found = importlib.resources.files(f"geohat_data.{name}")
        path = Path(str(found))
        if path.is_dir():
            return path
    except (ModuleNotFoundError, TypeError):
        pass
    path = _CHECKOUT_ROOT / name
    if path.is_dir():
        return path
    raise FileNotFoundError(
        f"geohat-data cannot find its '{name}/' folder (looked in the installed package "
        f"geohat_data.{name} and in {path}); reinstall with `pip install -e .`"
    )


def pipelines_dir() -> Path:
    """The folder of task, conversion, layout and training definitions."""
    return _data_dir("pipelines")


def schemas_dir() -> Path:
    """The folder of JSON Schemas."""
    return _data_dir("schemas")
