"""The `geohat-data` command line: parses arguments, calls one library entry point, prints."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import click

from geohat_data import __version__
from geohat_data.cli_options import mshab_run_options, ray_options, sim_scene_options

# geohat_data.export's built-in formats (tests/test_export.py checks they agree), listed here so
# the command line loads without numpy or zarr.
EXPORT_FORMATS = ("lerobot", "diffusion_policy", "robomimic", "mcap")


def _fail(message: str, code: int = 2) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(code)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="geohat-data")
def main() -> None:
    """Datasets and training for GeoHAT: collect expert demonstrations, convert recordings,
    inspect and validate zarr datasets, train the policy and evaluate it in simulation."""


@main.command()
@click.argument("path", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@click.option(
    "--episodes",
    "list_episodes",
    is_flag=True,
    help="List the episodes instead: index, length, success step, seed, source (file), label.",
)
def info(path: Path, as_json: bool, list_episodes: bool) -> None:
    """Summarize the dataset at PATH: episodes, steps, arrays (shape, dtype, chunks, size on
    disk), bytes per step, episode lengths and success steps; `--episodes` lists the episodes
    (to pick what to edit or view)."""
    from geohat_data.store.info import (
        episode_table,
        format_episode_table,
        format_info,
        store_info,
    )
    from geohat_data.store.reader import StoreError

    try:
        data: Any = episode_table(path) if list_episodes else store_info(path)
    except StoreError as exc:
        _fail(str(exc))
    if as_json:
        click.echo(json.dumps(data, indent=2))
    else:
        click.echo(format_episode_table(data) if list_episodes else format_info(data))


@main.command()
@click.argument("path", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@click.option("--no-images", is_flag=True, help="Skip the per-pixel PointMap checks (fast).")
@click.option(
    "--deep",
    is_flag=True,
    help="Also read every chunk of every array and check its crc32c checksum: lists each "
    "damaged chunk with the episodes it touches (reads the whole dataset).",
)
def validate(path: Path, as_json: bool, no_images: bool, deep: bool) -> None:
    """Check the dataset at PATH against schemas/dataset.schema.json and the format invariants
    (lengths, monotonic episode ends, finite values, PointMaps zero exactly where invalid,
    complete attributes, statistics). Exits 1 when any error is found."""
    from geohat_data.store.validate import validate_store

    report = validate_store(
        path, images=not no_images, deep=deep, progress=not as_json and sys.stderr.isatty()
    )
    if as_json:
        click.echo(json.dumps(report.to_dict(), indent=2))
    else:
        for err in report.errors:
            click.echo(f"ERROR {err}")
        for note in report.notes:
            click.echo(f"note  {note}")
        s = report.summary
        status = "valid" if report.ok else f"INVALID ({len(report.errors)} error(s))"
        unread = "" if deep else " (RGB chunks not read: --deep reads and checks every chunk)"
        click.echo(
            f"{path}: {status}; {s.get('episodes', '?')} episodes, {s.get('steps', '?')} steps"
            + (unread if report.ok else "")
        )
    sys.exit(0 if report.ok else 1)


@main.command()
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(path_type=Path),
    required=True,
    help="Dataset to write (created, or appended to: recordings already in it are skipped).",
)
@click.option(
    "--task", default=None, help="Task name stored in the dataset (default: from the recording)."
)
@click.option(
    "--config",
    default=None,
    help="Conversion definition: for .h5 a name under pipelines/convert/ (default maniskill_h5), "
    "for ROS bags a topic map under pipelines/real/ (default airbot_woosh); or a YAML path.",
)
@click.option(
    "--camera",
    "camera_map",
    multiple=True,
    metavar="RECORDED=NAME",
    help="Map a recorded camera to a dataset camera, e.g. fetch_head=head (repeatable).",
)
@click.option(
    "--keep-failed", is_flag=True, help="Keep episodes that never succeed (skipped by default)."
)
@click.option("--no-truncate", is_flag=True, help="Keep steps after the first success.")
@click.option(
    "--privileged-extra",
    "privileged_extras",
    multiple=True,
    metavar="TERM",
    help="Append an extra/<TERM> observation to the state (place tasks: obj_pose_wrt_base, "
    "goal_pos_wrt_base, is_grasped). Repeatable.",
)
@click.option(
    "--zero-head-actions", is_flag=True, help="Zero the head action dims, as MS-HAB does."
)
@click.option(
    "--no-clip-actions", is_flag=True, help="Store actions as recorded, not clipped to [-1, 1]."
)
@click.option(
    "--workers",
    type=int,
    default=None,
    help="ROS bags: processes decoding recordings while this one writes (default: usable CPUs "
    "- 1, at least 1, from 6 recordings on; 1: decode and write in this process).",
)
@click.option(
    "--full-hash",
    is_flag=True,
    help="ROS bags: identify recordings by a hash of every byte (default: a sampled hash).",
)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@ray_options()
def convert(
    inputs: tuple[Path, ...],
    out: Path,
    task: str | None,
    config: str | None,
    camera_map: tuple[str, ...],
    keep_failed: bool,
    no_truncate: bool,
    privileged_extras: tuple[str, ...],
    zero_head_actions: bool,
    no_clip_actions: bool,
    workers: int | None,
    full_hash: bool,
    no_progress: bool,
    ray_opts: Any,
) -> None:
    """Convert recordings into a dataset. INPUTS: ManiSkill RecordEpisode / MS-HAB .h5 files
    (each with its .json sidecar beside it), or ROS bags: folders of recordings (one per
    episode), ROS1 .bag files, ROS2 bag folders, .db3 or .mcap files. Bags are aligned on the
    embodiment's control grid by the topic map (`inspect-bag` lists a bag's topics)."""
    from geohat_data.cluster import RayUnavailableError
    from geohat_data.config import ConfigError
    from geohat_data.sources.bags import BagConvertError
    from geohat_data.sources.recordings import convert_recordings
    from geohat_data.store.lock import StoreLockedError
    from geohat_data.store.reader import StoreError

    h5_options: dict = {}
    if camera_map:
        try:
            h5_options["cameras"] = dict(item.split("=", 1) for item in camera_map)
        except ValueError:
            _fail(f"--camera expects RECORDED=NAME, got {camera_map}")
    if keep_failed:
        h5_options["keep_failed"] = True
    if no_truncate:
        h5_options["truncate_at_success"] = False
    if privileged_extras:
        h5_options["privileged_extras"] = list(privileged_extras)
    if zero_head_actions:
        h5_options["zero_head_actions"] = True
    if no_clip_actions:
        h5_options["clip_actions"] = False
    try:
        results = convert_recordings(
            inputs,
            out,
            task=task,
            config=config,
            workers=workers,
            full_hash=full_hash,
            progress=not no_progress,
            ray=ray_opts,
            **h5_options,
        )
    except (
        BagConvertError,
        ConfigError,
        StoreError,
        StoreLockedError,
        ValueError,
        RayUnavailableError,
    ) as exc:
        _fail(str(exc))
    failed = 0
    for result in results:
        if result.error is not None:
            click.echo(f"error: {result.error}", err=True)
            failed += 1
            continue
        report = result.report
        click.echo(report.summary())
        failed += int(getattr(report, "failed", 0) > 0)
        if result.converted_nothing:
            click.echo(
                f"warning: {result.inputs[0]}: no episode was converted (see the skips above)",
                err=True,
            )
    sys.exit(1 if failed else 0)


@main.command("inspect-bag")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@click.option(
    "--gap-s",
    type=float,
    default=None,
    help="Report intervals without messages longer than this (default: max(0.1 s, 5 periods)).",
)
def inspect_bag(path: Path, as_json: bool, gap_s: float | None) -> None:
    """List the topics of the recording(s) at PATH (a .bag, a ROS2 bag folder, a .db3 / .mcap
    file, or a folder of recordings): message type, count, rate, jitter, clock (header stamps or
    bag time) and gaps, to write a topic map for `convert --config`."""
    from geohat_data.sources.bags import (
        BagError,
        find_recordings,
        format_inspect,
        inspect_recording,
    )

    recordings, problems = find_recordings([path])
    if not recordings:
        _fail(f"{path}: no recordings found" + "".join(f"; {p}" for p in problems))
    results, failed = [], 0
    for rec in recordings:
        try:
            results.append(inspect_recording(rec, gap_s=gap_s))
        except BagError as exc:
            click.echo(f"error: {exc}", err=True)
            failed += 1
    if as_json:
        click.echo(json.dumps(results, indent=2))
    else:
        click.echo("\n\n".join(format_inspect(r) for r in results))
    sys.exit(1 if failed or problems else 0)


@main.command()
@click.option(
    "-o",
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=Path("geohat_demo"),
    show_default=True,
    help="Folder for the recording and the dataset.",
)
@click.option("--episodes", default=3, show_default=True, help="Episodes to record.")
@click.option("--steps", default=40, show_default=True, help="Steps per episode.")
@click.option("--seed", default=0, show_default=True)
def demo(out_dir: Path, episodes: int, steps: int, seed: int) -> None:
    """Offline end-to-end run: record a few Fetch episodes in ManiSkill's built-in PickCube scene
    with ManiSkill's own RecordEpisode wrapper (random smooth actions), convert them into a
    dataset, validate it and print `info`. Needs no download and no GPU."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from geohat_data.sources.maniskill_h5 import convert_h5
    from geohat_data.sources.record_demo import record_demo_episodes
    from geohat_data.store.info import format_info, store_info
    from geohat_data.store.validate import validate_store

    click.echo(
        f"recording {episodes} episodes x {steps} steps (PickCube-v1, Fetch, 2 RGB-D cameras)..."
    )
    h5_path = record_demo_episodes(
        out_dir / "recording", num_episodes=episodes, max_steps=steps, seed=seed
    )
    store_path = out_dir / "pick_cube_demo.zarr"
    # Random actions never succeed: keep every episode whole.
    report = convert_h5(
        h5_path,
        store_path,
        task="pick_cube_demo",
        progress=True,
        keep_failed=True,
        truncate_at_success=False,
    )
    click.echo(report.summary())
    result = validate_store(store_path)
    click.echo(f"validate: {'valid' if result.ok else 'INVALID: ' + '; '.join(result.errors)}")
    click.echo(format_info(store_info(store_path)))
    sys.exit(0 if result.ok else 1)


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print the merged task definitions as JSON.")
def tasks(as_json: bool) -> None:
    """List the declared tasks (pipelines/tasks/*.yaml plus folders on $GEOHAT_TASKS_PATH) and
    pooled task sets."""
    from geohat_data.config import ConfigError
    from geohat_data.sim.tasks import format_task_table, load_catalog

    try:
        catalog = load_catalog()
    except ConfigError as exc:
        _fail(str(exc))
    if as_json:
        click.echo(json.dumps({name: t.to_dict() for name, t in catalog.tasks.items()}, indent=2))
    else:
        click.echo(format_task_table(catalog.tasks, catalog.pools))


@main.command()
@click.option("--task", "task_name", required=True, help="A task or pool from `geohat-data tasks`.")
@click.option(
    "--episodes",
    type=int,
    default=None,
    help="Successful episodes wanted (default: the task's `trajectories`, 1000).",
)
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(path_type=Path),
    default=None,
    help="Dataset to write (default: data/<task>.zarr; a pool writes one per task into "
    "this folder). Rerunning resumes.",
)
@click.option(
    "--workers",
    type=int,
    default=None,
    help="Worker processes with one env each (CPU sim default: the task's num_envs.cpu, at "
    "most the usable CPUs); 0 runs in this process. The GPU sim runs one batch in this "
    "process.",
)
@click.option(
    "--num-envs",
    type=int,
    default=None,
    help="Envs batched in one process on the GPU sim (default: the task's; MS-HAB: the largest "
    "multiple of the task plan's scene count up to it).",
)
@click.option("--shard", type=int, default=0, show_default=True, help="This machine's shard index.")
@click.option(
    "--num-shards",
    type=int,
    default=1,
    show_default=True,
    help="Number of shards: shard i takes seeds seed_start + i + k * num_shards.",
)
@click.option("--seed-start", type=int, default=None, help="First seed (default: the task's seed).")
@click.option("--max-attempts", type=int, default=None, help="Stop after this many attempts.")
@sim_scene_options()
@click.option(
    "--expert-checkpoint",
    type=click.Path(exists=True, path_type=Path),
    default=None,
    help="Use this expert checkpoint instead of the task's (e.g. an SB3 .zip).",
)
@click.option(
    "--expert-type",
    type=click.Choice(["sb3_ppo", "sb3_sac", "mshab_ppo", "mshab_sac"]),
    default=None,
    help="Type of --expert-checkpoint (default: the task's expert type).",
)
@click.option(
    "--action-noise",
    default=None,
    metavar="arm=S,base=S,corr_steps=K,burst_prob=P",
    help="DART: execute the expert's action plus noise (std S in normalized units on the arm's "
    "delta dims / the base's velocity dims; continuous with time constant K steps, or pushes held "
    "K steps, started with probability P per quiet step) while recording the expert's own "
    "action, so the demonstrations include corrections.",
)
@click.option(
    "--dagger-policy",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="DAgger: this trained checkpoint (from `geohat-data train`) drives each episode while "
    "the expert's action at every visited state is recorded as the label; failed episodes are "
    "kept too. Train on the demonstrations and this store together.",
)
@click.option(
    "--dagger-beta",
    type=float,
    default=0.0,
    show_default=True,
    help="DAgger: the share of episodes the expert drives instead (drawn from each seed).",
)
@mshab_run_options()
@ray_options()
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def collect(
    task_name: str,
    episodes: int | None,
    out: Path | None,
    workers: int | None,
    num_envs: int | None,
    shard: int,
    num_shards: int,
    seed_start: int | None,
    max_attempts: int | None,
    sim_backend: str | None,
    asset_dir: Path | None,
    checkpoints: Path | None,
    expert_checkpoint: Path | None,
    expert_type: str | None,
    split: str | None,
    allow_uneven_scenes: bool,
    check: bool,
    action_noise: str | None,
    dagger_policy: Path | None,
    dagger_beta: float,
    ray_opts: Any,
    no_progress: bool,
) -> None:
    """Roll out the task's expert, keep successful episodes truncated at their first success, and
    write them (RGB, PointMaps, state, executed actions) to a dataset. Resumable: rerun the same
    command after a crash, Ctrl-C or kill and it continues with untried seeds.

    Before booking a GPU for an MS-HAB task, run it with --check: it resolves the task,
    checkpoint and assets, binds the env kwargs against the installed MS-HAB and ManiSkill,
    counts the task plan's scenes, prints the plan and exits 0 when ready, 2 otherwise."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from geohat_data.config import ConfigError
    from geohat_data.sim.collector import (
        CollectionMismatchError,
        parse_action_noise,
        plan_collection,
    )
    from geohat_data.sim.collector import collect as run_collect
    from geohat_data.sim.driver import parse_driver
    from geohat_data.sim.mshab_env import MSHABRequirementsError
    from geohat_data.sim.runtime import plan_run
    from geohat_data.store.lock import StoreLockedError
    from geohat_data.store.reader import StoreError

    try:
        noise = parse_action_noise(action_noise)
        driver = parse_driver(None if dagger_policy is None else str(dagger_policy), dagger_beta)
        jobs = plan_collection(
            task_name,
            out=out,
            split=split,
            expert_type=expert_type,
            expert_checkpoint=expert_checkpoint,
            sim_backend=sim_backend,
            asset_dir=asset_dir,
            checkpoint_root=checkpoints,
            workers=workers,
            num_envs=num_envs,
            check_requirements=not check,
            action_noise=noise,
            driver=driver,
        )
    except MSHABRequirementsError as exc:
        _fail(str(exc))
    except (ConfigError, KeyError, ValueError) as exc:
        _fail(str(exc).strip("'\""))

    if check:
        ready = True
        for job in jobs:
            plan = plan_run(
                job.task,
                episodes=episodes or job.task.trajectories,
                workers=workers,
                num_envs=num_envs,
                sim_backend=sim_backend,
                asset_dir=asset_dir,
                checkpoint_root=checkpoints,
                expert_checkpoint=expert_checkpoint,
                allow_uneven_scenes=allow_uneven_scenes,
                output=job.out,
            )
            click.echo(plan.format())
            ready = ready and plan.ok
        sys.exit(0 if ready else 2)

    if ray_opts is not None and len(jobs) > 1 and shard == 0 and num_shards == 1:
        _collect_pool_on_ray(jobs, ray_opts, episodes, workers, num_envs, max_attempts, no_progress)
    failed = 0
    for job in jobs:
        try:
            report = run_collect(
                job.spec,
                job.out,
                episodes=episodes or job.task.trajectories,
                workers=workers,
                num_envs=num_envs,
                seed_start=job.task.seed if seed_start is None else seed_start,
                shard=shard,
                num_shards=num_shards,
                max_attempts=max_attempts,
                allow_uneven_scenes=allow_uneven_scenes,
                progress=not no_progress,
                ray=ray_opts,
            )
        except KeyboardInterrupt:
            click.echo(
                f"\ninterrupted: {job.out} holds only whole episodes; rerun to resume", err=True
            )
            sys.exit(130)
        except (
            CollectionMismatchError,
            StoreError,
            StoreLockedError,
            ValueError,
            RuntimeError,
        ) as exc:
            click.echo(f"error: {job.task.name}: {exc}", err=True)
            failed += 1
            continue
        for warning in report.warnings:
            click.echo(f"warning: {job.task.name}: {warning}", err=True)
        click.echo(report.summary())
    sys.exit(1 if failed else 0)


def _collect_pool_on_ray(
    jobs: list,
    ray_opts: Any,
    episodes: int | None,
    workers: int | None,
    num_envs: int | None,
    max_attempts: int | None,
    no_progress: bool,
) -> None:
    """collect of a pool with --ray: every task at once, one store each; exits."""
    from geohat_data.sim.collector import collect_pool_on_ray

    click.echo(f"{len(jobs)} tasks at once on Ray: " + ", ".join(j.task.name for j in jobs))
    try:
        outcomes = collect_pool_on_ray(
            jobs,
            ray_opts,
            episodes=episodes,
            workers=workers,
            num_envs=num_envs,
            max_attempts=max_attempts,
            progress=not no_progress,
        )
    except KeyboardInterrupt:
        click.echo(
            "\ninterrupted: every store holds only whole episodes; rerun to resume", err=True
        )
        sys.exit(130)
    failed = 0
    for job, outcome in zip(jobs, outcomes, strict=True):
        if isinstance(outcome, BaseException):
            click.echo(f"error: {job.task.name}: {outcome}", err=True)
            failed += 1
            continue
        for warning in outcome.warnings:
            click.echo(f"warning: {job.task.name}: {warning}", err=True)
        click.echo(outcome.summary())
    sys.exit(1 if failed else 0)


@main.command("train-expert")
@click.option("--task", "task_name", required=True, help="A task from `geohat-data tasks`.")
@click.option("--algo", type=click.Choice(["ppo", "sac"]), default="ppo", show_default=True)
@click.option("--steps", type=int, required=True, help="Environment steps to train for.")
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(path_type=Path),
    required=True,
    help="Model path (.zip; a .json with the exact command and results goes beside it).",
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--n-envs", type=int, default=1, show_default=True, help="Parallel training envs.")
@click.option(
    "--eval-episodes",
    type=int,
    default=10,
    show_default=True,
    help="Episodes on unseen seeds to measure the success rate after training.",
)
def train_expert_cmd(
    task_name: str, algo: str, steps: int, out: Path, seed: int, n_envs: int, eval_episodes: int
) -> None:
    """Train a Stable-Baselines3 expert on a registered task with state observations, so new
    tasks get experts (`collect --expert-checkpoint OUT.zip --expert-type sb3_ppo`)."""
    from geohat_data.config import ConfigError
    from geohat_data.sim.tasks import get_task
    from geohat_data.sim.train_expert import train_expert

    try:
        task = get_task(task_name)
    except (ConfigError, KeyError, ValueError) as exc:
        _fail(str(exc).strip("'\""))
    if task.kind == "mshab":
        from geohat_data.sim.mshab_env import MSHABRequirementsError, require_mshab

        try:
            require_mshab(task, sim_backend=task.sim_backend)
        except MSHABRequirementsError as exc:
            _fail(str(exc))
    path = train_expert(
        task.env_id,
        out,
        algo=algo,
        total_steps=steps,
        seed=seed,
        env_kwargs=task.env_kwargs,
        n_envs=n_envs,
        eval_episodes=eval_episodes,
        setup_modules=(task.env_module,),
    )
    sidecar = json.loads(path.with_suffix(".json").read_text())
    rate = sidecar.get("success_rate")
    click.echo(
        f"saved {path} (+ {path.with_suffix('.json').name}); success rate over "
        f"{eval_episodes} unseen seeds: {rate}"
    )


@main.command()
@click.argument("path", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--episode", "-e", type=int, default=0, show_default=True, help="Episode index.")
@click.option(
    "-o",
    "--out",
    "out_dir",
    type=click.Path(path_type=Path),
    default=Path("views"),
    show_default=True,
    help="Folder for the MP4 and the PNG.",
)
@click.option("--fps", type=int, default=None, help="Video frame rate (default: the control rate).")
@click.option(
    "--sheet-steps",
    type=int,
    default=8,
    show_default=True,
    help="Steps shown in the contact sheet.",
)
@click.option(
    "--rerun",
    "use_rerun",
    is_flag=True,
    help="3D viewer instead of the MP4: both cameras posed under the base frame, RGB, "
    "PointMaps as coloured point clouds, validity, state / action series (needs the [viz] "
    "extra). Needs --save, --web or a display for the native viewer.",
)
@click.option("--episodes", default=None, help="--rerun: episodes, e.g. 0,2-5 (default: all).")
@click.option(
    "--save",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="--rerun: write the recording to this .rrd (made on demand: do not keep it as data).",
)
@click.option("--web", is_flag=True, help="--rerun: serve rerun's web viewer on localhost.")
@click.option(
    "--web-port", type=int, default=None, help="--rerun --web: HTTP port (default: free)."
)
@click.option(
    "--point-stride",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="--rerun: keep every N-th pixel row and column of the point clouds.",
)
@click.option(
    "--recording-per-episode",
    is_flag=True,
    help="--rerun: one recording per episode (--save writes OUT_ep<N>.rrd each) instead of "
    "all episodes on one timeline.",
)
def view(
    path: Path,
    episode: int,
    out_dir: Path,
    fps: int | None,
    sheet_steps: int,
    use_rerun: bool,
    episodes: str | None,
    save: Path | None,
    web: bool,
    web_port: int | None,
    point_stride: int,
    recording_per_episode: bool,
) -> None:
    """Render episode N of the dataset at PATH: an MP4 of both cameras (RGB and coloured
    PointMap depth) and a PNG contact sheet (RGB, depth, validity, action dims over time).
    With --rerun, show the episodes in rerun's 3D viewer instead."""
    from geohat_data.store.reader import StoreError

    if use_rerun:
        _view_rerun(path, episodes, save, web, web_port, point_stride, recording_per_episode)
        return
    if episodes or save or web or recording_per_episode:
        _fail("--episodes, --save, --web and --recording-per-episode go with --rerun")
    from geohat_data.view import render_episode

    try:
        out = render_episode(path, episode, out_dir, fps=fps, sheet_steps=sheet_steps)
    except (StoreError, IndexError) as exc:
        _fail(str(exc))
    click.echo(f"video: {out['video']}\ncontact sheet: {out['sheet']}")


def _view_rerun(
    path: Path,
    episodes: str | None,
    save: Path | None,
    web: bool,
    web_port: int | None,
    point_stride: int,
    recording_per_episode: bool,
) -> None:
    import time
    import warnings

    from geohat_data.export.common import ExportError, parse_episodes
    from geohat_data.store.reader import StoreError, open_store
    from geohat_data.view_rerun import (
        CameraPoseWarning,
        RerunViewError,
        build_view,
        display_available,
    )

    spawn = not (save or web)
    if spawn and not display_available():
        _fail(
            "no display for rerun's native viewer here: pass --save OUT.rrd (open it with "
            "`rerun OUT.rrd`) or --web (a viewer on localhost)"
        )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CameraPoseWarning)
        try:
            selected = parse_episodes(episodes, open_store(path).num_episodes)
            view = build_view(
                path,
                episodes=selected,
                save=save,
                web=web,
                web_port=web_port,
                spawn=spawn,
                point_stride=point_stride,
                recording_per_episode=recording_per_episode,
            )
        except (StoreError, IndexError, ExportError, RerunViewError) as exc:
            _fail(str(exc))
    for w in caught:
        click.echo(f"warning: {w.message}", err=True)
    for f in view.files:
        click.echo(f"saved {f}")
    if view.web_url:
        click.echo(f"web viewer: {view.web_url}  (Ctrl-C stops it)", nl=True)
        sys.stdout.flush()
        try:
            while True:  # the server lives as long as this process and its recordings
                time.sleep(3600)
        except KeyboardInterrupt:
            pass


@main.command()
@click.argument(
    "inputs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path)
)
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(path_type=Path),
    required=True,
    help="Merged dataset (created, or appended to).",
)
@click.option(
    "--task", default=None, help="Task name of the merged dataset (needed when inputs differ)."
)
def merge(inputs: tuple[Path, ...], out: Path, task: str | None) -> None:
    """Merge datasets (e.g. the shards of one collection) into OUT: episodes renumbered,
    statistics recomputed, duplicates skipped; refuses stores whose layouts differ."""
    from geohat_data.store.lock import StoreLockedError
    from geohat_data.store.merge import MergeError, merge_stores
    from geohat_data.store.reader import StoreError

    try:
        report = merge_stores(list(inputs), out, task=task)
    except (MergeError, StoreError, StoreLockedError) as exc:
        _fail(str(exc))
    click.echo(report.summary())


# --------------------------------------------------------------------------- edit
@main.group()
def edit() -> None:
    """Edit a dataset without ever losing data: each operation checks all its arguments against
    the store first, writes a new store (-o OUT, built beside it and renamed at the end) or
    replaces the store (--in-place: built beside it, validated, then swapped atomically),
    recomputes statistics and records itself in the store's `history` attribute. An interrupted
    edit leaves the source untouched; rerun the same command to resume or finish it. `merge`
    combines stores."""


def _edit_options(in_place: bool = True) -> Any:
    def wrap(fn: Any) -> Any:
        options = [
            # Not exists=True: an in-place edit killed mid-swap leaves no STORE; rerunning it
            # finishes the swap.
            click.argument("store", type=click.Path(file_okay=False, path_type=Path)),
            click.option(
                "-o",
                "--out",
                "out",
                type=click.Path(path_type=Path),
                default=None,
                required=not in_place,
                help="The new store (must not exist).",
            ),
        ]
        if in_place:
            options += [
                click.option("--in-place", is_flag=True, help="Replace STORE (instead of -o OUT)."),
                click.option(
                    "--repeat",
                    is_flag=True,
                    help="--in-place: apply it even if STORE's last edit is this same one.",
                ),
            ]
        options += [
            click.option("--no-progress", is_flag=True, help="No progress bar."),
            click.option("--json", "as_json", is_flag=True, help="Print the report as JSON."),
        ]
        for option in reversed(options):
            fn = option(fn)
        return fn

    return wrap


def _run_edit(as_json: bool, fn: Any, *args: Any, **kwargs: Any) -> None:
    from geohat_data.store.lock import StoreLockedError
    from geohat_data.store.reader import StoreError

    try:
        report = fn(*args, progress=not kwargs.pop("no_progress") and not as_json, **kwargs)
    except (ValueError, StoreError, StoreLockedError) as exc:
        _fail(str(exc))
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


_EPISODES_HELP = "Episodes, e.g. 3,7-9 (indices from `geohat-data info STORE --episodes`)."
_WHERE_HELP = (
    "A filter over episode metadata: comparisons, and / or / not, in, is None, e.g. "
    "'length < 150 and success_step is not None' or 'seed in [3, 5]'."
)


@edit.command("delete")
@_edit_options()
@click.option("--episodes", default=None, help=_EPISODES_HELP)
@click.option("--where", default=None, help=_WHERE_HELP)
def edit_delete(store: Path, episodes: str | None, where: str | None, **kw: Any) -> None:
    """STORE without the episodes --episodes or --where selects."""
    from geohat_data.store.edit import delete_episodes

    _run_edit(kw.pop("as_json"), delete_episodes, store, episodes=episodes, where=where, **kw)


@edit.command("keep")
@_edit_options()
@click.option("--where", default=None, help=_WHERE_HELP)
@click.option("--episodes", default=None, help=_EPISODES_HELP)
def edit_keep(store: Path, where: str | None, episodes: str | None, **kw: Any) -> None:
    """STORE with only the episodes --where (or --episodes) selects, in store order."""
    from geohat_data.store.edit import keep_episodes

    _run_edit(kw.pop("as_json"), keep_episodes, store, where=where, episodes=episodes, **kw)


@edit.command("split")
@_edit_options(in_place=False)
@click.option("--val-out", type=click.Path(path_type=Path), required=True, help="The val store.")
@click.option(
    "--val-fraction",
    type=float,
    default=None,
    help="Val share, split as GeoHATDataset splits STORE (with --split-seed).",
)
@click.option("--split-seed", type=int, default=0, show_default=True)
@click.option("--episodes", default=None, help="The val episodes instead, e.g. 3,7-9.")
def edit_split(
    store: Path,
    val_out: Path,
    val_fraction: float | None,
    split_seed: int,
    episodes: str | None,
    **kw: Any,
) -> None:
    """Split STORE into two stores: -o OUT (train) and --val-out (val)."""
    from geohat_data.store.edit import split_store

    out = kw.pop("out")
    _run_edit(
        kw.pop("as_json"),
        split_store,
        store,
        out,
        val_out,
        val_fraction=val_fraction,
        split_seed=split_seed,
        episodes=episodes,
        **kw,
    )


@edit.command("trim")
@_edit_options()
@click.option("--episodes", required=True, help=_EPISODES_HELP)
@click.option("--start", type=int, default=None, help="First step kept (default 0).")
@click.option("--end", type=int, default=None, help="Step after the last kept (default: length).")
def edit_trim(store: Path, episodes: str, start: int | None, end: int | None, **kw: Any) -> None:
    """Keep steps START <= t < END of the given episodes (the others whole); the success step
    shifts with them (none when cut off) and meta 'trimmed' records the original range."""
    from geohat_data.store.edit import trim_episodes

    _run_edit(
        kw.pop("as_json"), trim_episodes, store, episodes=episodes, start=start, end=end, **kw
    )


@edit.command("rename-task")
@_edit_options()
@click.option("--task", required=True, help="The new task name.")
def edit_rename_task(store: Path, task: str, **kw: Any) -> None:
    """Set STORE's task attribute (and each episode's task that had the old name) to TASK."""
    from geohat_data.store.edit import rename_task

    _run_edit(kw.pop("as_json"), rename_task, store, task, **kw)


edit.add_command(merge, "merge")


@main.command("export")
@click.argument("store", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(EXPORT_FORMATS),
    help="Target format: lerobot (dataset v3.0: parquet + mp4; needs the [export] extra), "
    "diffusion_policy (its ReplayBuffer zarr, format 2), robomimic (one hdf5) or mcap (one "
    "file for Foxglove: images, point clouds, joint states, actions; needs the [viz] extra).",
)
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(path_type=Path),
    required=True,
    help="Output folder (lerobot; diffusion_policy, e.g. OUT.zarr) or file (robomimic, e.g. "
    "OUT.hdf5; mcap, e.g. OUT.mcap); must not exist.",
)
@click.option("--episodes", default=None, help="Episodes to export, e.g. 0,2-5 (default: all).")
@click.option("--cameras", default=None, help="Cameras to export, e.g. head,wrist (default: all).")
@click.option(
    "--val-fraction",
    type=float,
    default=None,
    help="Train/val split recorded by formats that have one (default: GeoHATDataset's).",
)
@click.option("--split-seed", type=int, default=None, help="Seed of that split.")
@click.option(
    "--pointmaps",
    is_flag=True,
    help="lerobot: also write PointMaps and their validity as float / bool features (large).",
)
@click.option(
    "--video-codec",
    type=click.Choice(["h264", "av1"]),
    default="h264",
    show_default=True,
    help="lerobot: codec of the RGB videos. h264 4:4:4 crf 10 keeps >= 40 dB PSNR on rendered "
    "frames; av1 (LeRobot's default, 4:2:0 crf 30: ~35 dB) plays in LeRobot's web viewer.",
)
@click.option(
    "--depth-codec",
    type=click.Choice(["ffv1", "hevc"]),
    default="ffv1",
    show_default=True,
    help="lerobot: lossless codec of the 12-bit depth videos (each file is decoded again and "
    "checked; hevc's lossless mode was measured to alter small frames here).",
)
@click.option(
    "--point-stride",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="mcap: point clouds from every N-th PointMap pixel per axis (1: every valid pixel).",
)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def export_cmd(
    store: Path,
    fmt: str,
    out: Path,
    episodes: str | None,
    cameras: str | None,
    val_fraction: float | None,
    split_seed: int | None,
    pointmaps: bool,
    video_codec: str,
    depth_codec: str,
    point_stride: int,
    no_progress: bool,
    as_json: bool,
) -> None:
    """Export the dataset at STORE to another training format, written into a temporary
    sibling of OUT and renamed at the end (an interrupted export leaves no OUT). Prints what
    was written (keys, shapes, bytes) and what the format could not hold, and where it went."""
    from geohat_data.export import ExportError, export_store
    from geohat_data.splits import SPLIT_SEED, VAL_FRACTION
    from geohat_data.store.reader import StoreError

    try:
        report = export_store(
            store,
            fmt,
            out,
            episodes=episodes,
            cameras=cameras,
            progress=not no_progress and not as_json,
            val_fraction=VAL_FRACTION if val_fraction is None else val_fraction,
            split_seed=SPLIT_SEED if split_seed is None else split_seed,
            options=(
                {"pointmaps": pointmaps, "video_codec": video_codec, "depth_codec": depth_codec}
                if fmt == "lerobot"
                else {"point_stride": point_stride}
                if fmt == "mcap"
                else {}
            ),
        )
    except (ExportError, StoreError, KeyError, IndexError) as exc:
        _fail(str(exc))
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


@main.command("import")
@click.argument("path", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["lerobot"]),
    help="Source format: lerobot (a local dataset v3.0; needs the [export] extra).",
)
@click.option(
    "-o",
    "--out",
    "out",
    type=click.Path(path_type=Path),
    required=True,
    help="Dataset to write (created, or appended to: rerunning resumes).",
)
@click.option(
    "--map",
    "map_path",
    default=None,
    help="Import map (YAML, schema lerobot_map): embodiment, cameras, state / action features, "
    "renames, intrinsics (default: pipelines/convert/lerobot.yaml, for datasets this project "
    "exported).",
)
@click.option("--episodes", default=None, help="LeRobot episodes to import, e.g. 0,2-5.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def import_cmd(
    path: Path,
    fmt: str,
    out: Path,
    map_path: str | None,
    episodes: str | None,
    no_progress: bool,
    as_json: bool,
) -> None:
    """Import the dataset at PATH into the store OUT: RGB decoded from its videos, depth maps
    back-projected to PointMaps through the intrinsics, state and action mapped by name onto an
    embodiment, tasks and (for datasets this project exported) episode metadata kept. Prints
    which feature became what, and every feature or dimension it left out."""
    from geohat_data.config import ConfigError
    from geohat_data.sources.lerobot import LeRobotImportError, import_lerobot
    from geohat_data.store.lock import StoreLockedError
    from geohat_data.store.reader import StoreError

    try:
        report = import_lerobot(
            path,
            out,
            map_path=map_path,
            episodes=episodes,
            progress=not no_progress and not as_json,
        )
    except (LeRobotImportError, ConfigError, StoreError, StoreLockedError, ValueError) as exc:
        _fail(str(exc))
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


def _register_training_commands() -> None:
    # Their module imports only click at load time; torch and Lightning load when they run.
    from geohat_data.training.cli import evaluate_cmd, train_cmd

    main.add_command(train_cmd, "train")
    main.add_command(evaluate_cmd, "evaluate")


_register_training_commands()


if __name__ == "__main__":
    main()
