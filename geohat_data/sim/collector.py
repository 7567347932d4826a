"""Expert rollouts -> committed successful Episodes: vectorized, truncated at the first success,
resumable, shardable.

One rollout loop (`run_rollouts`) drives a batch of envs with a buffer per env. Built-in scenes
reset each env as soon as its episode ends (partial resets), so no env idles; MS-HAB tasks run
every episode for all `max_steps` steps and reset the whole batch at once, as MS-HAB's generator
does (its label filter judges whole episodes, and its envs honour chosen task plans and restore
articulation state only on full resets). On a GPU the loop runs once over a ManiSkill GPU-sim
batch; on CPU, `collect` runs it in spawned single-env worker processes (one per usable CPU,
`LP_NUM_THREADS=1`) and writes what they return through the one EpisodeWriter.

Seeds: attempt k of shard s uses seed `seed_start + s + k * num_shards`, so shards are disjoint.
Every committed episode records its seed, and every failed attempt is recorded in the store's
`collection` attribute, so a rerun after a crash, Ctrl-C or kill continues with the seeds not yet
tried and never repeats one. Where a seed does not identify the episode (MS-HAB: the scene comes
with the env slot, the task plan and spawn with the reset options), an episode planner records
the episode's identity too and the run never repeats an episode either.

Recorded actions are the executed ones: the expert's action clipped to [-1, 1] (every Fetch
controller clips its normalized input the same way, so execution is identical) with the head
dims zeroed where the task says so (MS-HAB's FetchActionWrapper).

Action noise (`RolloutSpec.action_noise`, `collect --action-noise`; DART, Laskey et al. 2017):
the env executes the expert's action plus temporally correlated Gaussian noise on the delta and
velocity dims, while the recorded action stays the expert's own (clipped) one. The expert, a
closed-loop controller over privileged state, corrects the deviation the noise causes, so the
demonstrations show the corrective actions of states slightly off the expert's own path: the
states a learned policy drifts into. Each episode's noise is drawn from its seed.

DAgger (`RolloutSpec.driver`, `collect --dagger-policy CKPT`; Ross et al. 2011): a trained
policy drives the episode (`driver.PolicyDriver`; the expert with probability beta, drawn
from the seed) and the recorded action at each state is the expert's, which also runs at
every step; every episode is kept, since the failed ones hold the states the policy needs
labels for. Each episode's meta says who drove it ("actor") and that its actions are labels
("action_is": "expert_label").
"""

from __future__ import annotations

import importlib
import queue
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.arrays import to_numpy
from geohat_data.embodiment import Embodiment
from geohat_data.robots import fetch
from geohat_data.sim.recorder import FrameRecorder, base_pose_matrices
from geohat_data.sim.rollout import Slot, run_episodes
from geohat_data.sim.runtime import (
    env_count,
    make_env,
    num_envs_of,
    plan_env_batching,
    run_worker_pool,
)


@dataclass(frozen=True)
class RolloutSpec:
    """Everything a worker needs to roll out one task (picklable)."""

    task: str
    env_id: str
    env_kwargs: dict[str, Any]
    expert: dict[str, Any]
    cameras: dict[str, str] = field(default_factory=lambda: dict(fetch.CAMERAS))
    state_terms: tuple[str, ...] = ("qpos", "qvel", "tcp_pose_wrt_base")
    privileged_extras: tuple[str, ...] = ()
    max_steps: int = 200
    # Keep steps 0..k, k = first success; an episode may then stop at its success unless the
    # filter needs the whole episode (MS-HAB's labels) or the batch resets only as a whole.
    truncate_at_success: bool = True
    # Reset the whole batch at once, after every env ran max_steps (MS-HAB).
    full_resets: bool = False
    zero_head_actions: bool = False
    head_action_dims: tuple[int, ...] = fetch.HEAD_ACTION_DIMS
    embodiment: str = "fetch_mshab"
    setup_modules: tuple[str, ...] = ("geohat_data.sim.envs",)
    # "module:function(spec, num_envs) -> env"; MS-HAB tasks use mshab_env.make_collect_env.
    env_factory: str = "geohat_data.sim.runtime:make_gym_env"
    env_factory_args: dict[str, Any] = field(default_factory=dict)
    # "module:function(exclude) -> planner": chooses each reset's episode and records its
    # identity (MS-HAB: mshab_env.make_episode_planner); "" for none.
    episode_planner: str = ""
    episode_filter: dict[str, Any] = field(default_factory=lambda: {"type": "success"})
    # The task's num_envs per sim backend and its declared backend (for plan_env_batching).
    num_envs_table: dict[str, int] = field(default_factory=lambda: {"cpu": 2})
    declared_backend: str = "auto"
    # DART noise on the executed actions (see the module docstring and `parse_action_noise`):
    # {"arm": std, "base": std, "corr_steps": k, "burst_prob": p} in normalized action units;
    # None = execute the expert's action as is.
    action_noise: dict[str, float] | None = None
    # DAgger (`driver.parse_driver`, `collect --dagger-policy`): {"checkpoint": path, "beta": b};
    # a trained policy drives each episode (the expert with probability beta), the expert's
    # action is recorded at every state, and every episode is kept, failed or not.
    driver: dict[str, Any] | None = None

    @property
    def sim_backend(self) -> str:
        """The sim backend this spec runs ('auto' when it names none)."""
        return str(
            self.env_kwargs.get("sim_backend")
            or self.env_factory_args.get("sim_backend")
            or self.declared_backend
        )

    def num_envs(self, backend: str) -> int:
        """The task's parallel envs for a sim backend."""
        try:
            return env_count(self.num_envs_table, backend)
        except ValueError as exc:
            raise ValueError(f"task '{self.task}': {exc}") from None

    @property
    def stops_at_success(self) -> bool:
        """Whether an episode ends at its first success (else it runs max_steps)."""
        return (
            self.truncate_at_success
            and not self.full_resets
            and self.episode_filter.get("type") != "mshab_label"
        )


@dataclass
class RolloutResult:
    """One finished attempt."""

    seed: int
    success: bool  # kept (passed the episode filter)
    steps: int
    success_step: int | None
    episode: Any = None  # Episode when kept
    reason: str = ""
    # The episode's identity where a planner records one (MS-HAB: [bci, tpi, ssi]).
    key: tuple[int, ...] | None = None
    scene: str | None = None
    actor: str = "expert"  # who drove the episode: "expert", or "policy" (DAgger)
    reached_success: bool = False  # the success flag was set (kept or not)


def rollout_spec_for_task(
    task: Any,
    *,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    expert_checkpoint: str | Path | None = None,
    sim_backend: str | None = None,
) -> RolloutSpec:
    """Turn a declared task (`tasks.TaskSpec`) into what the workers run."""
    from geohat_data.sim.tasks import resolve_paths

    expert = dict(task.expert)
    kwargs = dict(task.env_kwargs)
    if sim_backend:
        kwargs["sim_backend"] = sim_backend
    factory, factory_args, planner = "geohat_data.sim.runtime:make_gym_env", {}, ""
    if expert_checkpoint is not None:
        expert["checkpoint_path"] = str(expert_checkpoint)
    elif "checkpoint" in expert:
        paths = resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)
        expert["checkpoint_path"] = str(paths.checkpoint)
    mshab = task.kind == "mshab"
    if mshab:
        factory = "geohat_data.sim.mshab_env:make_collect_env"
        planner = "geohat_data.sim.mshab_env:make_episode_planner"
        factory_args = {
            "task": task.to_dict(),
            "asset_dir": str(asset_dir) if asset_dir else None,
            "checkpoint_root": str(checkpoint_root) if checkpoint_root else None,
            "sim_backend": sim_backend,
        }
    return RolloutSpec(
        task=task.name,
        env_id=task.env_id,
        env_kwargs=kwargs,
        expert=expert,
        cameras=dict(task.cameras),
        state_terms=tuple(task.state_terms),
        privileged_extras=tuple(task.privileged_extras),
        max_steps=task.max_steps,
        truncate_at_success=task.truncate_at_success,
        full_resets=mshab,
        zero_head_actions=task.zero_head_actions,
        embodiment=task.embodiment,
        setup_modules=(task.env_module,),
        env_factory=factory,
        env_factory_args=factory_args,
        episode_planner=planner,
        episode_filter=dict(task.episode_filter),
        num_envs_table=dict(task.spec["num_envs"]),
        declared_backend=task.sim_backend,
    )


def spec_embodiment(spec: RolloutSpec) -> Embodiment:
    """The dataset embodiment: the task's, describing the state the spec records."""
    return Embodiment.load(spec.embodiment).with_state_terms(
        spec.state_terms, spec.privileged_extras
    )


def make_planner(spec: RolloutSpec, exclude: Iterable[Any] = ()) -> Any:
    """The spec's episode planner (None when it names none)."""
    if not spec.episode_planner:
        return None
    module, _, func = spec.episode_planner.partition(":")
    return getattr(importlib.import_module(module), func)(exclude)


# ------------------------------------------------------------------------- step infos
def _numpy_tree(x: Any) -> Any:
    """A (nested) info dict with every leaf as numpy (one device-to-host copy per leaf)."""
    if isinstance(x, Mapping):
        return {k: _numpy_tree(v) for k, v in x.items()}
    return to_numpy(x)


def _row(tree: Any, i: int, n: int) -> Any:
    """Env i's entry of a batched numpy info tree (leaves without an env axis are shared)."""
    if isinstance(tree, dict):
        return {k: _row(v, i, n) for k, v in tree.items()}
    return tree[i] if tree.ndim and tree.shape[0] == n else tree


def _stack(rows: list[Any]) -> Any:
    if rows and isinstance(rows[0], dict):
        return {k: _stack([r[k] for r in rows]) for k in rows[0]}
    return np.stack(rows)


class InfoHistory:
    """The per-step info dicts of a batch, converted to numpy once per step, from which the
    infos of env i's episode (its steps after the reset, as MS-HAB's recorder labels them) are
    sliced when it ends."""

    def __init__(self, num_envs: int) -> None:
        self.num_envs = num_envs
        self.steps: list[Any] = []
        self.offset = 0  # global index of self.steps[0]
        self.start = [0] * num_envs

    def begin(self, env_ids: Iterable[int]) -> None:
        """The envs `env_ids` start an episode at the next step."""
        for i in env_ids:
            self.start[int(i)] = self.offset + len(self.steps)

    def append(self, info: Mapping[str, Any]) -> None:
        self.steps.append(_numpy_tree(info))

    def episode(self, i: int) -> Any:
        """Env i's infos since its episode began: each leaf (T, ...)."""
        rows = self.steps[self.start[i] - self.offset :]
        return _stack([_row(step, i, self.num_envs) for step in rows])

    def trim(self, active: Iterable[int]) -> None:
        """Drop steps no running episode needs."""
        keep_from = min((self.start[i] for i in active), default=self.offset + len(self.steps))
        drop = keep_from - self.offset
        if drop > 0:
            del self.steps[:drop]
            self.offset = keep_from


def _label_judge(spec: RolloutSpec, env: Any) -> Callable[[np.ndarray, Any], tuple[bool, str]]:
    """MS-HAB's label filter as a function of one episode's success flags and infos."""
    from geohat_data.sim.mshab_env import MSHABEventLabelFilter

    label_filter = MSHABEventLabelFilter(accept=tuple(spec.episode_filter["accept"]))

    def judge(success: np.ndarray, infos: Any) -> tuple[bool, str]:
        return label_filter(env.unwrapped.task_cfgs, success, infos)

    return judge


# ---------------------------------------------------------------------------- rollouts
def executed_actions(raw: Any, spec: RolloutSpec) -> tuple[np.ndarray, np.ndarray]:
    """(executed (N, A) float32, clipped values per env (N,)): the expert's actions clipped to
    [-1, 1] as every Fetch controller clips them, head dims zeroed where the task says so (what
    MS-HAB's FetchActionWrapper with stationary_head does). This is what the env executes and
    what is recorded."""
    raw = np.asarray(raw, dtype=np.float32)
    executed = np.clip(raw, -1.0, 1.0)
    if spec.zero_head_actions:
        executed[:, list(spec.head_action_dims)] = 0.0
    return executed, np.sum(executed != raw, axis=1)


# Seed-stream tag of the action noise (distinct from every other per-episode stream).
_ACTION_NOISE_STREAM = 0xDA27


def parse_action_noise(text: str | None) -> dict[str, float] | None:
    """'arm=0.1,base=0.15,corr_steps=10' -> {"arm": 0.1, "base": 0.15, "corr_steps": 10.0,
    "burst_prob": 0.0}; None or '' -> None. Unnamed keys default to arm 0, base 0, corr_steps 1
    (white noise), burst_prob 0 (continuous noise). ValueError for unknown keys or bad values."""
    if not text:
        return None
    out = {"arm": 0.0, "base": 0.0, "corr_steps": 1.0, "burst_prob": 0.0}
    for item in text.split(","):
        key, _, value = item.partition("=")
        key = key.strip()
        if key not in out:
            raise ValueError(
                f"action noise key {key!r}: expected arm, base, corr_steps or burst_prob"
            )
        out[key] = float(value)
    if out["arm"] < 0 or out["base"] < 0 or out["corr_steps"] < 1:
        raise ValueError(f"action noise {text!r}: stds must be >= 0 and corr_steps >= 1")
    if not 0 <= out["burst_prob"] <= 1:
        raise ValueError(f"action noise {text!r}: burst_prob is a probability per step")
    return out


class ActionNoise:
    """Per-env noise over the action dims (see RolloutSpec.action_noise): std `arm` on the arm
    subspace's delta dims, `base` on the base dims, 0 on absolute ones (the gripper) and on
    zeroed head dims; restarted at each episode from its seed.

    Continuous (burst_prob 0): an Ornstein-Uhlenbeck process with time constant corr_steps.
    Bursts (burst_prob p > 0): quiet, and at each quiet step with probability p a push starts:
    one Gaussian offset held for corr_steps steps, then quiet again. Pushes displace the robot by
    as much as a policy's errors do while leaving the expert quiet time to recover and to meet
    the tight thresholds of its fine phases (continuous noise of that size keeps it from
    finishing: 2 of 11 pick attempts succeeded with arm 0.2, base 0.15, corr_steps 8)."""

    def __init__(self, cfg: Mapping[str, float], spec: RolloutSpec, num_envs: int) -> None:
        emb = spec_embodiment(spec)
        sigma = np.zeros(emb.action_dim, dtype=np.float64)
        kinds = emb.action_kinds
        for d in emb.arm_dims:
            if kinds[d] != "absolute":
                sigma[d] = float(cfg.get("arm", 0.0))
        for d in emb.base_dims:
            if kinds[d] != "absolute":
                sigma[d] = float(cfg.get("base", 0.0))
        if spec.zero_head_actions:
            sigma[list(spec.head_action_dims)] = 0.0
        self.sigma = sigma
        self.corr_steps = float(cfg.get("corr_steps", 1.0))
        self.decay = float(np.exp(-1.0 / self.corr_steps))
        self.burst_prob = float(cfg.get("burst_prob", 0.0))
        self.state = np.zeros((num_envs, emb.action_dim))
        self.left = np.zeros(num_envs, dtype=np.int64)  # steps left in the current burst
        self.rngs: list[np.random.Generator | None] = [None] * num_envs

    def reset(self, i: int, seed: int) -> None:
        self.state[i] = 0.0
        self.left[i] = 0
        self.rngs[i] = np.random.default_rng([int(seed), _ACTION_NOISE_STREAM])

    def _advance(self, i: int, rng: np.random.Generator) -> None:
        if self.burst_prob <= 0:
            eps = rng.standard_normal(self.sigma.shape[0])
            a = self.decay
            self.state[i] = a * self.state[i] + np.sqrt(1.0 - a * a) * self.sigma * eps
        elif self.left[i] > 0:
            self.left[i] -= 1
            if self.left[i] == 0:
                self.state[i] = 0.0
        elif rng.random() < self.burst_prob:
            self.state[i] = self.sigma * rng.standard_normal(self.sigma.shape[0])
            self.left[i] = max(1, int(round(self.corr_steps)))

    def __call__(self, executed: np.ndarray, active: list[int]) -> np.ndarray:
        """The actions to send: `executed` plus this step's noise, clipped to [-1, 1]."""
        out = executed.astype(np.float32, copy=True)
        for i in active:
            rng = self.rngs[i]
            if rng is None:
                continue
            self._advance(i, rng)
            out[i] += self.state[i].astype(np.float32)
        return np.clip(out, -1.0, 1.0)


class _CollectHooks:
    """The collector's side of the episode loop: the expert acts, the recorder records, the
    episode filter judges, results go to `emit`."""

    def __init__(
        self,
        env: Any,
        expert: Any,
        spec: RolloutSpec,
        emit: Callable[[RolloutResult], None],
        driver: Any = None,
    ) -> None:
        num_envs = num_envs_of(env)
        self.env, self.expert, self.spec, self.emit = env, expert, spec, emit
        # DAgger: the policy (driver.PolicyDriver) executes, the expert labels.
        self.driver = driver
        self.actors = ["expert"] * num_envs
        self.recorder = FrameRecorder(
            num_envs, spec.cameras, list(spec.state_terms), list(spec.privileged_extras)
        )
        # A DAgger collection keeps every episode: its failures hold the states it is for.
        self.filter_type = "none" if driver is not None else spec.episode_filter.get("type", "success")
        self.judge = _label_judge(spec, env) if self.filter_type == "mshab_label" else None
        self.history = InfoHistory(num_envs) if self.judge is not None else None
        self.clipped = np.zeros(num_envs, dtype=np.int64)
        self.running: set[int] = set()
        self.noise = ActionNoise(spec.action_noise, spec, num_envs) if spec.action_noise else None
        self.expert_actions: np.ndarray | None = None

    def on_start(self, obs: Any, reset_ids: list[int], started_slots: dict[int, Slot]) -> None:
        started = list(started_slots)
        self.expert.reset(self.env, obs, np.array(reset_ids))
        self.recorder.observe(obs, started, base_pose_matrices(self.env))
        self.clipped[started] = 0
        self.running |= set(started)
        if self.noise is not None:
            for i, slot in started_slots.items():
                self.noise.reset(i, int(slot.job))
        if self.driver is not None:
            from geohat_data.sim.driver import episode_actor

            for i, slot in started_slots.items():
                self.actors[i] = episode_actor(int(slot.job), self.driver.beta)
            driven = [i for i in started if self.actors[i] == "policy"]
            self.driver.start(driven, [int(started_slots[i].job) for i in driven])
        if self.history is not None:
            self.history.begin(started)
            self.history.trim(self.running)

    def act(self, obs: Any, active: list[int]) -> np.ndarray:
        raw = np.asarray(self.expert.act(self.env, obs), dtype=np.float32)
        executed, clipped = executed_actions(raw.reshape(len(self.clipped), -1), self.spec)
        self.clipped += clipped
        if self.driver is not None:
            # DAgger: the expert's action is the label; the policy's is executed.
            self.expert_actions = executed
            driven = [i for i in active if self.actors[i] == "policy"]
            if not driven:
                return executed
            policy_actions, _ = executed_actions(self.driver.act(obs, driven), self.spec)
            out = executed.copy()
            out[driven] = policy_actions[driven]
            return out
        if self.noise is None:
            return executed
        # DART: the env executes a perturbed action, the expert's own is recorded.
        self.expert_actions = executed
        return self.noise(executed, active)

    def on_step(
        self, actions: np.ndarray, obs: Any, info: Any, success: np.ndarray, active: list[int]
    ) -> None:
        relabelled = self.noise is not None or self.driver is not None
        recorded = self.expert_actions if relabelled else actions
        self.recorder.act(recorded, success, active)
        if self.history is not None:
            self.history.append(info)

    def on_continue(self, obs: Any, still: list[int]) -> None:
        self.recorder.observe(obs, still, base_pose_matrices(self.env))

    def on_end(self, i: int, slot: Slot, obs: Any) -> None:
        """Judge env i's finished episode and emit it."""
        spec, k = self.spec, slot.first_success
        label = None
        if self.judge is not None:
            success = np.array(self.recorder.buffers[i].success, dtype=bool)
            keep, label = self.judge(success, self.history.episode(i))  # type: ignore[union-attr]
            reason = "" if keep else f"MS-HAB label '{label}' not accepted"
        elif self.filter_type == "none":
            keep, reason = True, ""
        else:
            keep = k is not None
            reason = "" if keep else f"no success within {spec.max_steps} steps"
        last = k if (k is not None and spec.truncate_at_success) else slot.steps - 1
        meta: dict[str, Any] = {
            "seed": int(slot.job),
            "attempt_steps": int(slot.steps),
            "success_step": k,
            "truncated_at_success": bool(k is not None and spec.truncate_at_success),
            "actions_clipped": int(self.clipped[i]),
        }
        if spec.action_noise:
            meta["action_noise"] = dict(spec.action_noise)
        if self.driver is not None:
            # action[t] is what the expert would have done at state t, not what was executed.
            meta["actor"] = self.actors[i]
            meta["action_is"] = "expert_label" if self.actors[i] == "policy" else "executed"
            meta["driver"] = self.driver.describe()
        if label is not None:
            meta["mshab_label"] = label
        key = scene = None
        if slot.origin is not None:
            meta["mshab"] = slot.origin
            key = tuple(int(slot.origin[n]) for n in PROVENANCE_KEY_FIELDS)
            scene = slot.origin.get("build_config_name")
        episode = self.recorder.finish(i, last, meta) if keep else None
        self.recorder.clear([i])
        self.running.discard(i)
        self.emit(
            RolloutResult(
                int(slot.job), keep, slot.steps, k, episode, reason, key, scene,
                actor=self.actors[i], reached_success=k is not None,
            )
        )  # fmt: skip


# The episode identity of a planner's origin record (MS-HAB: scene, task plan, spawn).
PROVENANCE_KEY_FIELDS = ("build_config_idx", "task_plan_idx", "spawn_selection_idx")


def run_rollouts(
    env: Any,
    expert: Any,
    spec: RolloutSpec,
    next_seed: Callable[[], int | None],
    emit: Callable[[RolloutResult], None],
    planner: Any = None,
    driver: Any = None,
) -> int:
    """Roll out episodes on every env of a (batched) env until `next_seed` returns None and all
    running episodes are done (`rollout.run_episodes`). `planner` (see `make_planner`) chooses
    each reset's episodes and says where they came from; `driver` (a `driver.PolicyDriver`,
    DAgger) executes its policy's actions while the expert's are recorded. Returns the env
    steps taken (of envs with work)."""
    return run_episodes(
        env,
        _CollectHooks(env, expert, spec, emit, driver),
        next_seed,
        int,
        max_steps=spec.max_steps,
        stop_at_success=spec.stops_at_success,
        full_resets=spec.full_resets,
        planner=planner,
    )


# ------------------------------------------------------------------------ worker sessions
class CollectSession:
    """What one worker keeps for a whole collection (a spawned process or a Ray actor): the
    env, the expert and the episode planner. A job is a seed, or a block of seeds for a
    batched env; its messages are one ("result", RolloutResult) per seed."""

    def __init__(self, spec: RolloutSpec, exclude: list[Any], num_envs: int = 1) -> None:
        from geohat_data.sim.experts import make_expert

        self.spec = spec
        self.env = make_env(spec, num_envs)
        # The expert runs where the sim's tensors are (the GPU for the GPU sim).
        self.expert = make_expert(spec.expert, device=str(self.env.unwrapped.device))
        self.planner = make_planner(spec, exclude)
        self.driver = None
        if spec.driver is not None:
            from geohat_data.sim.driver import PolicyDriver

            device = str(self.env.unwrapped.device)
            self.driver = PolicyDriver(spec.driver, spec, num_envs_of(self.env), device=device)
        self.control_hz = getattr(self.env.unwrapped, "control_freq", None)

    def ready(self) -> dict[str, Any]:
        out = self.expert.describe()
        return out if self.driver is None else {**out, "dagger_driver": self.driver.describe()}

    def run(self, job: int | list[int]) -> list[tuple[str, RolloutResult]]:
        todo = [job] if isinstance(job, int) else list(job)
        out: list[tuple[str, RolloutResult]] = []

        def emit(result: RolloutResult) -> None:
            if result.episode is not None:
                result.episode.meta["control_freq_hz"] = self.control_hz
            out.append(("result", result))

        run_rollouts(
            self.env,
            self.expert,
            self.spec,
            lambda: todo.pop(0) if todo else None,
            emit,
            self.planner,
            self.driver,
        )
        return out

    def close(self) -> None:
        self.env.close()


# --------------------------------------------------------------------------------- collect
@dataclass
class CollectReport:
    path: str
    wanted: int
    committed: int = 0
    added: int = 0
    attempts: int = 0
    failures: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    # Successful episodes handed to the writer (committed or about to be).
    accepted: int = 0
    # Finished episodes dropped because another worker had already done the same one.
    duplicates: int = 0
    expert: dict[str, Any] = field(default_factory=dict)
    layout: str = ""
    # Committed episodes per scene (MS-HAB build config name), the whole store.
    episodes_per_scene: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    # Ray runs: actors alive per host, as last reported.
    workers_alive: dict[str, int] = field(default_factory=dict)
    # DAgger: episodes the policy drove this run, and how many of them reached success.
    driven: int = 0
    driven_successes: int = 0

    @property
    def success_rate(self) -> float | None:
        return (self.attempts - self.failures) / self.attempts if self.attempts else None

    def summary(self) -> str:
        rate = f"{100 * self.success_rate:.1f} %" if self.success_rate is not None else "-"
        sps = self.env_steps / self.wall_s if self.wall_s else 0.0
        # A DAgger run keeps every attempt: its success figure is the policy's, below.
        rate_text = "" if self.driven else f", expert success rate {rate}"
        text = (
            f"{self.path}: {self.committed}/{self.wanted} episodes ({self.added} new); "
            f"this run {self.attempts} attempts{rate_text}, "
            f"{self.env_steps} env steps at {sps:.1f} steps/s"
        )
        if self.duplicates:
            text += f"; {self.duplicates} duplicate episode(s) dropped"
        if self.driven:
            text += (
                f"; DAgger: the policy drove {self.driven} episode(s) (all kept, labelled by the "
                f"expert) and succeeded in {self.driven_successes} "
                f"({100 * self.driven_successes / self.driven:.1f} %)"
            )
        if self.episodes_per_scene:
            counts = sorted(self.episodes_per_scene.values())
            text += (
                f"\n  episodes per scene ({len(counts)} scenes): min {counts[0]}, "
                f"median {counts[len(counts) // 2]}, max {counts[-1]}"
            )
        return text

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "success_rate": self.success_rate}


class _CommitThread:
    """Runs `commit(job)` for each `put(job)` in order on one background thread. An error there
    is raised in the caller at the next `put` or at `close`, which waits for every job. At most
    `max_pending` jobs wait: a writer slower than the rollouts makes `put` block, so finished
    episodes never pile up in memory (the workers wait instead)."""

    def __init__(self, commit: Callable[[Any], None], max_pending: int = 8) -> None:
        import threading

        self._commit = commit
        self._jobs: queue.Queue[Any] = queue.Queue(maxsize=max_pending)
        # Seconds `put` waited for room: the writer was the bottleneck that long.
        self.blocked_s = 0.0
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="episode-commit", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is _STOP:
                return
            if self._error is None:
                try:
                    self._commit(job)
                except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                    self._error = exc

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def put(self, job: Any) -> None:
        self._raise()
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            t0 = time.perf_counter()
            self._jobs.put(job)
            self.blocked_s += time.perf_counter() - t0

    def close(self) -> None:
        self._jobs.put(_STOP)
        self._thread.join()
        self._raise()


_STOP = object()


class CollectionMismatchError(ValueError):
    """The store was collected with other seeds/shards than this run asks for."""


def _seed_iter(seed_start: int, shard: int, num_shards: int, done: set[int]) -> Iterator[int]:
    k = 0
    while True:
        seed = seed_start + shard + k * num_shards
        if seed not in done:
            yield seed
        k += 1


def _episode_key(meta: Mapping[str, Any]) -> tuple[int, ...] | None:
    """The identity a planner recorded in an episode's metadata (MS-HAB provenance)."""
    m = meta.get("mshab")
    if not isinstance(m, Mapping):
        return None
    try:
        return tuple(int(m[n]) for n in PROVENANCE_KEY_FIELDS)
    except (KeyError, TypeError, ValueError):
        return None


class _Ledger:
    """A store's collection record and this run's bookkeeping: attempts, failures, duplicates,
    the seeds and episodes already tried (never repeated), episodes per scene. Seeded from the
    store's `collection` attribute and committed episodes, so a resumed run goes on from them."""

    RUN_KEYS = ("seed_start", "shard", "num_shards", "env_id", "action_noise", "driver")

    def __init__(self, record: dict[str, Any], prior: Any, metas: list[dict[str, Any]]) -> None:
        prior = prior or {}
        self.record = record
        self.failed: list[int] = list(prior.get("failed_seeds", []))
        self.failed_keys: list[list[int]] = [list(k) for k in prior.get("failed_episodes", [])]
        self.history = {
            k: int(prior.get(k, 0))
            for k in ("attempts", "failures", "duplicates", "driven", "driven_successes")
        }
        self.start = dict(self.history)
        self.done_seeds = {int(m["seed"]) for m in metas if "seed" in m} | set(self.failed)
        self.seen_keys = {k for k in map(_episode_key, metas) if k is not None}
        self.seen_keys |= {tuple(k) for k in self.failed_keys}
        self.per_scene: dict[str, int] = {}
        for m in metas:
            self.count_scene((m.get("mshab") or {}).get("build_config_name"))

    @staticmethod
    def check_matches(prior: Any, record: dict[str, Any], out: Any) -> None:
        """CollectionMismatchError when the store was collected with other seeds / shards."""
        for key in _Ledger.RUN_KEYS:
            if prior and prior.get(key) != record[key]:
                raise CollectionMismatchError(
                    f"{out}: was collected with {key}={prior.get(key)!r}, this run asks for "
                    f"{record[key]!r}; rerun with the same value or write to a new store"
                )

    def count_scene(self, scene: str | None) -> None:
        if scene is not None:
            self.per_scene[scene] = self.per_scene.get(scene, 0) + 1

    def account(self, result: RolloutResult, report: CollectReport, wanted: int) -> bool:
        """Count a finished attempt; True when its episode is to be committed."""
        report.attempts += 1
        self.history["attempts"] += 1
        report.env_steps += result.steps
        if result.key is not None and result.key in self.seen_keys:
            # Two single-env workers drew the same episode: keep the first only.
            report.duplicates += 1
            self.history["duplicates"] += 1
            self.failed.append(result.seed)
            return False
        if result.key is not None:
            self.seen_keys.add(result.key)
        if result.actor == "policy":
            report.driven += 1
            report.driven_successes += int(result.reached_success)
            self.history["driven"] += 1
            self.history["driven_successes"] += int(result.reached_success)
        keep = result.success and report.accepted < wanted
        if keep:
            report.accepted += 1
        elif not result.success:
            report.failures += 1
            self.history["failures"] += 1
            self.failed.append(result.seed)
            if result.key is not None:
                self.failed_keys.append(list(result.key))
        return keep

    def snapshot(self) -> dict[str, Any]:
        """The `collection` attribute's record as of now (a copy: the commit thread writes it)."""
        return {
            **self.record,
            "failed_seeds": list(self.failed),
            "failed_episodes": list(self.failed_keys),
            **self.history,
        }


def collect(
    spec: RolloutSpec,
    out: str | Path,
    *,
    episodes: int,
    workers: int | None = None,
    num_envs: int | None = None,
    seed_start: int = 0,
    shard: int = 0,
    num_shards: int = 1,
    max_attempts: int | None = None,
    allow_uneven_scenes: bool = False,
    progress: bool = True,
    ray: Any = None,
    progress_position: int | None = None,
    stop: Any = None,
) -> CollectReport:
    """Collect until `out` holds `episodes` successful episodes of `spec.task`.

    `workers` / `num_envs` are laid out by `runtime.plan_env_batching` (GPU sim: one batch in
    this process; CPU sim: one env per spawned worker). MS-HAB batches default to a multiple
    of the task plan's scene count and refuse an uneven one unless `allow_uneven_scenes`.
    `ray` (a `cluster.RayOptions`) runs the envs in Ray actors instead (`cluster.plan_ray_batching`):
    same seeds, same episodes, written here. Resumes an existing store. `progress_position`:
    the progress bar's line (one per task when a pool runs concurrently); `stop` (a
    threading.Event): once set, no new attempt starts and the episodes in flight are committed."""
    from tqdm import tqdm

    from geohat_data.store.writer import EpisodeWriter

    if not 0 <= shard < num_shards:
        raise ValueError(f"--shard {shard} must be in 0..{num_shards - 1}")
    report = CollectReport(path=str(out), wanted=episodes)
    if ray is not None:
        from geohat_data.cluster import plan_ray_batching

        batch, ray = plan_ray_batching(spec, workers, num_envs, ray)
        report.layout = batch.describe()
    else:
        batch = _batch_for(spec, workers, num_envs, allow_uneven_scenes, report)
    camera_sizes = {name: {"height": 128, "width": 128} for name in spec.cameras.values()}
    record = {
        "task": spec.task,
        "env_id": spec.env_id,
        "expert": spec.expert,
        "seed_start": seed_start,
        "shard": shard,
        "num_shards": num_shards,
        "max_steps": spec.max_steps,
        "action_noise": spec.action_noise,
        "driver": spec.driver,
    }
    if spec.driver is not None and spec.action_noise:
        raise ValueError("DAgger (--dagger-policy) and DART (--action-noise) do not combine")
    t_start = time.perf_counter()
    with EpisodeWriter(
        out,
        embodiment=spec_embodiment(spec),
        cameras=camera_sizes,
        task=spec.task,
        source="sim",
        camera_poses=True,  # every camera's pose in the base frame, from the simulator
    ) as writer:
        prior = writer.attrs.get("collection")
        _Ledger.check_matches(prior, record, out)
        ledger = _Ledger(record, prior, writer.episode_meta())
        seeds = _seed_iter(seed_start, shard, num_shards, ledger.done_seeds)
        report.committed = report.accepted = writer.num_episodes
        bar = tqdm(
            total=episodes,
            initial=min(report.committed, episodes),
            desc=spec.task,
            unit="ep",
            disable=not progress,
            dynamic_ncols=True,
            position=progress_position,
            leave=True,
        )

        def account(result: RolloutResult) -> None:
            """Bookkeeping in the rollout thread, so seed scheduling sees it at once; the
            episode itself is written by the commit thread."""
            keep = ledger.account(result, report, episodes)
            committer.put((result if keep else None, ledger.snapshot()))

        def commit(job: tuple[RolloutResult | None, dict[str, Any]]) -> None:
            result, snapshot = job
            if result is not None:
                result.episode.meta.update(
                    {
                        "source": "sim",
                        "task": spec.task,
                        "env_id": spec.env_id,
                        "env_kwargs": spec.env_kwargs,
                        "expert": report.expert,
                        "shard": shard,
                        "num_shards": num_shards,
                    }
                )
                writer.append(result.episode)
                report.committed += 1
                report.added += 1
                ledger.count_scene(result.scene)
                bar.update(1)
            scenes = {"episodes_per_scene": dict(ledger.per_scene)} if ledger.per_scene else {}
            writer.set_attr(
                "collection",
                {
                    **snapshot,
                    "expert_description": report.expert,
                    "layout": report.layout,
                    **scenes,
                },
            )
            attempts = snapshot["attempts"] - ledger.start["attempts"]
            failures = snapshot["failures"] - ledger.start["failures"]
            nodes = {"actors": _format_hosts(report.workers_alive)} if report.workers_alive else {}
            bar.set_postfix(
                attempts=attempts,
                success=f"{100 * (attempts - failures) / max(attempts, 1):.0f}%",
                steps_s=f"{report.env_steps / max(time.perf_counter() - t_start, 1e-9):.1f}",
                **nodes,
            )

        def want_more() -> bool:
            if stop is not None and stop.is_set():
                return False
            return report.accepted < episodes and (
                max_attempts is None or report.attempts < max_attempts
            )

        exclude = [list(k) for k in ledger.seen_keys]
        # Compression and the zarr writes of one episode overlap the rollouts of the next.
        committer = _CommitThread(commit)
        try:
            if report.committed >= episodes:
                pass
            elif batch.in_process and ray is None:
                report.expert = _collect_in_process(
                    spec, batch.num_envs, seeds, account, want_more, report, exclude
                )
            else:
                report.expert = _collect_with_workers(
                    spec, batch, seeds, account, want_more, report, exclude, ray
                )
        finally:
            # Finished episodes are committed even on Ctrl-C; only a kill loses them (they were
            # never committed, so a rerun simply rolls those seeds out again).
            try:
                committer.close()
            finally:
                bar.close()
            report.wall_s = time.perf_counter() - t_start
            report.episodes_per_scene = dict(ledger.per_scene)
            if committer.blocked_s > 0.1 * report.wall_s:
                report.warnings.append(
                    f"writing was the bottleneck: the rollouts waited {committer.blocked_s:.0f} s "
                    f"({100 * committer.blocked_s / report.wall_s:.0f} % of the run) for "
                    "episodes to be committed here; with more workers, split the seeds into "
                    "shards (--shard i --num-shards n, one command per machine) and train on the "
                    "shard stores together or merge them"
                )
    return report


def _batch_for(
    spec: RolloutSpec,
    workers: int | None,
    num_envs: int | None,
    allow_uneven_scenes: bool,
    report: CollectReport,
) -> Any:
    """The run's BatchPlan; MS-HAB batches fitted to the task plan's scenes."""
    batch = plan_env_batching(spec, None, workers, num_envs)
    if spec.episode_planner and batch.in_process and batch.num_envs > 1:
        from geohat_data.sim.mshab_env import fit_batch_to_scenes

        n, warning = fit_batch_to_scenes(
            spec, batch.num_envs, requested=num_envs is not None, allow_uneven=allow_uneven_scenes
        )
        batch = type(batch)(batch.backend, 0, n)
        if warning:
            report.warnings.append(warning)
    report.layout = batch.describe()
    return batch


def _collect_in_process(
    spec: RolloutSpec,
    num_envs: int,
    seeds: Iterator[int],
    handle: Callable[[RolloutResult], None],
    want_more: Callable[[], bool],
    report: CollectReport,
    exclude: list[Any],
) -> dict[str, Any]:
    """One (batched) env in this process; a freed env slot takes the next seed at once."""
    session = CollectSession(spec, exclude, num_envs)
    report.expert = session.ready()
    in_flight = 0

    def next_seed() -> int | None:
        nonlocal in_flight
        # Keep at most as many attempts in flight as could still be needed.
        if not want_more() or in_flight >= max(1, report.wanted - report.accepted):
            return None
        in_flight += 1
        return next(seeds)

    def on_result(result: RolloutResult) -> None:
        nonlocal in_flight
        in_flight -= 1
        if result.episode is not None:
            result.episode.meta["control_freq_hz"] = session.control_hz
        handle(result)

    try:
        run_rollouts(
            session.env, session.expert, spec, next_seed, on_result, session.planner,
            session.driver,
        )  # fmt: skip
    finally:
        session.close()
    return report.expert


def _collect_with_workers(
    spec: RolloutSpec,
    batch: Any,
    seeds: Iterator[int],
    handle: Callable[[RolloutResult], None],
    want_more: Callable[[], bool],
    report: CollectReport,
    exclude: list[Any],
    ray: Any = None,
) -> dict[str, Any]:
    """Worker sessions (local processes, or Ray actors with `ray`), a seed per job, or a block
    of `batch.num_envs` seeds for a batched actor."""
    in_flight = 0

    def next_job() -> int | list[int] | None:
        nonlocal in_flight
        block: list[int] = []
        # At most as many attempts in flight as could still be needed.
        while (
            len(block) < batch.num_envs
            and want_more()
            and in_flight < report.wanted - report.accepted
        ):
            in_flight += 1
            block.append(next(seeds))
        if not block:
            return None
        return block[0] if batch.num_envs == 1 else block

    for kind, payload in run_worker_pool(
        CollectSession,
        (spec, exclude, batch.num_envs),
        batch.workers,
        next_job,
        "collection",
        ray=ray,
    ):
        if kind == "ready":
            report.expert = payload
        elif kind == "result":
            in_flight -= 1
            handle(payload)
        elif kind == "workers":
            report.workers_alive = payload
        elif kind == "lost":
            report.warnings.append(
                "a worker died while starting; another was started"
                if payload["job"] is None
                else f"a worker died; its job {payload['job']} ran again elsewhere"
            )
    return report.expert


def _format_hosts(alive: dict[str, int]) -> str:
    """{host: actors} as "host1:2,host2:1" for the progress bar."""
    return ",".join(f"{host}:{n}" for host, n in sorted(alive.items()))


def collect_pool_on_ray(
    jobs: list[CollectJob],
    ray: Any,
    *,
    episodes: int | None = None,
    workers: int | None = None,
    num_envs: int | None = None,
    progress: bool = True,
    **collect_kwargs: Any,
) -> list[CollectReport | BaseException]:
    """The tasks of a pool at once on Ray, one store each: the cluster's actor slots are split
    among the tasks (`workers` per task when given), each task's progress on its own line of one
    display. Returns each task's report, or the exception that stopped it (the other tasks go
    on). Ctrl-C: no new attempts start, the episodes in flight are committed, then
    KeyboardInterrupt is raised."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from geohat_data.cluster import plan_ray_batching

    slots, _ = plan_ray_batching(jobs[0].spec, None, num_envs, ray)
    share = workers or max(1, slots.workers // len(jobs))
    stop = threading.Event()

    def run(index: int) -> CollectReport | BaseException:
        job = jobs[index]
        try:
            return collect(
                job.spec,
                job.out,
                episodes=episodes or job.task.trajectories,
                workers=share,
                num_envs=num_envs,
                seed_start=job.task.seed,
                progress=progress,
                progress_position=index,
                stop=stop,
                ray=ray,
                **collect_kwargs,
            )
        except Exception as exc:  # noqa: BLE001 - reported per task, the others go on
            return exc

    # More tasks than room: the extra tasks start as earlier ones finish.
    pool = ThreadPoolExecutor(max_workers=max(1, min(len(jobs), slots.workers // share or 1)))
    futures = [pool.submit(run, i) for i in range(len(jobs))]
    try:
        return [f.result() for f in futures]
    except KeyboardInterrupt:
        stop.set()
        for f in futures:
            f.cancel()
        pool.shutdown(wait=True)
        raise
    finally:
        pool.shutdown(wait=True)


# ------------------------------------------------------------------------- planning a run
@dataclass
class CollectJob:
    """One store of a collection run: the task (with the run's split / expert applied), what the
    workers run, and where it is written."""

    task: Any
    spec: RolloutSpec
    out: Path


def plan_collection(
    task_name: str,
    *,
    out: str | Path | None = None,
    split: str | None = None,
    expert_type: str | None = None,
    expert_checkpoint: str | Path | None = None,
    sim_backend: str | None = None,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    workers: int | None = None,
    num_envs: int | None = None,
    check_requirements: bool = True,
    action_noise: dict[str, float] | None = None,
    driver: dict[str, Any] | None = None,
) -> list[CollectJob]:
    """The stores a `collect` of a task or pool writes (one per task; default
    data/<task>.zarr, a pool's into the folder `out`), each checked before anything is made:
    MS-HAB requirements (MSHABRequirementsError, unless `check_requirements` is False, as for
    `--check`, which reports them itself) and the env batching (ValueError). `action_noise`
    (`parse_action_noise`) and `driver` (`driver.parse_driver`, DAgger) go into every spec.
    ConfigError for an unknown task or a bad --split / --expert-type."""
    from geohat_data.sim.tasks import load_catalog

    tasks = [
        with_run_expert(t.with_split(split), expert_type, expert_checkpoint)
        for t in load_catalog().expand(task_name)
    ]
    pooled = len(tasks) > 1
    jobs = []
    for task in tasks:
        if out is None:
            target = Path("data") / f"{task.name}.zarr"
        else:
            target = Path(out) / f"{task.name}.zarr" if pooled else Path(out)
        spec = rollout_spec_for_task(
            task,
            asset_dir=asset_dir,
            checkpoint_root=checkpoint_root,
            expert_checkpoint=expert_checkpoint,
            sim_backend=sim_backend,
        )
        if action_noise is not None:
            spec = replace(spec, action_noise=dict(action_noise))
        if driver is not None:
            spec = replace(spec, driver=dict(driver))
        jobs.append(CollectJob(task, spec, target))
    if check_requirements:
        for job in jobs:
            if job.task.kind == "mshab":
                from geohat_data.sim.mshab_env import require_mshab

                require_mshab(
                    job.task,
                    asset_dir=asset_dir,
                    checkpoint_root=checkpoint_root,
                    sim_backend=sim_backend,
                    expert_checkpoint=expert_checkpoint,
                )
            plan_env_batching(job.spec, None, workers, num_envs)
    return jobs


def with_run_expert(
    task: Any, expert_type: str | None, expert_checkpoint: str | Path | None
) -> Any:
    """`task` with a run's --expert-type (its checkpoint: `expert_checkpoint`) in place of the
    declared expert. ValueError when the type comes without a checkpoint."""
    if expert_type is None:
        return task
    if expert_checkpoint is None:
        raise ValueError("--expert-type names the type of --expert-checkpoint: pass both")
    expert: dict[str, Any] = {"type": expert_type, "checkpoint": str(expert_checkpoint)}
    if expert_type.startswith("mshab_"):
        from geohat_data.sim.mshab_env import checkpoint_files

        expert["config"] = str(checkpoint_files(expert_checkpoint)[1])
    return task.replace(expert=expert)
