"""The `train` and `evaluate` subcommands of `geohat-data` (registered by geohat_data/cli.py with
`main.add_command(train_cmd)` / `main.add_command(evaluate_cmd)`): parse, call one library
function, print. Heavy imports stay inside the functions."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import NoReturn

import click

from geohat_data.cli_options import mshab_run_options, ray_options, sim_scene_options


def _fail(message: str, code: int = 2) -> NoReturn:
    click.echo(f"error: {message}", err=True)
    sys.exit(code)


def _parse_sets(items: tuple[str, ...]) -> dict[str, object]:
    """--set KEY=VALUE pairs (`training.config.parse_overrides`); a bad item fails the command."""
    from geohat_data.config import ConfigError
    from geohat_data.training.config import parse_overrides

    try:
        return parse_overrides(items)
    except ConfigError as exc:
        _fail(str(exc))


def _devices(value: str) -> int | str:
    return int(value) if value.isdigit() else value


@click.command("train")
@click.option(
    "--dataset",
    "datasets",
    multiple=True,
    required=True,
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Dataset store (repeatable: several stores of one embodiment are pooled).",
)
@click.option(
    "--config",
    default="geohat_paper",
    show_default=True,
    help="Training config: a name under pipelines/train/ (geohat_paper, "
    "geohat_cpu_tiny, geohat_cpu_fast) or a YAML path.",
)
@click.option(
    "-o",
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="Run folder (checkpoints/last.ckpt, logs); rerun to resume.",
)
@click.option(
    "--max-steps",
    type=int,
    default=None,
    help="Optimizer steps in total (default: the config's training/max_steps).",
)
@click.option(
    "--max-minutes",
    type=float,
    default=None,
    help="Also stop after this many minutes of training wall time (this start's); the "
    "learning-rate schedule still spans --max-steps.",
)
@click.option(
    "--lr-schedule-spans",
    type=click.Choice(["steps", "time"]),
    default="steps",
    show_default=True,
    help="time: the warmup + cosine schedule ends at --max-minutes (counted from the start, "
    "loading the data included): the run measures its speed as it goes and re-plans its last "
    "step, so a busy CPU neither cuts the schedule short nor leaves time unused; --max-steps, "
    "if given, caps it.",
)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config key, e.g. --set model.geometry.input=none "
    "--set training.optimizer.lr=3e-4 (repeatable).",
)
@click.option(
    "--devices",
    default="auto",
    show_default=True,
    help="Lightning devices: auto, a count (several GPUs train with DDP) or ids '0,1'.",
)
@click.option(
    "--accelerator",
    default="auto",
    show_default=True,
    type=click.Choice(["auto", "cpu", "gpu", "cuda"]),
)
@click.option(
    "--strategy",
    default="auto",
    show_default=True,
    help="Lightning strategy (auto: DDP on several devices).",
)
@click.option(
    "--num-nodes",
    type=int,
    default=1,
    show_default=True,
    help="Machines training together (Lightning's num_nodes): run the same command on each "
    "node under torchrun or SLURM, which give it its rank and the master address.",
)
@click.option(
    "--precision",
    default=None,
    type=click.Choice(["auto", "32", "bf16-mixed", "16-mixed"]),
    help="Default: the config's (auto = bf16-mixed on GPU, 32 on CPU).",
)
@click.option("--batch-size", type=int, default=None, help="Override training/batch_size.")
@click.option("--num-workers", type=int, default=None, help="Override training/num_workers.")
@click.option(
    "--backbone-weights",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="DINOv2 ViT-B/14 weights (.pth or .safetensors) for a fresh run.",
)
@click.option(
    "--cache",
    type=click.Choice(["auto", "ram", "mmap"]),
    default="auto",
    show_default=True,
    help="Where the training data lives: RAM, or a memory-mapped disk cache "
    "(auto: RAM while it takes under a quarter of it).",
)
@click.option(
    "--keep-checkpoints",
    is_flag=True,
    help="Keep every training/checkpoint_every_steps checkpoint (checkpoints/stepNNNNNNN.ckpt), "
    "to evaluate success against training time; default: last.ckpt and best.ckpt only.",
)
@click.option(
    "--init-from",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Fine-tune: start from this checkpoint's (EMA) weights with a fresh optimizer and "
    "schedule, normalizing with its statistics (e.g. after adding DAgger episodes); use its "
    "config and --set values.",
)
@click.option("--no-resume", is_flag=True, help="Refuse to continue a run already in --out.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train_cmd(
    datasets: tuple[Path, ...],
    config: str,
    out_dir: Path,
    max_steps: int | None,
    max_minutes: float | None,
    lr_schedule_spans: str,
    sets: tuple[str, ...],
    devices: str,
    accelerator: str,
    strategy: str,
    num_nodes: int,
    precision: str | None,
    batch_size: int | None,
    num_workers: int | None,
    backbone_weights: Path | None,
    cache: str,
    keep_checkpoints: bool,
    init_from: Path | None,
    no_resume: bool,
    no_progress: bool,
) -> None:
    """Train GeoHAT on one or more datasets: AdamW with warmup + cosine, EMA weights for
    validation and in every checkpoint (with the normalizers, embodiment and model config, so
    <out>/checkpoints/last.ckpt alone runs the policy). Rerun the same command to resume."""
    from geohat_data.config import ConfigError
    from geohat_data.store.reader import StoreError
    from geohat_data.training.checkpoint import CheckpointError
    from geohat_data.training.train import train

    try:
        result = train(
            list(datasets),
            config,
            out_dir,
            max_steps=max_steps,
            max_time_s=None if max_minutes is None else 60.0 * max_minutes,
            lr_schedule_spans=lr_schedule_spans,
            devices=_devices(devices),
            accelerator=accelerator,
            strategy=strategy,
            num_nodes=num_nodes,
            precision=precision,
            overrides=_parse_sets(sets) or None,
            batch_size=batch_size,
            num_workers=num_workers,
            backbone_weights=backbone_weights,
            cache=cache,
            resume=not no_resume,
            progress=not no_progress,
            keep_checkpoints=keep_checkpoints,
            init_from=init_from,
        )
    except KeyboardInterrupt:
        click.echo(f"\ninterrupted: rerun the same command to resume from {out_dir}", err=True)
        sys.exit(130)
    except (
        ConfigError,
        CheckpointError,
        StoreError,
        FileExistsError,
        FileNotFoundError,
        ValueError,
    ) as exc:
        _fail(str(exc))
    click.echo(result.summary())


@click.command("evaluate")
@click.option(
    "--checkpoint",
    "checkpoints",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="A training checkpoint (<run>/checkpoints/last.ckpt); repeat it to evaluate several "
    "on the same seeds.",
)
@click.option(
    "--run",
    "run_dir",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    default=None,
    help="A training run folder: evaluate its checkpoints (step*.ckpt, kept with "
    "--keep-checkpoints, and last.ckpt) and plot success against training time.",
)
@click.option(
    "--every-minutes",
    type=float,
    default=None,
    help="With --run: only the first checkpoint after every M minutes of training (and the last).",
)
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Several checkpoints: where to write the success-vs-training-time PNG "
    "(default: <run>/success_vs_time.png).",
)
@click.option("--task", "task_name", required=True, help="A task from `geohat-data tasks`.")
@click.option(
    "--episodes", type=int, default=100, show_default=True, help="Unseen episodes per run."
)
@click.option(
    "--runs",
    type=int,
    default=3,
    show_default=True,
    help="Runs (each on its own seeds); the success rate is mean +- std over them.",
)
@click.option(
    "--seed-offset",
    type=int,
    default=None,
    help="First evaluation seed (default 10,000,000: far from collection seeds).",
)
@click.option(
    "--max-steps",
    type=int,
    default=None,
    help="Step limit per episode (default: the task's max_steps).",
)
@click.option(
    "--depth-noise-mm",
    type=float,
    default=0.0,
    show_default=True,
    help="Test-time Gaussian noise on the raw depth, std in mm (paper: 100, 200, 500).",
)
@click.option(
    "--depth-dropout",
    type=float,
    default=0.0,
    show_default=True,
    help="Test-time fraction of depth pixels dropped in random regions (paper: 0.1, 0.2, 0.5).",
)
@click.option(
    "--n-action-steps",
    type=int,
    default=None,
    help="Actions executed per predicted chunk (default: the checkpoint's "
    "training/n_action_steps, 8 of 16).",
)
@click.option(
    "--noise-scale",
    type=float,
    default=1.0,
    show_default=True,
    help="Scale of the sampler's starting noise: 1 samples as trained, 0 gives one "
    "deterministic chunk per observation.",
)
@click.option(
    "--base-replan-steps",
    type=int,
    default=None,
    help="Also predict every K executed steps inside a chunk and take only the new chunk's "
    "base actions (the arm keeps its plan); K < --n-action-steps. Default: never.",
)
@click.option(
    "--save-videos",
    type=int,
    default=0,
    show_default=True,
    help="Write MP4s of the first N episodes of the first run.",
)
@click.option(
    "--video-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Folder for the videos (default: beside the checkpoint, eval_videos/).",
)
@click.option(
    "--workers",
    type=int,
    default=None,
    help="CPU worker processes, one env each (default: one per core); 0 runs in this "
    "process over --num-envs envs (GPU sim).",
)
@click.option("--num-envs", type=int, default=None, help="Envs batched in-process (--workers 0).")
@click.option(
    "--device", default=None, help="Policy device in this process (default: cuda if available)."
)
@sim_scene_options(checkpoints_param="checkpoint_root")
@click.option(
    "--json-out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the full report (every episode) as JSON.",
)
@click.option(
    "--allow-seen-seeds", is_flag=True, help="Evaluate even on seeds of training episodes."
)
@mshab_run_options()
@ray_options()
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def evaluate_cmd(
    checkpoints: tuple[Path, ...],
    run_dir: Path | None,
    every_minutes: float | None,
    plot: Path | None,
    task_name: str,
    episodes: int,
    runs: int,
    seed_offset: int | None,
    max_steps: int | None,
    depth_noise_mm: float,
    depth_dropout: float,
    n_action_steps: int | None,
    noise_scale: float,
    base_replan_steps: int | None,
    save_videos: int,
    video_dir: Path | None,
    workers: int | None,
    num_envs: int | None,
    device: str | None,
    sim_backend: str | None,
    asset_dir: Path | None,
    checkpoint_root: Path | None,
    json_out: Path | None,
    allow_seen_seeds: bool,
    split: str | None,
    allow_uneven_scenes: bool,
    check: bool,
    ray_opts: object,
    no_progress: bool,
) -> None:
    """Roll a trained policy out in TASK's env on unseen seeds (predict 16 actions, execute 8)
    and print the success rate, mean +- std over runs, as the paper reports it. MS-HAB tasks
    run full 200-step episodes on MS-HAB's task plans (`--split val`: its held-out ones).
    Several checkpoints (`--checkpoint` repeated, or `--run`) are evaluated on the same seeds,
    then tabled and plotted against training time."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from geohat_data.config import ConfigError
    from geohat_data.sim.evaluate import EVAL_SEED_OFFSET, check_evaluation, evaluate
    from geohat_data.training.checkpoint import CheckpointError

    if not checkpoints and run_dir is None:
        raise click.UsageError("give --checkpoint FILE (repeatable) or --run DIR")
    if every_minutes is not None and run_dir is None:
        raise click.UsageError("--every-minutes selects among a --run folder's checkpoints")
    if run_dir is not None or len(checkpoints) > 1:
        _evaluate_several(checkpoints, run_dir, every_minutes, plot, task_name, json_out, check, dict(
            episodes=episodes, runs=runs,
            seed_offset=EVAL_SEED_OFFSET if seed_offset is None else seed_offset,
            depth_noise_mm=depth_noise_mm, depth_dropout=depth_dropout, max_steps=max_steps,
            n_action_steps=n_action_steps, noise_scale=noise_scale,
            base_replan_steps=base_replan_steps, workers=workers, num_envs=num_envs, device=device, sim_backend=sim_backend,
            asset_dir=asset_dir, checkpoint_root=checkpoint_root, split=split,
            allow_uneven_scenes=allow_uneven_scenes, allow_seen_seeds=allow_seen_seeds,
            progress=not no_progress, ray=ray_opts,
        ))  # fmt: skip
        return
    checkpoint = checkpoints[0]

    if check:
        try:
            plan = check_evaluation(
                checkpoint,
                task_name,
                episodes=episodes * runs,
                workers=workers,
                num_envs=num_envs,
                sim_backend=sim_backend,
                asset_dir=asset_dir,
                checkpoint_root=checkpoint_root,
                split=split,
                allow_uneven_scenes=allow_uneven_scenes,
            )
        except (ConfigError, ValueError) as exc:
            _fail(str(exc))
        click.echo(plan.format())
        sys.exit(0 if plan.ok else 2)

    try:
        from geohat_data.sim.mshab_env import MSHABRequirementsError
    except ImportError:  # gymnasium missing: MS-HAB tasks fail later with their own message
        MSHABRequirementsError = RuntimeError  # noqa: N806

    try:
        report = evaluate(
            checkpoint,
            task_name,
            episodes=episodes,
            runs=runs,
            seed_offset=EVAL_SEED_OFFSET if seed_offset is None else seed_offset,
            depth_noise_mm=depth_noise_mm,
            depth_dropout=depth_dropout,
            n_action_steps=n_action_steps,
            noise_scale=noise_scale,
            base_replan_steps=base_replan_steps,
            save_videos=save_videos,
            video_dir=video_dir,
            max_steps=max_steps,
            workers=workers,
            num_envs=num_envs,
            device=device,
            sim_backend=sim_backend,
            asset_dir=asset_dir,
            checkpoint_root=checkpoint_root,
            split=split,
            allow_uneven_scenes=allow_uneven_scenes,
            allow_seen_seeds=allow_seen_seeds,
            progress=not no_progress,
            json_out=json_out,
            ray=ray_opts,
        )
    except KeyboardInterrupt:
        click.echo("\ninterrupted", err=True)
        sys.exit(130)
    except MSHABRequirementsError as exc:
        _fail(str(exc))
    except (ConfigError, CheckpointError, ValueError, RuntimeError) as exc:
        _fail(str(exc))
    click.echo(report.summary())
    if report.videos:
        click.echo("videos:\n  " + "\n  ".join(report.videos))
    if json_out is not None:
        click.echo(f"report: {json_out}")
    else:
        click.echo(
            json.dumps(
                {"success_mean": report.mean, "success_std": report.std, "per_run": report.per_run}
            )
        )


def _evaluate_several(
    checkpoints: tuple[Path, ...],
    run_dir: Path | None,
    every_minutes: float | None,
    plot: Path | None,
    task_name: str,
    json_out: Path | None,
    check: bool,
    kwargs: dict,
) -> None:
    """`evaluate --run` / repeated `--checkpoint`: each on the same seeds, a table, a plot."""
    from geohat_data.config import ConfigError
    from geohat_data.sim.evaluate_run import (
        describe_checkpoint,
        evaluate_checkpoints,
        format_table,
        plot_success,
        run_checkpoints,
    )
    from geohat_data.sim.evaluate_run import every_minutes as select_every
    from geohat_data.training.checkpoint import CheckpointError

    if check:
        raise click.UsageError("--check takes one --checkpoint")
    try:
        chosen = [describe_checkpoint(c) for c in checkpoints]
        if run_dir is not None:
            found = run_checkpoints(run_dir)
            chosen += select_every(found, every_minutes) if every_minutes else found
        click.echo(
            f"evaluating {len(chosen)} checkpoint(s): "
            + ", ".join(f"{c.path.name} (step {c.global_step})" for c in chosen)
        )
        evals = evaluate_checkpoints(chosen, task_name, json_out=json_out, **kwargs)
    except KeyboardInterrupt:
        click.echo("\ninterrupted", err=True)
        sys.exit(130)
    except (ConfigError, CheckpointError, FileNotFoundError, ValueError, RuntimeError) as exc:
        _fail(str(exc))
    for e in evals:
        click.echo(f"{e.checkpoint.path}: {e.report.summary()}")
    click.echo(format_table(evals))
    if plot is None:
        base = run_dir if run_dir is not None else chosen[0].path.resolve().parent.parent
        plot = base / "success_vs_time.png"
    click.echo(f"plot: {plot_success(evals, plot)}")
    if json_out is not None:
        click.echo(f"report: {json_out}")
