"""The MS-HAB path: requirement checks, env construction as MS-HAB's generator does it, scene
coverage, episode provenance and the episode-label filter.

Mirrors MS-HAB main at commit 07602db (github.com/arth-shukla/mshab, what `git clone` gives a user
today); tests/test_mshab_vendor.py checks every mirrored fact against that source. Nothing here
downloads anything: `check_mshab_requirements` lists what a run still needs (the `mshab` package,
ManiSkill's YCB / ReplicaCAD / ReplicaCADRearrange assets, the expert checkpoint, a CUDA GPU) and
`MSHABRequirementsError` says exactly what is missing with the commands that get it.

What MS-HAB's generator (`mshab/utils/gen/gen_data.py`) builds, through `mshab/envs/make.py`:

    plan_data = plan_data_from_file(task_plan_fp)                 # mshab.envs.planner
    env = gym.make(f"{Subtask}SubtaskTrain-v0", num_envs=252, max_episode_steps=200,
                   obs_mode="rgbd", reward_mode="normalized_dense",
                   control_mode="pd_joint_delta_pos", render_mode="all", shader_dir="minimal",
                   robot_uids="fetch", sim_backend="gpu", task_plans=plan_data.plans,
                   scene_builder_cls=plan_data.dataset, spawn_data_fp=...,
                   require_build_configs_repeated_equally_across_envs=False,
                   add_event_tracker_info=True, robot_force_mult=0.001,
                   robot_force_penalty_min=0.2, target_randomization=False)
    env = RecordEpisode(env, ..., label_episode=True, valid_episode_labels=[...])  # raw obs
    env = FetchDepthObservationWrapper(env, cat_state=True, cat_pixels=False)      # 42-d state
    env = FrameStack(env, num_stack=3, stacking_keys=["fetch_head_depth", "fetch_hand_depth"])
    env = FetchActionWrapper(env, stationary_base=False, stationary_torso=False,
                             stationary_head=True)
    venv = ManiSkillVectorEnv(env, max_episode_steps=200, ignore_terminations=True)

Here the collector drives the raw env (what RecordEpisode sees) and the MS-HAB expert does the
depth frame stacks and the 42-dim state itself (`experts/mshab_inputs.py`, equal to MS-HAB's two
observation wrappers); the head zeroing of FetchActionWrapper is the task's `zero_head_actions`.

Two things differ on purpose, both because of how MS-HAB assigns scenes (`SequentialTaskEnv.
_load_scene`): env slot i of a batch holds build config (scene) `repeat(sorted(scenes),
ceil(num_envs / N))[i]` for the whole run, so the batch size decides which of the N scenes are
ever built (`scene_slots`); and with one env per process ManiSkill rebuilds the scene at every
reset, where MS-HAB would always pick the lowest build config. So one-env runs pass
`randomize_build_configs_per_env=True` and choose each episode's scene themselves, and batches
default to a multiple of the task plan's scene count. Every episode records what MS-HAB's own
recorder records (build config, task plan, init config and spawn indices), and the same indices
given back as reset options (`MSHABEpisodePlanner.reset_options`) rebuild the episode.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import os
import shlex
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from geohat_data.sim.runtime import RunPlan
from geohat_data.sim.tasks import (
    ASSET_DIR_ENV,
    CHECKPOINTS_ENV,
    TaskPaths,
    TaskSpec,
    installed_mshab_targets,
    rearrange_dir,
    resolve_paths,
)

MSHAB_REPO = "https://github.com/arth-shukla/mshab"
# The MS-HAB commit this module mirrors and the tests check against.
MSHAB_COMMIT = "07602db"
MSHAB_CHECKPOINTS_REPO = "arth-shukla/mshab_checkpoints"
MANISKILL_MSHAB_BRANCH = (
    "git clone https://github.com/haosulab/ManiSkill.git -b mshab --single-branch"
)
# Expert type -> `algo.name` in the checkpoint's config.yml (MS-HAB's train configs).
_EXPERT_ALGO = {"mshab_ppo": "ppo", "mshab_sac": "sac"}
# gym.make arguments the loader fills in (never declared in a task file).
FILLED_ENV_KWARGS = ("num_envs", "task_plans", "scene_builder_cls", "spawn_data_fp")
# gym.make's own arguments: consumed by gymnasium, never passed to the env class.


# ------------------------------------------------------------------------- requirements
@dataclass(frozen=True)
class Missing:
    """One unmet requirement.

    `key`: mshab, asset_dir, ycb, replica_cad, replica_cad_rearrange, task_plan, spawn_data,
    checkpoint, checkpoint_config, checkpoint_algo or gpu. `what` says what is missing and where;
    `commands` get it (run by the user: nothing here downloads); `note` adds context."""

    key: str
    what: str
    commands: tuple[str, ...] = ()
    note: str = ""


class MSHABRequirementsError(RuntimeError):
    """The MS-HAB path cannot run: `missing` lists each unmet requirement; the message says
    what is missing and the commands that get it."""

    def __init__(self, task: TaskSpec, missing: Sequence[Missing]) -> None:
        self.task = task
        self.missing = list(missing)
        super().__init__(format_missing(task, self.missing))


def _maniskill_asset_dir() -> Path:
    """Where ManiSkill (and so MS-HAB's scene builders) read assets from in this process:
    `mani_skill.ASSET_DIR` once imported (fixed at import), else what it would compute."""
    module = sys.modules.get("mani_skill")
    if module is not None and getattr(module, "ASSET_DIR", None) is not None:
        return Path(module.ASSET_DIR)
    root = os.environ.get(ASSET_DIR_ENV) or os.path.join(os.path.expanduser("~"), ".maniskill")
    return Path(root) / "data"


def _same_dir(a: Path, b: Path) -> bool:
    return Path(a).expanduser().resolve() == Path(b).expanduser().resolve()


def _download_asset(asset_dir: Path, uid: str) -> str:
    """ManiSkill's download command for `uid` into `asset_dir` (= $MS_ASSET_DIR/data). Its `-o`
    flag is broken in mani-skill 3.0.1 (download() takes no output_dir), so MS_ASSET_DIR it is."""
    return (
        f"MS_ASSET_DIR={shlex.quote(str(asset_dir.parent))} "
        f"python -m mani_skill.utils.download_asset {uid} -y"
    )


def _cuda_available() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def _check_package() -> list[Missing]:
    install = (f"git clone {MSHAB_REPO}", "pip install -e ./mshab")
    note = (
        "MS-HAB's README first installs ManiSkill from its `mshab` branch "
        f"({MANISKILL_MSHAB_BRANCH} && pip install -e ManiSkill); this project pins "
        "mani-skill==3.0.1, so check that MS-HAB runs on it."
    )
    if importlib.util.find_spec("mshab") is None:
        return [Missing("mshab", "Python package `mshab` (MS-HAB) is not installed", install, note)]
    try:
        # Importing mshab.envs registers the *SubtaskTrain-v0 envs (mshab/envs/__init__.py).
        importlib.import_module("mshab.envs")
    except Exception as exc:  # any import failure means the package is unusable
        return [
            Missing(
                "mshab",
                f"`import mshab.envs` fails: {type(exc).__name__}: {exc}",
                ("pip install -e ./mshab  # in your MS-HAB clone, to get its dependencies",),
                note,
            )
        ]
    return []


def _check_assets(task: TaskSpec, paths: TaskPaths) -> list[Missing]:
    assets = paths.asset_dir
    out: list[Missing] = []
    if assets.name != "data":
        out.append(
            Missing(
                "asset_dir",
                f"asset folder {assets} is not named 'data': ManiSkill and MS-HAB read assets "
                "only from $MS_ASSET_DIR/data",
                (f"mv {shlex.quote(str(assets))} <root>/data && export MS_ASSET_DIR=<root>",),
            )
        )
    elif not _same_dir(assets, _maniskill_asset_dir()):
        out.append(
            Missing(
                "asset_dir",
                f"assets are looked for in {assets}, but ManiSkill reads them from "
                f"{_maniskill_asset_dir()} in this process",
                (f"export MS_ASSET_DIR={shlex.quote(str(assets.parent))}",),
                "Set it before Python starts: mani_skill fixes ASSET_DIR when it is imported.",
            )
        )

    ycb = assets / "assets" / "mani_skill2_ycb"
    if not ycb.is_dir():
        out.append(
            Missing("ycb", f"YCB objects: {ycb} not found", (_download_asset(assets, "ycb"),))
        )

    replica = assets / "scene_datasets" / "replica_cad_dataset"
    rearrange = rearrange_dir(assets)
    replica_ok = replica.is_dir() and any(p.name != "rearrange" for p in replica.iterdir())
    rearrange_ok = rearrange.is_dir() and any(rearrange.iterdir())
    order_note = (
        "Download ReplicaCAD before ReplicaCADRearrange: with -y, ManiSkill deletes an existing "
        "replica_cad_dataset/ (rearrange/ included) before downloading ReplicaCAD."
    )
    if not replica_ok:
        commands = [_download_asset(assets, "ReplicaCAD")]
        if rearrange_ok:
            commands.append(_download_asset(assets, "ReplicaCADRearrange"))
        out.append(
            Missing(
                "replica_cad",
                f"ReplicaCAD scene dataset: {replica} not found (or holds only rearrange/)",
                tuple(commands),
                order_note,
            )
        )
    if not rearrange_ok:
        out.append(
            Missing(
                "replica_cad_rearrange",
                f"ReplicaCADRearrange task plans and spawn data: {rearrange} not found "
                f"(needs {paths.task_plan} and {paths.spawn_data})",
                (_download_asset(assets, "ReplicaCADRearrange"),),
            )
        )
        return out

    assert paths.task_plan is not None and paths.spawn_data is not None
    redownload = (_download_asset(assets, "ReplicaCADRearrange"),)
    if not paths.task_plan.is_file():
        installed = installed_mshab_targets(
            task.mshab_task or "", task.subtask, task.split or "train", assets
        )
        out.append(
            Missing(
                "task_plan",
                f"task plan for target '{task.target}': {paths.task_plan} not found "
                f"(installed targets for {task.mshab_task}/{task.subtask}/{task.split}: "
                f"{', '.join(installed) or 'none'})",
                redownload,
                "If the target is listed above under another name, the task file is wrong, "
                "not the assets.",
            )
        )
    if not paths.spawn_data.is_file():
        out.append(Missing("spawn_data", f"spawn data: {paths.spawn_data} not found", redownload))
    return out


def checkpoint_files(path: str | Path) -> tuple[Path, Path]:
    """(policy.pt, config.yml) of an MS-HAB checkpoint given as its folder or its policy.pt."""
    path = Path(path).expanduser()
    if path.suffix == ".pt":
        return path, path.with_name("config.yml")
    return path / "policy.pt", path / "config.yml"


def _check_checkpoint(
    task: TaskSpec, paths: TaskPaths, expert_checkpoint: str | Path | None = None
) -> list[Missing]:
    """The expert checkpoint the run will load: `expert_checkpoint` (e.g. --expert-checkpoint)
    when given, else the task's own pattern."""
    if expert_checkpoint is not None:
        if task.expert_type not in _EXPERT_ALGO:
            if Path(expert_checkpoint).exists():
                return []
            return [Missing("checkpoint", f"expert checkpoint {expert_checkpoint} not found")]
        policy, config = checkpoint_files(expert_checkpoint)
        command = f"ls {shlex.quote(str(policy.parent))}  # policy.pt and config.yml belong there"
        note = "--expert-checkpoint names an MS-HAB checkpoint folder (or its policy.pt)."
    else:
        policy, config = paths.checkpoint, paths.checkpoint_config
        if policy is None:
            return []
        root = paths.checkpoint_root
        folder = policy.parent
        try:
            include = f"{folder.relative_to(root).as_posix()}/*"
            local_dir = root
        except ValueError:
            include, local_dir = "*", folder
        command = (
            f"hf download {MSHAB_CHECKPOINTS_REPO} --include {shlex.quote(include)} "
            f"--local-dir {shlex.quote(str(local_dir))}"
        )
        note = (
            "huggingface_hub < 1.0 calls it `huggingface-cli download` (same arguments). "
            f"Checkpoints elsewhere: set ${CHECKPOINTS_ENV} or pass --checkpoints."
        )
    absent = [p for p in (policy, config) if p is not None and not p.is_file()]
    if absent:
        key = "checkpoint" if policy in absent else "checkpoint_config"
        listed = " and ".join(str(p) for p in absent)
        return [
            Missing(
                key, f"expert checkpoint ({task.expert_type}): {listed} not found", (command,), note
            )
        ]
    expected = _EXPERT_ALGO.get(task.expert_type)
    if config is not None and expected is not None:
        try:
            with open(config) as f:
                algo = (yaml.safe_load(f) or {}).get("algo", {}).get("name")
        except (OSError, yaml.YAMLError, AttributeError) as exc:
            return [Missing("checkpoint_config", f"cannot read {config}: {exc}", (command,), note)]
        if algo != expected:
            return [
                Missing(
                    "checkpoint_algo",
                    f"{config} says algo.name '{algo}', but task '{task.name}' declares expert "
                    f"'{task.expert_type}' (algo '{expected}')",
                    (command,),
                    "Either the checkpoint folder or the task's expert/type is wrong.",
                )
            ]
    return []


def check_mshab_requirements(
    task: TaskSpec,
    *,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    sim_backend: str | None = None,
    expert_checkpoint: str | Path | None = None,
    need_expert: bool = True,
) -> list[Missing]:
    """What a run of `task` still needs before its env can be built ([] when nothing).

    Checks, without downloading or creating anything: the `mshab` package (`import mshab.envs`);
    that `asset_dir` is where ManiSkill reads assets; YCB, ReplicaCAD and ReplicaCADRearrange
    (the task plan of the target and the spawn data); a CUDA device when the sim backend
    (`sim_backend`, default the task's) is GPU; and, when `need_expert` (collect, not evaluate),
    the expert checkpoint the run loads: `expert_checkpoint` if given, else the task's (policy.pt
    and config.yml, whose `algo.name` must match the expert type). Called once per run, by the
    process that starts it: env factories and workers do not repeat it."""
    from geohat_data.sim.runtime import is_gpu_backend

    if task.kind != "mshab":
        raise ValueError(f"task '{task.name}' is a {task.kind} task, not an MS-HAB one")
    paths = resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)
    missing = _check_package()
    missing += _check_assets(task, paths)
    if need_expert:
        missing += _check_checkpoint(task, paths, expert_checkpoint)
    backend = sim_backend or task.sim_backend
    if is_gpu_backend(backend) and not _cuda_available():
        missing.append(
            Missing(
                "gpu",
                f"a CUDA GPU: sim_backend '{backend}' needs one and torch sees none",
                (),
                "MS-HAB's envs are built for GPU simulation (gen_data.py: 'we only allow gpu "
                "sim'). --sim-backend cpu runs them one env per process.",
            )
        )
    return missing


def format_missing(task: TaskSpec, missing: Sequence[Missing]) -> str:
    """The message of MSHABRequirementsError: every missing item with its commands."""
    where = f"{task.env_id}, {task.mshab_task}/{task.subtask}/{task.target}"
    lines = [
        f"cannot run '{task.name}' ({where}): {len(missing)} requirement"
        f"{'s' if len(missing) != 1 else ''} of the MS-HAB path missing. Nothing was downloaded "
        "or changed; get them with the commands below (they need network access), then run "
        "again."
    ]
    for i, item in enumerate(missing, 1):
        lines.append(f"{i}. {item.what}")
        lines += [f"     $ {c}" for c in item.commands]
        if item.note:
            lines.append(f"     ({item.note})")
    return "\n".join(lines)


def require_mshab(
    task: TaskSpec,
    *,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    sim_backend: str | None = None,
    expert_checkpoint: str | Path | None = None,
    need_expert: bool = True,
) -> TaskPaths:
    """The task's resolved paths, or MSHABRequirementsError listing everything missing."""
    missing = check_mshab_requirements(
        task,
        asset_dir=asset_dir,
        checkpoint_root=checkpoint_root,
        sim_backend=sim_backend,
        expert_checkpoint=expert_checkpoint,
        need_expert=need_expert,
    )
    if missing:
        raise MSHABRequirementsError(task, missing)
    return resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)


# ----------------------------------------------------------------------------------- envs
# MS-HAB's wrapper stack in make_env (mshab/envs/make.py; video-only wrappers left out), and where
# each step happens here: RecordEpisode's place (the raw env) is where the collector records
# (recorder.FrameRecorder); FetchDepthObservationWrapper (42-dim state) and FrameStack (3 depth
# frames per camera) are experts/mshab_inputs.py, fed by the MS-HAB expert itself; FetchActionWrapper's
# head zeroing is the task's zero_head_actions (collector.executed_actions); ManiSkillVectorEnv
# with ignore_terminations is the collector's full max_steps episodes with full resets.
MSHAB_WRAPPER_ORDER = (
    "RecordEpisode",
    "FetchDepthObservationWrapper",
    "FrameStack",
    "FetchActionWrapper",
    "ManiSkillVectorEnv",
)


def mshab_env_kwargs(
    task: TaskSpec,
    *,
    num_envs: int,
    sim_backend: str,
    task_plans: Any,
    scene_builder_cls: Any,
    spawn_data_fp: str | Path,
) -> dict[str, Any]:
    """The keyword arguments of `gym.make(task.env_id, **kwargs)`: the task's declared env_kwargs
    (gen_data.py's, see pipelines/tasks/mshab_base.yaml) plus what make.py fills in (num_envs,
    max_episode_steps, task_plans, scene_builder_cls, spawn_data_fp) and the sim backend.

    One env per process adds `randomize_build_configs_per_env=True`: ManiSkill rebuilds the
    scene at each reset then (reconfiguration_freq 1 for one env), and MS-HAB would otherwise
    build its lowest build config every time (MS-HAB allows it with
    require_build_configs_repeated_equally_across_envs=False, which gen_data.py sets)."""
    kwargs = task.env_kwargs
    kwargs.update(
        sim_backend=sim_backend,
        num_envs=int(num_envs),
        max_episode_steps=task.max_steps,
        task_plans=task_plans,
        scene_builder_cls=scene_builder_cls,
        spawn_data_fp=str(spawn_data_fp),
    )
    if int(num_envs) == 1:
        kwargs["randomize_build_configs_per_env"] = True
    return kwargs


def recorded_env_kwargs(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """`kwargs` without the task plan objects, for metadata (JSON-serializable)."""
    return {k: v for k, v in kwargs.items() if k not in ("task_plans",)} | {
        "scene_builder_cls": str(kwargs.get("scene_builder_cls"))
    }


def make_mshab_env(
    task: TaskSpec,
    *,
    num_envs: int | None = None,
    asset_dir: str | Path | None = None,
    sim_backend: str | None = None,
) -> Any:
    """`gym.make` of `task`'s MS-HAB env with gen_data.py's arguments and no MS-HAB wrappers: raw
    observations, as MS-HAB's recorder sees them (the MS-HAB expert stacks frames and assembles
    the 42-dim state itself). Does not check requirements: the run's driver did that once
    (`require_mshab`)."""
    from geohat_data.sim.runtime import resolve_backend, with_render_backend

    backend = resolve_backend(sim_backend or task.sim_backend)
    paths = resolve_paths(task, asset_dir=asset_dir)
    n = int(num_envs) if num_envs is not None else task.num_envs(backend)
    import gymnasium as gym

    importlib.import_module(task.env_module)  # registers the envs
    from mshab.envs.planner import plan_data_from_file

    plan_data = plan_data_from_file(str(paths.task_plan))
    kwargs = mshab_env_kwargs(
        task,
        num_envs=n,
        sim_backend=backend,
        task_plans=plan_data.plans,
        scene_builder_cls=plan_data.dataset,
        spawn_data_fp=paths.spawn_data,
    )
    return gym.make(task.env_id, **with_render_backend(kwargs))


def make_collect_env(spec: Any, num_envs: int) -> Any:
    """The collector's env factory for MS-HAB tasks (`RolloutSpec.env_factory`)."""
    args = spec.env_factory_args
    return make_mshab_env(
        TaskSpec.from_dict(args["task"]),
        num_envs=num_envs,
        asset_dir=args.get("asset_dir"),
        sim_backend=args.get("sim_backend"),
    )


# --------------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class TaskPlanSummary:
    """What a task plan file says about scenes: `scenes` maps each build config (scene) name to
    its number of task plans, in MS-HAB's order within the file; `dataset` is the scene builder."""

    path: str
    dataset: str
    scenes: dict[str, int]

    @property
    def num_scenes(self) -> int:
        return len(self.scenes)

    @property
    def num_plans(self) -> int:
        return sum(self.scenes.values())


def read_task_plan(path: str | Path) -> TaskPlanSummary:
    """Scene names and plan counts of an MS-HAB task plan file (.json or .yml, the formats of
    `mshab.envs.planner.plan_data_from_file`), read without MS-HAB."""
    path = Path(path)
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        scenes: dict[str, int] = {}
        for plan in data["plans"]:
            name = str(plan["build_config_name"])
            scenes[name] = scenes.get(name, 0) + 1
        dataset = str(data["dataset"])
    except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise ValueError(
            f"{path}: not an MS-HAB task plan file ({type(exc).__name__}: {exc})"
        ) from None
    if not scenes:
        raise ValueError(f"{path}: the task plan file holds no plans")
    return TaskPlanSummary(str(path), dataset, scenes)


def scene_slots(num_scenes: int, num_envs: int) -> list[int]:
    """Which scene (position in sorted build-config order) each env slot of a batch builds:
    `repeat(sorted(scenes), ceil(num_envs / N))[:num_envs]`, MS-HAB's assignment in
    SequentialTaskEnv._load_scene (without randomize_build_configs_per_env)."""
    if num_scenes < 1 or num_envs < 1:
        raise ValueError(f"need >= 1 scene and env (got {num_scenes}, {num_envs})")
    per_scene = math.ceil(num_envs / num_scenes)
    return [i // per_scene for i in range(num_envs)]


def envs_per_scene(num_scenes: int, num_envs: int) -> list[int]:
    """Env slots of each scene (sorted order) in a batch of `num_envs` (see `scene_slots`)."""
    counts = [0] * num_scenes
    for scene in scene_slots(num_scenes, num_envs):
        counts[scene] += 1
    return counts


def batch_size_for_scenes(num_scenes: int, most: int) -> int:
    """The largest multiple of `num_scenes` up to `most` envs (MS-HAB: 252 = 4 x 63 scenes), or
    `num_scenes` itself when one of each does not fit under `most`."""
    return max(1, most // num_scenes) * num_scenes


class UnevenScenesError(ValueError):
    """A batch size that builds some scenes more often than others, or not at all."""


def check_scene_coverage(num_scenes: int, num_envs: int, *, allow_uneven: bool) -> str | None:
    """None when `num_envs` env slots cover the `num_scenes` scenes evenly (one env per process
    always does: it picks a scene per episode). Otherwise UnevenScenesError, or with
    `allow_uneven` the warning text."""
    if num_envs == 1 or num_envs % num_scenes == 0:
        return None
    counts = envs_per_scene(num_scenes, num_envs)
    built = sum(1 for c in counts if c)
    message = (
        f"{num_envs} envs over the task plan's {num_scenes} scenes: MS-HAB builds scene slot "
        f"by slot (repeat(sorted(scenes), ceil({num_envs}/{num_scenes}))), so {built} of the "
        f"{num_scenes} scenes are built ({max(counts)} envs each at most) and "
        f"{num_scenes - built} never; use a multiple of {num_scenes} "
        f"(e.g. --num-envs {batch_size_for_scenes(num_scenes, max(num_envs, num_scenes))})"
    )
    if not allow_uneven:
        raise UnevenScenesError(message + ", or pass --allow-uneven-scenes")
    return message


# ----------------------------------------------------------------------------- provenance
PROVENANCE_KEYS = ("build_config_idx", "task_plan_idx", "init_config_idx", "spawn_selection_idx")


@dataclass(frozen=True)
class MSHABEpisodeKey:
    """What identifies an MS-HAB subtask episode (MS-HAB's recorder stores the same indices):
    the scene (build config), the task plan within it, and the premade spawn within the plan.
    The init config follows from the task plan."""

    build_config_idx: int
    task_plan_idx: int
    spawn_selection_idx: int

    def as_list(self) -> list[int]:
        return [self.build_config_idx, self.task_plan_idx, self.spawn_selection_idx]

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> MSHABEpisodeKey | None:
        """The key of an episode's `mshab` metadata (None when it has none)."""
        m = meta.get("mshab") if "mshab" in meta else meta
        if not isinstance(m, Mapping) or any(m.get(k) is None for k in PROVENANCE_KEYS):
            return None
        return cls(
            int(m["build_config_idx"]), int(m["task_plan_idx"]), int(m["spawn_selection_idx"])
        )


def _spawn_count(base_env: Any, build_config_idx: int, task_plan_idx: int) -> int:
    """Premade spawns of a task plan: `spawn_data[<subtask uid>]` (SubtaskTrainEnv)."""
    plan = base_env.build_config_idx_to_task_plans[build_config_idx][task_plan_idx]
    spawns = base_env.spawn_data[plan.subtasks[0].uid]
    return int(len(next(iter(spawns.values()))))


class MSHABEpisodePlanner:
    """Chooses every episode of an MS-HAB run and records where it came from.

    MS-HAB itself draws the task plan and spawn of each reset from torch (seeded by the batch's
    first seed only) and repeats episodes freely. Here each attempt's seed picks them through
    its own generator instead, skipping episodes already done (committed or failed, `exclude`),
    and passes them as reset options (`task_plan_idxs`, `spawn_selection_idxs`, and with one env
    per process the scene: `build_config_idxs` with reconfigure, one scene after another by
    seed). The same options rebuild an episode (`reset_options`). Batches must reset all envs
    at once: MS-HAB honours `task_plan_idxs` only on full resets."""

    full_resets = True

    def __init__(self, exclude: Iterable[MSHABEpisodeKey | Sequence[int]] = ()) -> None:
        self.done: set[MSHABEpisodeKey] = {
            k if isinstance(k, MSHABEpisodeKey) else MSHABEpisodeKey(*map(int, k)) for k in exclude
        }
        self.exhausted: set[int] = set()

    def _scenes(self, base_env: Any) -> list[int]:
        return sorted(base_env.build_config_idx_to_task_plans)

    def _draw(self, base_env: Any, seed: int, scene: int) -> MSHABEpisodeKey:
        """Key for `seed` in `scene`, avoiding done keys (enumerating when draws keep hitting)."""
        rng = np.random.default_rng([int(seed), 0x45E7])
        n_plans = len(base_env.build_config_idx_to_task_plans[scene])
        for _ in range(32):
            tpi = int(rng.integers(n_plans))
            key = MSHABEpisodeKey(scene, tpi, int(rng.integers(_spawn_count(base_env, scene, tpi))))
            if key not in self.done:
                return key
        free = [
            MSHABEpisodeKey(scene, tpi, ssi)
            for tpi in range(n_plans)
            for ssi in range(_spawn_count(base_env, scene, tpi))
            if MSHABEpisodeKey(scene, tpi, ssi) not in self.done
        ]
        if not free:
            self.exhausted.add(scene)
            raise MSHABEpisodesExhaustedError(
                f"every task plan x spawn of scene {scene} "
                f"({base_env.scene_builder.build_configs[scene]}) was already collected or "
                "tried: the task plan has no new episode for it"
            )
        return free[int(rng.integers(len(free)))]

    def reset_options(
        self, env: Any, seeds: Sequence[int | None], env_ids: Sequence[int] | None
    ) -> dict[str, Any]:
        """Reset options choosing the episode of each (re)set env; `env_ids` None = all."""
        import torch

        base = env.unwrapped
        if env_ids is not None and len(env_ids) != base.num_envs:
            raise ValueError(
                "MS-HAB batches take the chosen task plans on full resets only "
                f"(reset of {len(env_ids)} of {base.num_envs} envs)"
            )
        scenes = self._scenes(base)
        if base.num_envs == 1:
            seed = int(seeds[0] or 0)
            slot_scenes = [scenes[seed % len(scenes)]]
        else:
            slot_scenes = [int(b) for b in base.build_config_idxs]
        keys = []
        for seed, scene in zip(seeds, slot_scenes, strict=True):
            key = self._draw(base, int(seed if seed is not None else 0), scene)
            if seed is not None:
                self.done.add(key)
            keys.append(key)
        return self.options_for(keys, one_env=base.num_envs == 1, torch_module=torch)

    @staticmethod
    def options_for(
        keys: Sequence[MSHABEpisodeKey], *, one_env: bool, torch_module: Any = None
    ) -> dict[str, Any]:
        """The reset options that make a (full) reset build `keys`, one per env. One env per
        process also sets its scene (reconfigure with `build_config_idxs`); a batch's scenes
        are fixed by its slots."""
        if torch_module is None:
            import torch as torch_module
        options: dict[str, Any] = {
            "task_plan_idxs": torch_module.tensor(
                [k.task_plan_idx for k in keys], dtype=torch_module.int
            ),
            "spawn_selection_idxs": [int(k.spawn_selection_idx) for k in keys],
        }
        if one_env:
            options.update(reconfigure=True, build_config_idxs=[keys[0].build_config_idx])
        return options

    @staticmethod
    def episode_meta(env: Any, i: int) -> dict[str, Any]:
        """Env i's current episode as MS-HAB's RecordEpisode records it (read after reset)."""
        base = env.unwrapped
        bci = int(base.build_config_idxs[i])
        names = getattr(base.scene_builder, "build_configs", None)
        return {
            "build_config_idx": bci,
            "build_config_name": str(names[bci]) if names is not None else None,
            "task_plan_idx": int(base.task_plan_idxs[i]),
            "init_config_idx": int(base.init_config_idxs[i]),
            "spawn_selection_idx": int(base.spawn_selection_idxs[i]),
        }


class MSHABEpisodesExhaustedError(RuntimeError):
    """A scene has no task plan x spawn left that was not collected or tried."""


def make_episode_planner(exclude: Iterable[Sequence[int]] = ()) -> MSHABEpisodePlanner:
    """The collector's planner factory for MS-HAB tasks (`RolloutSpec.episode_planner`)."""
    return MSHABEpisodePlanner(exclude)


# ---------------------------------------------------------------------------- run plan
def plan_mshab_run(
    task: TaskSpec,
    *,
    episodes: int,
    workers: int | None = None,
    num_envs: int | None = None,
    sim_backend: str | None = None,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    expert_checkpoint: str | Path | None = None,
    need_expert: bool = True,
    allow_uneven_scenes: bool = False,
    output: str | Path | None = None,
) -> RunPlan:
    """Everything about an MS-HAB run that can be known before building a scene: the
    requirements (`check_mshab_requirements`), the env batching, the scene count of the task
    plan and how the batch covers it, and the gym.make keyword arguments bound against the
    installed MS-HAB and ManiSkill signatures (when `mshab` imports)."""
    from geohat_data.sim.runtime import bind_env_kwargs, plan_env_batching, resolve_backend

    backend = resolve_backend(sim_backend or task.sim_backend)
    missing = check_mshab_requirements(
        task,
        asset_dir=asset_dir,
        checkpoint_root=checkpoint_root,
        sim_backend=backend,
        expert_checkpoint=expert_checkpoint,
        need_expert=need_expert,
    )
    errors: list[str] = []
    warnings: list[str] = []
    paths = resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)
    summary = None
    if paths.task_plan is not None and paths.task_plan.is_file():
        try:
            summary = read_task_plan(paths.task_plan)
        except ValueError as exc:
            errors.append(str(exc))
    try:
        batch = plan_env_batching(task, backend, workers, num_envs)
    except ValueError as exc:
        errors.append(str(exc))
        batch = None
    n_workers = batch.workers if batch else 0
    n_envs = batch.num_envs if batch else int(num_envs or 1)
    if summary is not None and batch is not None:
        if num_envs is None and n_envs > 1:
            n_envs = batch_size_for_scenes(summary.num_scenes, n_envs)
        try:
            warning = check_scene_coverage(
                summary.num_scenes, n_envs, allow_uneven=allow_uneven_scenes
            )
            if warning:
                warnings.append(warning)
        except UnevenScenesError as exc:
            errors.append(str(exc))
    plan = RunPlan(
        task=task.name,
        kind=task.kind,
        env_id=task.env_id,
        split=task.split or "train",
        sim_backend=backend,
        workers=n_workers,
        num_envs=n_envs,
        episodes=int(episodes),
        output=str(output) if output is not None else None,
        missing=missing,
        errors=errors,
        warnings=warnings,
        unverified=(
            "what only a run with the assets on a GPU shows is not checked: scene building, "
            "spawns and real success flags"
        ),
    )
    kwargs = mshab_env_kwargs(
        task,
        num_envs=n_envs,
        sim_backend=backend,
        task_plans=[],
        scene_builder_cls=summary.dataset if summary else "<from the task plan>",
        spawn_data_fp=paths.spawn_data or "",
    )
    plan.env_kwargs = recorded_env_kwargs(kwargs)
    if summary is not None:
        names = list(summary.scenes)
        plan.task_plan = summary.path
        plan.scenes = dict(summary.scenes)
        if n_envs == 1:
            per_env = {name: 1.0 for name in names}
            share = {name: episodes / len(names) for name in names}
        else:
            # MS-HAB sorts build configs by their index in the scene builder; the file's order is
            # the best guess of it without building the scene builder.
            counts = envs_per_scene(len(names), n_envs)
            per_env = {name: float(c) for name, c in zip(names, counts, strict=True)}
            share = {name: episodes * c / n_envs for name, c in zip(names, counts, strict=True)}
        plan.envs_per_scene = {k: int(v) for k, v in per_env.items()}
        plan.episodes_per_scene = share
    if not any(m.key == "mshab" for m in missing):
        try:
            importlib.import_module(task.env_module)
            binding = bind_env_kwargs(task.env_id, kwargs)
            plan.binding, plan.binding_ok = binding.describe(), binding.ok
        except Exception as exc:  # any failure to read the signatures is reported, not raised
            plan.binding = (
                f"could not bind against the installed mshab: {type(exc).__name__}: {exc}"
            )
            plan.binding_ok = False
    else:
        plan.binding = "not checked: `mshab` does not import (see missing)"
    return plan


# --------------------------------------------------------------------------------- filter
@dataclass(frozen=True)
class MSHABEventLabelFilter:
    """MS-HAB's episode filter: an episode is kept when its event label (computed by MS-HAB's
    `mshab.utils.label_dataset.get_episode_label_and_events` from the per-step success flags and
    infos; needs the env kwarg `add_event_tracker_info=True`) is one of `accept`.

    The collector calls it once per finished episode of env i with that episode's steps only
    (not the reset step), as MS-HAB's RecordEpisode does: `success` (T,) bool and `infos` a dict
    of per-step arrays (T, ...) sliced to env i."""

    accept: tuple[str, ...]

    def label(self, task_cfgs: Any, success: Any, infos: Mapping[str, Any]) -> str:
        """The episode's MS-HAB event label. `task_cfgs`: `MSHABEnvs.base_env.task_cfgs`."""
        # As mshab/envs/wrappers/record.py (07602db) labels the episodes it flushes.
        from mshab.utils.label_dataset import get_episode_label_and_events

        label, _events, _verbose = get_episode_label_and_events(task_cfgs, success, dict(infos))
        return str(label)

    def keep(self, label: str) -> bool:
        return label in self.accept

    def __call__(self, task_cfgs: Any, success: Any, infos: Mapping[str, Any]) -> tuple[bool, str]:
        """(keep, label) of one finished episode."""
        label = self.label(task_cfgs, success, infos)
        return self.keep(label), label


def mshab_event_label_filter(task: TaskSpec) -> MSHABEventLabelFilter | None:
    """The task's MS-HAB label filter, None when its episode_filter is not `mshab_label`."""
    spec = task.spec["episode_filter"]
    if spec["type"] != "mshab_label":
        return None
    return MSHABEventLabelFilter(accept=tuple(spec["accept"]))


def fit_batch_to_scenes(
    spec: Any, num_envs: int, *, requested: bool, allow_uneven: bool
) -> tuple[int, str | None]:
    """The GPU batch size of an MS-HAB collection: `num_envs` when the user chose it
    (`requested`), else the largest multiple of the task plan's scene count up to it; then
    `check_scene_coverage`. Returns (num_envs, warning or None)."""
    task = TaskSpec.from_dict(spec.env_factory_args["task"])
    paths = resolve_paths(task, asset_dir=spec.env_factory_args.get("asset_dir"))
    summary = read_task_plan(paths.task_plan)
    n = num_envs if requested else batch_size_for_scenes(summary.num_scenes, num_envs)
    return n, check_scene_coverage(summary.num_scenes, n, allow_uneven=allow_uneven)
