"""Locate the project's declarative files (`pipelines/`, `schemas/`), in a checkout or installed.

`pipelines/` and `schemas/` sit at the repository's top level; a wheel installs them inside the
package as `geohat_data/pipelines` and `geohat_data/schemas` (see pyproject.toml). A source
checkout or an editable install finds them beside the package.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def _data_dir(name: str) -> Path:
    candidates = (_PACKAGE_DIR / name, _PACKAGE_DIR.parent / name)
    for path in candidates:
        if path.is_dir():
            return path
    raise FileNotFoundError(
        f"geohat-data cannot find its '{name}/' folder (looked in {candidates[0]} and "
        f"{candidates[1]}); reinstall the package (`pip install -e .` in a checkout)"
    )


def pipelines_dir() -> Path:
    """The folder of task, conversion, layout and training definitions."""
    return _data_dir("pipelines")


def schemas_dir() -> Path:
    """The folder of JSON Schemas."""
    return _data_dir("schemas")
