"""The MS-HAB path: requirement checks, env construction as MS-HAB's generator does it, and the
episode-label filter.

Nothing here downloads anything. `check_mshab_requirements` lists what a task still needs (the
`mshab` package, ManiSkill's YCB / ReplicaCAD / ReplicaCADRearrange assets, the expert checkpoint,
a CUDA GPU) and `MSHABRequirementsError` says exactly what is missing with the commands that get
it; `make_mshab_env` runs the check first, so `collect` stops before it does anything.

What MS-HAB's own generator does (github arth-shukla/mshab; `mshab/utils/gen/gen_data.py` at
commit 59f3556 and `mshab/envs/make.py` at 111b440, read but never run here: the MS-HAB APIs used
below are marked "MS-HAB API (unverified)"):

    plan_data = plan_data_from_file(task_plan_fp)                 # mshab.envs.planner
    env = gym.make(f"{Subtask}SubtaskTrain-v0", num_envs=252, max_episode_steps=200,
                   obs_mode="rgbd", reward_mode="normalized_dense",
                   control_mode="pd_joint_delta_pos", render_mode="all", shader_dir="minimal",
                   robot_uids="fetch", sim_backend="gpu", task_plans=plan_data.plans,
                   scene_builder_cls=plan_data.dataset, spawn_data_fp=...,
                   require_build_configs_repeated_equally_across_envs=False,
                   add_event_tracker_info=True, robot_force_mult=0.001,
                   robot_force_penalty_min=0.2, target_randomization=False, cam_dim=...)
    env = RecordEpisode(env, ..., label_episode=True, valid_episode_labels=[...])  # raw obs
    env = FetchDepthObservationWrapper(env, cat_state=True, cat_pixels=False)      # 42-d state
    env = FrameStack(env, num_stack=3, stacking_keys=["fetch_head_depth", "fetch_hand_depth"])
    env = FetchActionWrapper(env, stationary_base=False, stationary_torso=False,
                             stationary_head=True)
    venv = ManiSkillVectorEnv(env, max_episode_steps=200, ignore_terminations=True)

Here the recorder's place (right above gym.make, where MS-HAB puts its RecordEpisode) is taken by
`RawObservationTap`, which keeps the raw observation dict and the action the base env executed;
the vector env is built with `auto_reset=False` so the collector decides when to reset, and MS-HAB's
VectorRecordEpisodeStatistics / video wrappers are left out.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import shlex
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import yaml

from geohat_data.sources.sim.tasks import (
    ASSET_DIR_ENV,
    CHECKPOINTS_ENV,
    TaskPaths,
    TaskSpec,
    installed_mshab_targets,
    rearrange_dir,
    resolve_paths,
)

MSHAB_REPO = "https://github.com/arth-shukla/mshab"
MSHAB_CHECKPOINTS_REPO = "arth-shukla/mshab_checkpoints"
MANISKILL_MSHAB_BRANCH = (
    "git clone https://github.com/haosulab/ManiSkill.git -b mshab --single-branch"
)
# Expert type -> `algo.name` in the checkpoint's config.yml (MS-HAB's train configs).
_EXPERT_ALGO = {"mshab_ppo": "ppo", "mshab_sac": "sac"}
# Sim backends that need a CUDA device.
_GPU_BACKENDS = ("gpu", "physx_cuda")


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
        # MS-HAB API (unverified): importing mshab.envs registers the *SubtaskTrain-v0 envs.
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


def _check_checkpoint(task: TaskSpec, paths: TaskPaths) -> list[Missing]:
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
        "huggingface_hub < 1.0 calls it `huggingface-cli download` (same arguments). Checkpoints "
        f"elsewhere: set ${CHECKPOINTS_ENV} or pass --checkpoints."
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
) -> list[Missing]:
    """What `task` still needs before `make_mshab_env` can run it ([] when nothing).

    Checks, without downloading or creating anything: the `mshab` package (`import mshab.envs`);
    that `asset_dir` is where ManiSkill reads assets; YCB, ReplicaCAD and ReplicaCADRearrange
    (the task plan of the target and the spawn data); the expert checkpoint (policy.pt and
    config.yml, whose `algo.name` must match the expert type); a CUDA device when the sim
    backend (`sim_backend`, default the task's) is GPU."""
    if task.kind != "mshab":
        raise ValueError(f"task '{task.name}' is a {task.kind} task, not an MS-HAB one")
    paths = resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)
    missing = _check_package()
    missing += _check_assets(task, paths)
    missing += _check_checkpoint(task, paths)
    backend = sim_backend or task.sim_backend
    if backend in _GPU_BACKENDS and not _cuda_available():
        missing.append(
            Missing(
                "gpu",
                f"a CUDA GPU: sim_backend '{backend}' needs one and torch sees none",
                (),
                "MS-HAB's envs are built for GPU simulation (gen_data.py: 'we only allow gpu "
                "sim'). --sim-backend cpu is possible but untested with MS-HAB.",
            )
        )
    return missing


def format_missing(task: TaskSpec, missing: Sequence[Missing]) -> str:
    """The message of MSHABRequirementsError: every missing item with its commands."""
    where = f"{task.env_id}, {task.mshab_task}/{task.subtask}/{task.target}"
    lines = [
        f"cannot collect '{task.name}' ({where}): {len(missing)} requirement"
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
) -> TaskPaths:
    """The task's resolved paths, or MSHABRequirementsError listing everything missing."""
    missing = check_mshab_requirements(
        task, asset_dir=asset_dir, checkpoint_root=checkpoint_root, sim_backend=sim_backend
    )
    if missing:
        raise MSHABRequirementsError(task, missing)
    return resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)


# ----------------------------------------------------------------------------------- envs
def _copy_structure(obs: Any) -> Any:
    """Nested dicts copied, leaves (tensors / arrays) shared: wrappers above may pop keys."""
    if isinstance(obs, Mapping):
        return {k: _copy_structure(v) for k, v in obs.items()}
    return obs


class RawObservationTap(gym.Wrapper):
    """Sits directly on the base env (where MS-HAB's RecordEpisode sits) and keeps what a
    recorder needs: `last_obs`, the raw observation dict (`agent/qpos`, `extra/...`,
    `sensor_data/{fetch_head,fetch_hand}/{rgb,depth}`, `sensor_param/...`, batched torch
    tensors), and `last_action`, the action the base env was given (after MS-HAB's
    FetchActionWrapper, so head dims already held still)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last_obs: dict[str, Any] | None = None
        self.last_action: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.last_obs = _copy_structure(obs)
        self.last_action = None
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        self.last_action = action
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.last_obs = _copy_structure(obs)
        return obs, reward, terminated, truncated, info


@dataclass
class MSHABEnvs:
    """A batch of MS-HAB envs built like MS-HAB's generator, with both views of each step.

    `venv` is what the expert sees: `{"state": (N, 42), "pixels": {"fetch_head_depth",
    "fetch_hand_depth": (N, 3, 1, H, W)}}` (3 stacked depth frames, oldest first, int16/float
    mm); `tap.last_obs` is the raw observation a recorder stores. `auto_reset` is off: call
    `reset()` after `task.max_steps` steps (the envs ignore terminations and run full-length
    episodes, as in MS-HAB)."""

    task: TaskSpec
    paths: TaskPaths
    num_envs: int
    sim_backend: str
    venv: Any
    tap: RawObservationTap
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    @property
    def base_env(self) -> Any:
        """The unwrapped MS-HAB env (task_cfgs, subtask objects, ...)."""
        return self.tap.unwrapped

    def reset(self, seed: int | list[int] | None = None) -> tuple[Any, dict[str, Any], dict]:
        """(expert_obs, raw_obs, info) of a full reset."""
        obs, info = self.venv.reset(seed=seed)
        return obs, self.tap.last_obs or {}, info

    def step(self, action: Any) -> tuple[Any, dict[str, Any], Any, Any, Any, Any, dict]:
        """(expert_obs, raw_obs, executed_action, reward, terminated, truncated, info)."""
        obs, reward, terminated, truncated, info = self.venv.step(action)
        return (
            obs,
            self.tap.last_obs or {},
            self.tap.last_action,
            reward,
            terminated,
            truncated,
            info,
        )

    def describe(self) -> dict[str, Any]:
        """JSON-serializable env description for episode metadata."""
        return {
            "env_id": self.task.env_id,
            "num_envs": self.num_envs,
            "sim_backend": self.sim_backend,
            "max_episode_steps": self.task.max_steps,
            "env_kwargs": self.env_kwargs,
            "task_plan": str(self.paths.task_plan),
            "spawn_data": str(self.paths.spawn_data),
            "wrappers": self.task.wrappers,
        }

    def close(self) -> None:
        self.venv.close()


def make_mshab_base_env(
    task: TaskSpec,
    *,
    num_envs: int | None = None,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    sim_backend: str | None = None,
    check: bool = True,
) -> tuple[gym.Env, TaskPaths, dict[str, Any], int, str]:
    """`gym.make` of `task`'s MS-HAB env with gen_data.py's arguments and no MS-HAB wrappers:
    raw observations, as the recorder sees them (the collector's MSHABExpert stacks frames and
    assembles the 42-dim state itself). Returns (env, paths, recorded kwargs, num_envs, backend).

    Runs `check_mshab_requirements` first (`check=False` skips it, e.g. when the caller just
    did) and raises MSHABRequirementsError before anything is built."""
    backend = sim_backend or task.sim_backend
    if check:
        paths = require_mshab(
            task, asset_dir=asset_dir, checkpoint_root=checkpoint_root, sim_backend=backend
        )
    else:
        paths = resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)
    n = int(num_envs) if num_envs is not None else task.num_envs(backend)

    # MS-HAB API (unverified): module paths and signatures as in mshab/envs/make.py @111b440.
    importlib.import_module(task.env_module)  # registers the envs
    from mshab.envs.planner import plan_data_from_file

    plan_data = plan_data_from_file(str(paths.task_plan))
    kwargs = task.env_kwargs
    kwargs["sim_backend"] = backend
    recorded_kwargs = dict(kwargs)
    kwargs.update(
        num_envs=n,
        max_episode_steps=task.max_steps,
        task_plans=plan_data.plans,
        scene_builder_cls=plan_data.dataset,
        spawn_data_fp=str(paths.spawn_data),
    )
    return gym.make(task.env_id, **kwargs), paths, recorded_kwargs, n, backend


def make_collect_env(spec: Any, num_envs: int) -> gym.Env:
    """The collector's env factory for MS-HAB tasks (`RolloutSpec.env_factory`)."""
    task = TaskSpec.from_dict(spec.env_factory_args["task"])
    env, *_ = make_mshab_base_env(
        task,
        num_envs=num_envs,
        asset_dir=spec.env_factory_args.get("asset_dir"),
        checkpoint_root=spec.env_factory_args.get("checkpoint_root"),
        sim_backend=spec.env_factory_args.get("sim_backend"),
    )
    return env


def make_mshab_env(
    task: TaskSpec,
    *,
    num_envs: int | None = None,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    sim_backend: str | None = None,
    check: bool = True,
) -> MSHABEnvs:
    """Build `task`'s envs the way MS-HAB's gen_data.py does (see the module docstring), with
    MS-HAB's own wrapper stack on top of `make_mshab_base_env`. `num_envs` defaults to the
    task's for the sim backend; `sim_backend` overrides the task's (gpu)."""
    env, paths, recorded_kwargs, n, backend = make_mshab_base_env(
        task,
        num_envs=num_envs,
        asset_dir=asset_dir,
        checkpoint_root=checkpoint_root,
        sim_backend=sim_backend,
        check=check,
    )
    wrappers = task.wrappers
    from mani_skill.vector.wrappers.gymnasium import ManiSkillVectorEnv
    from mshab.envs.wrappers import FetchActionWrapper, FetchDepthObservationWrapper, FrameStack

    tap = RawObservationTap(env)
    wrapped: gym.Env = FetchDepthObservationWrapper(
        tap, cat_state=wrappers["cat_state"], cat_pixels=wrappers["cat_pixels"]
    )
    if wrappers["frame_stack"] is not None:
        keys = ["all_depth"] if wrappers["cat_pixels"] else ["fetch_head_depth", "fetch_hand_depth"]
        wrapped = FrameStack(wrapped, num_stack=wrappers["frame_stack"], stacking_keys=keys)
    wrapped = FetchActionWrapper(
        wrapped,
        stationary_base=wrappers["stationary_base"],
        stationary_torso=wrappers["stationary_torso"],
        stationary_head=wrappers["stationary_head"],
    )
    # max_episode_steps is passed as make.py does; ManiSkillVectorEnv ignores it for a built env
    # (the TimeLimit from gym.make applies).
    venv = ManiSkillVectorEnv(
        wrapped,
        max_episode_steps=task.max_steps,
        ignore_terminations=wrappers["continuous_task"],
        auto_reset=False,
    )
    return MSHABEnvs(
        task=task,
        paths=paths,
        num_envs=n,
        sim_backend=backend,
        venv=venv,
        tap=tap,
        env_kwargs=recorded_kwargs,
    )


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
        # MS-HAB API (unverified): as imported by mshab/envs/wrappers/record.py @59f3556.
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
