"""Expert rollouts -> committed successful Episodes: vectorized, truncated at the first success,
resumable, shardable.

One rollout loop (`run_rollouts`) drives a batch of envs with a buffer per env and partial
resets, so no env idles while others finish. On a GPU it runs once over a ManiSkill GPU-sim
batch; on CPU, `collect` runs it in parallel single-env worker processes (one per core, spawned,
`LP_NUM_THREADS=1`) and writes what they return through the one EpisodeWriter.

Seeds: attempt k of shard s uses seed `seed_start + s + k * num_shards`, so shards are disjoint.
Every committed episode records its seed, and every failed attempt is recorded in the store's
`collection` attribute, so a rerun after a crash, Ctrl-C or kill continues with the seeds not yet
tried and never repeats one.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.embodiment import Embodiment
from geohat_data.sources.sim.observe import FrameRecorder

# Dimensions of the privileged extras MS-HAB (and the built-in scenes) put in obs["extra"].
EXTRA_DIMS = {"obj_pose_wrt_base": 7, "goal_pos_wrt_base": 3, "is_grasped": 1}


@dataclass(frozen=True)
class RolloutSpec:
    """Everything a worker needs to roll out one task (picklable)."""

    task: str
    env_id: str
    env_kwargs: dict[str, Any]
    expert: dict[str, Any]
    cameras: dict[str, str] = field(
        default_factory=lambda: {"fetch_head": "head", "fetch_hand": "wrist"}
    )
    state_terms: tuple[str, ...] = ("qpos", "qvel", "tcp_pose_wrt_base")
    privileged_extras: tuple[str, ...] = ()
    max_steps: int = 200
    # Built-in scenes stop at the first success; MS-HAB runs whole episodes so that its event
    # label filter can judge them, and truncates afterwards.
    stop_at_success: bool = True
    zero_head_actions: bool = False
    head_action_dims: tuple[int, ...] = (8, 9)
    embodiment: str = "fetch_mshab"
    setup_modules: tuple[str, ...] = ("geohat_data.sources.sim.envs",)
    # "module:function(spec, num_envs) -> env"; MS-HAB tasks use mshab_env.make_collect_env.
    env_factory: str = "geohat_data.sources.sim.collector:make_gym_env"
    env_factory_args: dict[str, Any] = field(default_factory=dict)
    episode_filter: dict[str, Any] = field(default_factory=lambda: {"type": "success"})


@dataclass
class RolloutResult:
    """One finished attempt."""

    seed: int
    success: bool
    steps: int
    success_step: int | None
    episode: Any = None  # Episode when kept
    reason: str = ""


def make_gym_env(spec: RolloutSpec, num_envs: int = 1) -> Any:
    """gym.make the task's env (importing the modules that register it first)."""
    import importlib

    import gymnasium as gym

    for module in spec.setup_modules:
        importlib.import_module(module)
    kwargs = dict(spec.env_kwargs)
    if num_envs > 1:
        kwargs["num_envs"] = num_envs
    return gym.make(spec.env_id, **kwargs)


def make_env(spec: RolloutSpec, num_envs: int = 1) -> Any:
    """The task's env, built by the factory its spec names."""
    import importlib

    module, _, func = spec.env_factory.partition(":")
    return getattr(importlib.import_module(module), func)(spec, num_envs)


def rollout_spec_for_task(
    task: Any,
    *,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    expert_checkpoint: str | Path | None = None,
    sim_backend: str | None = None,
) -> RolloutSpec:
    """Turn a declared task (`tasks.TaskSpec`) into what the workers run."""
    from geohat_data.sources.sim.tasks import resolve_paths

    expert = dict(task.expert)
    kwargs = dict(task.env_kwargs)
    if sim_backend:
        kwargs["sim_backend"] = sim_backend
    factory, factory_args = "geohat_data.sources.sim.collector:make_gym_env", {}
    if expert_checkpoint is not None:
        expert["checkpoint_path"] = str(expert_checkpoint)
    elif "checkpoint" in expert:
        paths = resolve_paths(task, asset_dir=asset_dir, checkpoint_root=checkpoint_root)
        expert["checkpoint_path"] = str(paths.checkpoint)
    if task.kind == "mshab":
        factory = "geohat_data.sources.sim.mshab_env:make_collect_env"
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
        # MS-HAB's label filter judges whole episodes; the cut at the first success comes after.
        stop_at_success=task.episode_filter["type"] != "mshab_label",
        zero_head_actions=task.zero_head_actions,
        embodiment=task.embodiment,
        setup_modules=(task.env_module,),
        env_factory=factory,
        env_factory_args=factory_args,
        episode_filter=dict(task.episode_filter),
    )


def spec_embodiment(spec: RolloutSpec) -> Embodiment:
    """The dataset embodiment: the base one, with names for the privileged extras appended."""
    base = Embodiment.load(spec.embodiment)
    names = list(base.state_names)
    for term in spec.privileged_extras:
        names.extend(f"{term}_{i}" for i in range(EXTRA_DIMS[term]))
    return base.with_state_names(names)


def _as_numpy_bool(x: Any, n: int) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.broadcast_to(np.asarray(x, dtype=bool).reshape(-1), (n,)).copy()


def _info_row(info: Any, i: int) -> Any:
    """Env i's entry of a batched info dict, as numpy."""
    if isinstance(info, dict):
        return {k: _info_row(v, i) for k, v in info.items()}
    if hasattr(info, "detach"):
        info = info.detach().cpu().numpy()
    arr = np.asarray(info)
    return arr[i] if arr.ndim and arr.shape[0] > i else arr


def _stack_rows(rows: list[Any]) -> Any:
    if rows and isinstance(rows[0], dict):
        return {k: _stack_rows([r[k] for r in rows]) for k in rows[0]}
    return np.stack(rows)


def _episode_judge(
    spec: RolloutSpec, env: Any
) -> Callable[[list[bool], list[Any]], tuple[bool, str]] | None:
    """MS-HAB's label filter as a function of one episode's success flags and infos."""
    if spec.episode_filter.get("type") != "mshab_label":
        return None
    from geohat_data.sources.sim.mshab_env import MSHABEventLabelFilter

    label_filter = MSHABEventLabelFilter(accept=tuple(spec.episode_filter["accept"]))

    def judge(success: list[bool], infos: list[Any]) -> tuple[bool, str]:
        # MS-HAB API (unverified): task_cfgs of the unwrapped subtask env.
        return label_filter(env.unwrapped.task_cfgs, np.array(success), _stack_rows(infos))

    return judge


def reset_envs(env: Any, seeds: list[int | None], env_ids: list[int] | None = None) -> Any:
    """Reset a (batched) env and return the observation: `env_ids` (all envs when None), one
    seed each. ManiSkill resets a batch subset through options["env_idx"]; a single env takes a
    plain seed. Envs without a seed (no more work) get seed 0 and are ignored by the caller."""
    import torch

    if int(getattr(env.unwrapped, "num_envs", 1)) == 1:
        obs, _ = env.reset(seed=seeds[0])
    elif env_ids is None:
        obs, _ = env.reset(seed=[s if s is not None else 0 for s in seeds])
    else:
        obs, _ = env.reset(seed=list(seeds), options={"env_idx": torch.tensor(env_ids)})
    return obs


def worker_messages(results: Any, procs: list[Any], what: str) -> Iterator[tuple[str, Any]]:
    """(kind, payload) of every message spawned workers put on `results` as (kind, pid,
    payload), until each has sent "exit"; a worker's "error" is raised here, and so is the
    silence of workers that all died without a word."""
    alive = len(procs)
    while alive:
        try:
            kind, pid, payload = results.get(timeout=5.0)
        except queue.Empty:
            if not any(p.is_alive() for p in procs):
                raise RuntimeError(f"all {what} workers died without reporting") from None
            continue
        if kind == "error":
            raise RuntimeError(f"{what} worker {pid} failed:\n{payload}")
        if kind == "exit":
            alive -= 1
        else:
            yield kind, payload


def stop_workers(procs: list[Any], timeout_s: float = 10.0) -> None:
    """Join the workers within `timeout_s` in all; terminate the ones still running."""
    deadline = time.time() + timeout_s
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.time()))
        if p.is_alive():
            p.terminate()


GPU_SIM_BACKENDS = ("gpu", "physx_cuda", "cuda")


def spec_sim_backend(spec: RolloutSpec) -> str:
    """The ManiSkill sim backend a spec asks for ('auto' when it names none)."""
    return str(
        spec.env_kwargs.get("sim_backend") or spec.env_factory_args.get("sim_backend") or "auto"
    )


def check_env_batching(backend: str, workers: int, num_envs: int | None) -> None:
    """Refuse a batch of envs in one process where ManiSkill cannot run one: its CPU sim holds
    one env per process, so batching needs the GPU sim and workers == 0. 'auto' counts as the
    GPU sim only when CUDA is there."""
    if num_envs is None or num_envs <= 1:
        return
    gpu = backend in GPU_SIM_BACKENDS
    if backend == "auto":
        import torch

        gpu = torch.cuda.is_available()
    if not gpu or workers > 0:
        raise ValueError(
            f"num_envs={num_envs} (--num-envs) batches envs in one process, which needs the GPU "
            "sim (--sim-backend gpu) and workers=0 (--workers 0); ManiSkill's CPU sim holds one "
            f"env per process (sim backend here: {backend!r}, workers={workers}): use "
            "workers=N (--workers N) instead"
        )


def limit_worker_threads() -> None:
    """One thread per worker process (torch, OpenMP, lavapipe): the workers fill the cores."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def run_rollouts(
    env: Any,
    expert: Any,
    spec: RolloutSpec,
    next_seed: Callable[[], int | None],
    emit: Callable[[RolloutResult], None],
) -> int:
    """Roll out episodes on every env of a (batched) env until `next_seed` returns None and all
    running episodes are done. Returns the number of env steps taken."""
    import torch

    num_envs = int(getattr(env.unwrapped, "num_envs", 1))
    recorder = FrameRecorder(
        num_envs, spec.cameras, list(spec.state_terms), list(spec.privileged_extras)
    )
    seeds: list[int | None] = [next_seed() for _ in range(num_envs)]
    active = [i for i in range(num_envs) if seeds[i] is not None]
    if not active:
        return 0
    obs = reset_envs(env, seeds)
    expert.reset(env, obs, np.array(active))
    recorder.observe(obs, active)
    steps = np.zeros(num_envs, dtype=np.int64)
    clipped_count = np.zeros(num_envs, dtype=np.int64)
    total_steps = 0
    head = list(spec.head_action_dims)
    judge = _episode_judge(spec, env)
    infos: list[list[Any]] = [[] for _ in range(num_envs)]
    while active:
        raw = np.asarray(expert.act(env, obs), dtype=np.float32).reshape(num_envs, -1)
        executed = np.clip(raw, -1.0, 1.0)
        if spec.zero_head_actions:
            executed[:, head] = 0.0
        clipped_count += np.sum(executed != raw, axis=1)
        obs, _, _, _, info = env.step(torch.from_numpy(executed) if num_envs > 1 else executed[0])
        success = _as_numpy_bool(info["success"], num_envs)
        recorder.act(executed, success, active)
        if judge is not None:
            for i in active:
                infos[i].append(_info_row(info, i))
        steps[active] += 1
        total_steps += len(active)
        done = []
        for i in active:
            k = recorder.first_success(i)
            if (k is not None and spec.stop_at_success) or steps[i] >= spec.max_steps:
                keep, reason = (
                    k is not None,
                    "" if k is not None else f"no success within {spec.max_steps} steps",
                )
                meta = {
                    "seed": int(seeds[i]),
                    "attempt_steps": int(steps[i]),
                    "success_step": k,
                    "truncated_at_success": k is not None,
                    "actions_clipped": int(clipped_count[i]),
                }
                if judge is not None:
                    accepted, label = judge(recorder.buffers[i].success, infos[i])
                    meta["mshab_label"] = label
                    keep = keep and accepted
                    reason = reason or ("" if accepted else f"MS-HAB label '{label}' not accepted")
                    infos[i] = []
                episode = recorder.finish(i, k, meta) if keep else None
                emit(RolloutResult(int(seeds[i]), keep, int(steps[i]), k, episode, reason))
                done.append(i)
        still = [i for i in active if i not in done]
        recorder.observe(obs, still) if still else None
        if done:
            recorder.clear(done)
            fresh = []
            for i in done:
                seeds[i] = next_seed()
                if seeds[i] is not None:
                    fresh.append(i)
                steps[i] = 0
                clipped_count[i] = 0
            if fresh:
                obs = reset_envs(env, [seeds[i] for i in fresh], fresh)
                expert.reset(env, obs, np.array(fresh))
                recorder.observe(obs, fresh)
            active = still + fresh
    return total_steps


# ------------------------------------------------------------------------ worker processes
def _worker_main(spec: RolloutSpec, tasks: Any, results: Any) -> None:
    try:
        limit_worker_threads()
        from geohat_data.sources.sim.experts import make_expert

        env = make_env(spec)
        expert = make_expert(spec.expert)
        results.put(("ready", os.getpid(), expert.describe()))
        control_hz = getattr(env.unwrapped, "control_freq", None)

        def next_seed() -> int | None:
            return tasks.get()

        def emit(result: RolloutResult) -> None:
            if result.episode is not None:
                result.episode.meta["control_freq_hz"] = control_hz
            results.put(("result", os.getpid(), result))

        run_rollouts(env, expert, spec, next_seed, emit)
        env.close()
        results.put(("exit", os.getpid(), None))
    except BaseException:  # report everything, even KeyboardInterrupt, then die
        results.put(("error", os.getpid(), traceback.format_exc()))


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
    expert: dict[str, Any] = field(default_factory=dict)

    @property
    def success_rate(self) -> float | None:
        return (self.attempts - self.failures) / self.attempts if self.attempts else None

    def summary(self) -> str:
        rate = f"{100 * self.success_rate:.1f} %" if self.success_rate is not None else "-"
        sps = self.env_steps / self.wall_s if self.wall_s else 0.0
        return (
            f"{self.path}: {self.committed}/{self.wanted} episodes ({self.added} new); "
            f"this run {self.attempts} attempts, expert success rate {rate}, "
            f"{self.env_steps} env steps at {sps:.1f} steps/s"
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "success_rate": self.success_rate}


class _CommitThread:
    """Runs `commit(job)` for each `put(job)` in order on one background thread. An error there
    is raised in the caller at the next `put` or at `close`, which waits for every job."""

    def __init__(self, commit: Callable[[Any], None]) -> None:
        import threading

        self._commit = commit
        self._jobs: queue.Queue[Any] = queue.Queue()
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
        self._jobs.put(job)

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


def collect(
    spec: RolloutSpec,
    out: str | Path,
    *,
    episodes: int,
    workers: int = 2,
    num_envs: int = 1,
    seed_start: int = 0,
    shard: int = 0,
    num_shards: int = 1,
    max_attempts: int | None = None,
    progress: bool = True,
) -> CollectReport:
    """Collect until `out` holds `episodes` successful episodes of `spec.task`.

    workers > 0: that many spawned single-env processes; workers == 0: in this process over a
    batch of `num_envs` envs (the GPU path). Resumes an existing store."""
    from tqdm import tqdm

    from geohat_data.store.writer import EpisodeWriter

    if not 0 <= shard < num_shards:
        raise ValueError(f"--shard {shard} must be in 0..{num_shards - 1}")
    check_env_batching(spec_sim_backend(spec), workers, num_envs)
    embodiment = spec_embodiment(spec)
    camera_sizes = {name: {"height": 128, "width": 128} for name in spec.cameras.values()}
    record = {
        "task": spec.task,
        "env_id": spec.env_id,
        "expert": spec.expert,
        "seed_start": seed_start,
        "shard": shard,
        "num_shards": num_shards,
        "max_steps": spec.max_steps,
    }
    report = CollectReport(path=str(out), wanted=episodes)
    t_start = time.perf_counter()
    with EpisodeWriter(
        out, embodiment=embodiment, cameras=camera_sizes, task=spec.task, source="sim"
    ) as writer:
        prior = writer.attrs.get("collection")
        if prior:
            for key in ("seed_start", "shard", "num_shards", "env_id"):
                if prior.get(key) != record[key]:
                    raise CollectionMismatchError(
                        f"{out}: was collected with {key}={prior.get(key)!r}, this run asks for "
                        f"{record[key]!r}; rerun with the same value or write to a new store"
                    )
        failed: list[int] = list((prior or {}).get("failed_seeds", []))
        history = {
            "attempts": int((prior or {}).get("attempts", 0)),
            "failures": int((prior or {}).get("failures", 0)),
        }
        done = {int(m["seed"]) for m in writer.episode_meta() if "seed" in m} | set(failed)
        seeds = _seed_iter(seed_start, shard, num_shards, done)
        report.committed = writer.num_episodes
        bar = tqdm(
            total=episodes,
            initial=min(report.committed, episodes),
            desc=spec.task,
            unit="ep",
            disable=not progress,
            dynamic_ncols=True,
        )

        def account(result: RolloutResult) -> None:
            """Bookkeeping in the rollout thread, so seed scheduling sees it at once; the
            episode itself is written by the commit thread."""
            report.attempts += 1
            history["attempts"] += 1
            report.env_steps += result.steps
            keep = result.success and report.accepted < episodes
            if keep:
                report.accepted += 1
            elif not result.success:
                report.failures += 1
                history["failures"] += 1
                failed.append(result.seed)
            progress = {**record, "failed_seeds": list(failed), **history}
            committer.put((result if keep else None, progress))

        def commit(job: tuple[RolloutResult | None, dict[str, Any]]) -> None:
            result, progress = job
            if result is not None:
                ep = result.episode
                ep.meta.update(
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
                writer.append(ep)
                report.committed += 1
                report.added += 1
                bar.update(1)
            writer.set_attr("collection", {**progress, "expert_description": report.expert})
            elapsed = time.perf_counter() - t_start
            attempts = progress["attempts"] - history_start
            failures = progress["failures"] - failures_start
            bar.set_postfix(
                attempts=attempts,
                success=f"{100 * (attempts - failures) / max(attempts, 1):.0f}%",
                steps_s=f"{report.env_steps / max(elapsed, 1e-9):.1f}",
            )

        def want_more() -> bool:
            return report.accepted < episodes and (
                max_attempts is None or report.attempts < max_attempts
            )

        history_start, failures_start = history["attempts"], history["failures"]
        report.accepted = report.committed
        # Compression and the zarr writes of one episode overlap the rollouts of the next.
        committer = _CommitThread(commit)
        try:
            if report.committed >= episodes:
                pass
            elif workers <= 0:
                report.expert = _collect_in_process(
                    spec, num_envs, seeds, account, want_more, report
                )
            else:
                report.expert = _collect_with_workers(
                    spec, workers, seeds, account, want_more, report
                )
        finally:
            # Finished episodes are committed even on Ctrl-C; only a kill loses them (they were
            # never committed, so a rerun simply rolls those seeds out again).
            try:
                committer.close()
            finally:
                bar.close()
            report.wall_s = time.perf_counter() - t_start
    return report


def _collect_in_process(spec, num_envs, seeds, handle, want_more, report) -> dict[str, Any]:
    from geohat_data.sources.sim.experts import make_expert

    env = make_env(spec, num_envs)
    expert = make_expert(spec.expert)
    report.expert = expert.describe()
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
            result.episode.meta["control_freq_hz"] = getattr(env.unwrapped, "control_freq", None)
        handle(result)

    try:
        run_rollouts(env, expert, spec, next_seed, on_result)
    finally:
        env.close()
    return report.expert


def _collect_with_workers(spec, workers, seeds, handle, want_more, report) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    tasks: Any = ctx.Queue()
    results: Any = ctx.Queue()
    procs = [
        ctx.Process(target=_worker_main, args=(spec, tasks, results), daemon=True)
        for _ in range(workers)
    ]
    for p in procs:
        p.start()
    in_flight = 0
    expert_desc: dict[str, Any] = {}
    try:
        # Every result is answered with exactly one task (a seed, or None to stop that worker),
        # so a worker never waits for a task that will not come.
        needed = report.wanted - report.accepted
        for i in range(workers):
            if i < needed:
                tasks.put(next(seeds))
                in_flight += 1
            else:
                tasks.put(None)
        for kind, payload in worker_messages(results, procs, "collection"):
            if kind == "ready":
                expert_desc = payload
                report.expert = payload
            elif kind == "result":
                in_flight -= 1
                handle(payload)
                if want_more() and in_flight < report.wanted - report.accepted:
                    tasks.put(next(seeds))
                    in_flight += 1
                else:
                    tasks.put(None)
    finally:
        for _ in procs:
            tasks.put(None)
        stop_workers(procs)
    return expert_desc
