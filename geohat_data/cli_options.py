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

    return _stack(options)


def mshab_run_options() -> Callable[[Any], Any]:
    """--split, --allow-uneven-scenes, --check: MS-HAB's task plan split, its scene coverage,
    and the dry run that checks everything up to building the scene (`collect`, `evaluate`)."""
    return _stack(
        [
            click.option(
                "--split",
                type=click.Choice(["train", "val"]),
                default=None,
                help="MS-HAB task plans and spawns to use (default: the task's, train; evaluate "
                "held-out episodes with val).",
            ),
            click.option(
                "--allow-uneven-scenes",
                is_flag=True,
                help="MS-HAB: accept a --num-envs that is not a multiple of the task plan's "
                "scene count (some scenes then get more envs than others, some none).",
            ),
            click.option(
                "--check",
                is_flag=True,
                help="Check everything up to building the scene (task, checkpoint, assets, env "
                "kwargs against the installed ManiSkill and MS-HAB, scenes, env batching), print "
                "the plan and exit: 0 ready, 2 not.",
            ),
        ]
    )


def ray_options() -> Callable[[Any], Any]:
    """--ray, --ray-address: run the workers on Ray (`collect`, `convert`, `evaluate`); the
    function gets `ray_opts`, a `cluster.RayOptions` or None."""

    def to_options(ctx: click.Context, _param: Any, value: Any) -> Any:
        use = ctx.params.pop("use_ray", False)
        if not use and value is None:
            return None
        from geohat_data.cluster import RayOptions, RayUnavailableError, require_ray

        try:
            require_ray()
        except RayUnavailableError as exc:
            raise click.UsageError(str(exc)) from None
        return RayOptions(address=value)

    return _stack(
        [
            click.option(
                "--ray",
                "use_ray",
                is_flag=True,
                is_eager=True,
                help="Run the workers on Ray: a cluster at --ray-address or $RAY_ADDRESS, else a "
                "Ray instance started here (needs the [ray] extra). Everything is written "
                "here, by this process.",
            ),
            click.option(
                "--ray-address",
                "ray_opts",
                default=None,
                metavar="ADDR",
                callback=to_options,
                help="Ray cluster to use (implies --ray), e.g. auto, 10.0.0.1:6379 or "
                "ray://head:10001.",
            ),
        ]
    )


def _stack(options: list[Callable[[Any], Any]]) -> Callable[[Any], Any]:
    """One decorator applying `options` in order (the first is the first in --help)."""

    def apply(fn: Any) -> Any:
        for option in reversed(options):
            fn = option(fn)
        return fn

    return apply
