"""Click options that several commands share, declared once."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click


def sim_scene_options(checkpoints_param: str = "checkpoints") -> Callable[[Any], Any]:
    """--sim-backend, --asset-dir, --checkpoints: how `collect` and `evaluate` reach a task's
    scene and (MS-HAB) expert checkpoints. `checkpoints_param` names the function argument
    that --checkpoints fills."""
    options = [
        click.option(
            "--sim-backend",
            type=click.Choice(["cpu", "gpu"]),
            default=None,
            help="Override the task's simulation backend.",
        ),
        click.option(
            "--asset-dir",
            type=click.Path(path_type=Path),
            default=None,
            help="ManiSkill asset folder (default: $MS_ASSET_DIR/data or ~/.maniskill/data).",
        ),
        click.option(
            "--checkpoints",
            checkpoints_param,
            type=click.Path(path_type=Path),
            default=None,
            help="MS-HAB checkpoint root (default: $GEOHAT_MSHAB_CHECKPOINTS, "
            "<asset-dir>/mshab_checkpoints or ./mshab_checkpoints).",
        ),
    ]

    def apply(fn: Any) -> Any:
        for option in reversed(options):
            fn = option(fn)
        return fn

    return apply
