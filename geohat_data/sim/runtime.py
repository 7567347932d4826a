"""How a sim run is laid out on this machine: the sim backend, the usable CPUs, and whether envs
run batched in one process (the GPU sim) or one per spawned worker process (the CPU sim).

`collect` and `evaluate` both decide with `plan_env_batching`, so the same flags mean the same
layout in both.
"""

from __future__ import annotations

import inspect
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

# gym.make's own arguments: consumed by gymnasium, never passed to the env class.
GYM_MAKE_KWARGS = ("max_episode_steps", "disable_env_checker", "autoreset")
# ManiSkill's names of its GPU and CPU PhysX backends (mani_skill/envs/utils/system/backend.py).
GPU_SIM_BACKENDS = ("gpu", "cuda", "physx_cuda")
CPU_SIM_BACKENDS = ("cpu", "physx_cpu")


def _cuda_available() -> bool:
    import torch

    return bool(torch.cuda.is_available())


def resolve_backend(backend: str | None) -> str:
    """'gpu' or 'cpu' for a ManiSkill sim backend name; 'auto' (or None) is the GPU sim when a
    CUDA device is there, else the CPU sim. A device suffix ('cuda:1') is kept."""
    name = (backend or "auto").lower()
    if name == "auto":
        return "gpu" if _cuda_available() else "cpu"
    if name in CPU_SIM_BACKENDS:
        return "cpu"
    if name in GPU_SIM_BACKENDS:
        return "gpu"
    if name.split(":")[0] in GPU_SIM_BACKENDS:
        return name
    raise ValueError(
        f"unknown sim backend {backend!r} (known: auto, {', '.join(GPU_SIM_BACKENDS + CPU_SIM_BACKENDS)})"
    )


def is_gpu_backend(backend: str | None) -> bool:
    """Whether `backend` (any ManiSkill name, 'auto' included) runs the GPU sim here."""
    return resolve_backend(backend) != "cpu"


def env_count(table: Mapping[str, int], backend: str | None) -> int:
    """A task's parallel envs for a sim backend from its `num_envs` table ({"gpu": n, "cpu": m}).
    ValueError when the table has no entry for that sim."""
    key = "cpu" if resolve_backend(backend) == "cpu" else "gpu"
    if key not in table:
        raise ValueError(
            f"num_envs has no entry for the {key} sim (declared: {sorted(table)}): pass --num-envs"
        )
    return int(table[key])


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity (taskset, containers, SLURM), not the
    machine's core count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class BatchPlan:
    """Where the envs of a run live: `workers` spawned processes with one env each, or
    (`workers == 0`) one batch of `num_envs` envs in this process."""

    backend: str
    workers: int
    num_envs: int
    # "local" (spawned processes) or "ray" (Ray actors, `cluster.plan_ray_batching`).
    where: str = "local"

    @property
    def in_process(self) -> bool:
        return self.workers == 0

    def describe(self) -> str:
        if self.where == "ray":
            return (
                f"{self.workers} Ray actor(s) with {self.num_envs} env(s) each ({self.backend} sim)"
            )
        if self.in_process:
            return f"{self.num_envs} env(s) batched in this process ({self.backend} sim)"
        return f"{self.workers} worker process(es), one env each ({self.backend} sim)"


def plan_env_batching(
    task: Any, backend: str | None, workers: int | None, num_envs: int | None
) -> BatchPlan:
    """The one rule for `collect` and `evaluate` (Python callers and the CLI alike):

    - GPU sim: one in-process batch (workers 0) of `num_envs` envs, default the task's
      `num_envs.gpu`; ManiSkill advises one GPU-sim process per GPU, so workers > 0 with a batch
      is refused.
    - CPU sim: one env per process. `num_envs` > 1 is refused (ManiSkill's CPU sim holds one
      env per process); workers default to the task's `num_envs.cpu`, at most the usable CPUs;
      workers 0 runs the one env in this process.
    - `num_envs` > 1 without `workers` means the batch: workers 0.

    Raises ValueError naming the flags at fault."""
    resolved = resolve_backend(backend or getattr(task, "sim_backend", None))
    gpu = resolved != "cpu"
    if num_envs is not None and num_envs < 1:
        raise ValueError(f"num_envs={num_envs} (--num-envs) must be >= 1")
    if workers is not None and workers < 0:
        raise ValueError(f"workers={workers} (--workers) must be >= 0")
    batched = num_envs is not None and num_envs > 1
    if batched and (not gpu or (workers or 0) > 0):
        raise ValueError(
            f"num_envs={num_envs} (--num-envs) batches envs in one process, which needs the GPU "
            "sim (--sim-backend gpu) and workers=0 (--workers 0); ManiSkill's CPU sim holds one "
            f"env per process (sim backend here: {resolved!r}, workers={workers}): use "
            "workers=N (--workers N) instead"
        )
    if gpu:
        if workers:
            return BatchPlan(resolved, int(workers), 1)
        n = int(num_envs) if num_envs is not None else int(task.num_envs("gpu"))
        return BatchPlan(resolved, 0, n)
    if workers is None:
        workers = min(int(task.num_envs("cpu")), usable_cpus())
    return BatchPlan(resolved, int(workers), 1)


# ------------------------------------------------------------------------------ envs
def with_render_backend(kwargs: dict[str, Any]) -> dict[str, Any]:
    """`kwargs` with the render device for this machine unless they name one: ManiSkill's
    default ("gpu", i.e. sapien_cuda) warns and falls back to the CPU on a machine without
    CUDA, so such a machine asks for the CPU renderer directly."""
    if "render_backend" in kwargs:
        return kwargs
    import torch

    return {**kwargs, "render_backend": "gpu" if torch.cuda.is_available() else "cpu"}


def make_gym_env(spec: Any, num_envs: int = 1) -> Any:
    """gym.make the spec's env (importing the modules that register it first)."""
    import importlib

    import gymnasium as gym

    for module in spec.setup_modules:
        importlib.import_module(module)
    kwargs = dict(spec.env_kwargs)
    if num_envs > 1:
        kwargs["num_envs"] = num_envs
    return gym.make(spec.env_id, **with_render_backend(kwargs))


def make_env(spec: Any, num_envs: int = 1) -> Any:
    """The spec's env, built by the factory it names (`"module:function(spec, num_envs)"`)."""
    import importlib

    module, _, func = spec.env_factory.partition(":")
    return getattr(importlib.import_module(module), func)(spec, num_envs)


def num_envs_of(env: Any) -> int:
    """How many envs a (batched) ManiSkill env holds."""
    return int(getattr(env.unwrapped, "num_envs", 1))


def reset_envs(
    env: Any,
    seeds: list[int | None],
    env_ids: list[int] | None = None,
    options: dict[str, Any] | None = None,
) -> Any:
    """Reset a (batched) env and return the observation: `env_ids` (all envs when None), one
    seed each, plus `options`. ManiSkill resets a batch subset through options["env_idx"]; a
    single env takes a plain seed. Envs without a seed (no more work) get seed 0 and are ignored
    by the caller."""
    import torch

    options = dict(options or {})
    if num_envs_of(env) == 1:
        obs, _ = env.reset(seed=seeds[0], options=options or None)
    elif env_ids is None:
        obs, _ = env.reset(seed=[s if s is not None else 0 for s in seeds], options=options or None)
    else:
        options["env_idx"] = torch.tensor(env_ids)
        obs, _ = env.reset(seed=[s if s is not None else 0 for s in seeds], options=options)
    return obs


def batch_flags(x: Any, n: int) -> Any:
    """(n,) numpy bool from a per-env flag (torch tensor on any device, array or scalar)."""
    import numpy as np

    from geohat_data.arrays import to_numpy

    return np.broadcast_to(to_numpy(x, dtype=bool).reshape(-1), (n,)).copy()


# ------------------------------------------------------------------- worker processes
def limit_worker_threads() -> None:
    """One thread per worker process (torch, OpenMP, lavapipe): the workers fill the cores."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def worker_messages(results: Any, procs: list[Any], what: str) -> Any:
    """(kind, payload) of every message spawned workers put on `results` as (kind, pid,
    payload), until each has sent "exit"; a worker's "error" is raised here, and so is the
    silence of workers that all died without a word."""
    import queue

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


def session_worker(session_cls: Any, args: tuple[Any, ...], jobs: Any, results: Any) -> None:
    """A spawned worker process: one `session_cls(*args)` kept for the whole run, one
    `session.run(job)` per job until the job None. Reports ("ready", pid, session.ready()),
    ("done", pid, [the job's messages]) per job, then ("exit", pid, None); or ("error", pid,
    traceback) on any failure, even KeyboardInterrupt, and dies."""
    import traceback

    try:
        limit_worker_threads()
        session = session_cls(*args)
        results.put(("ready", os.getpid(), session.ready()))
        while (job := jobs.get()) is not None:
            results.put(("done", os.getpid(), session.run(job)))
        session.close()
        results.put(("exit", os.getpid(), None))
    except BaseException:  # noqa: BLE001 - reported to the driver, which raises it
        results.put(("error", os.getpid(), traceback.format_exc()))


def run_worker_pool(
    session_cls: Any,
    args: tuple[Any, ...],
    workers: int,
    next_job: Any,
    what: str,
    ray: Any = None,
) -> Any:
    """The worker pool of `collect` and `evaluate`: `workers` workers each keep one
    `session_cls(*args)` (an env and what drives it) alive and run jobs on it
    (`session.run(job)` returns the job's (kind, payload) messages). Every worker gets a job
    when it starts and another each time it finishes one (`next_job()`; None: no more work for
    it now), so work goes only to idle workers. Yields ("ready", session.ready()) per worker
    and every message of every finished job; a worker's error is raised here.

    Local (default): spawned processes on this machine, stopped on the way out. `ray` (a
    `cluster.RayOptions`): Ray actors on a local Ray instance or a cluster (`cluster.py`), the
    jobs of a worker that dies run again on another."""
    if ray is not None:
        from geohat_data.cluster import run_actor_pool

        yield from run_actor_pool(session_cls, args, workers, next_job, what, ray)
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    jobs: Any = ctx.Queue()
    results: Any = ctx.Queue()
    procs = [
        ctx.Process(target=session_worker, args=(session_cls, args, jobs, results), daemon=True)
        for _ in range(workers)
    ]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            jobs.put(next_job())
        for kind, payload in worker_messages(results, procs, what):
            if kind == "done":
                yield from payload
                jobs.put(next_job())
            else:
                yield kind, payload
    finally:
        for _ in procs:
            jobs.put(None)
        stop_workers(procs)


def stop_workers(procs: list[Any], timeout_s: float = 10.0) -> None:
    """Join the workers within `timeout_s` in all; terminate the ones still running."""
    import time

    deadline = time.time() + timeout_s
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.time()))
        if p.is_alive():
            p.terminate()


# ------------------------------------------------------------------------ run checks
@dataclass(frozen=True)
class KwargsBinding:
    """Whether gym.make's keyword arguments reach an env class's `__init__` chain.

    `chain` lists the classes whose `__init__` the arguments pass through (ending at the first
    one without **kwargs); `unexpected` the keys none of them takes (gym.make would raise
    TypeError); `checked_against` says which code was read."""

    env_id: str
    chain: tuple[str, ...]
    unexpected: tuple[str, ...]
    checked_against: str

    @property
    def ok(self) -> bool:
        return not self.unexpected

    def describe(self) -> str:
        via = " -> ".join(self.chain)
        if self.ok:
            return f"every keyword argument is accepted by {via} ({self.checked_against})"
        keys = ", ".join(repr(k) for k in self.unexpected)
        return (
            f"gym.make({self.env_id!r}) would raise TypeError: unexpected keyword argument(s) "
            f"{keys}: no __init__ of {via} takes them ({self.checked_against})"
        )


def env_class(env_id: str) -> type:
    """The class ManiSkill registered for `env_id` (import its env module first)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        raise KeyError(f"env '{env_id}' is not registered (import its env module first)")
    return REGISTERED_ENVS[env_id].cls


def bind_env_kwargs(env_id: str, kwargs: Mapping[str, Any]) -> KwargsBinding:
    """Check, without building anything, that `gym.make(env_id, **kwargs)` passes every key to
    some `__init__` of the env class's chain: each `__init__` takes its named parameters and hands
    the rest on through **kwargs, up to the first one without **kwargs (ManiSkill's BaseEnv),
    which rejects what is left. gym.make's own arguments are not passed on."""
    cls = env_class(env_id)
    accepted: set[str] = set()
    chain: list[str] = []
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None or klass is object:
            continue
        chain.append(klass.__name__)
        params = inspect.signature(init).parameters.values()
        accepted |= {
            p.name
            for p in params
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name != "self"
        }
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    unexpected = sorted(set(kwargs) - accepted - set(GYM_MAKE_KWARGS))
    return KwargsBinding(env_id, tuple(chain), tuple(unexpected), _source_of(cls))


def _source_of(cls: type) -> str:
    """Where the env class and ManiSkill come from (for messages)."""
    import mani_skill

    module = sys.modules.get(cls.__module__)
    where = Path(getattr(module, "__file__", "?")).parent
    return f"{cls.__module__} in {where}, mani-skill {getattr(mani_skill, '__version__', '?')}"


@dataclass
class RunPlan:
    """What `collect --check` / `evaluate --check` find out before anything is built: the layout,
    the env kwargs and whether the env class takes them, scenes (MS-HAB), what is missing."""

    task: str
    kind: str
    env_id: str
    split: str | None
    sim_backend: str
    workers: int
    num_envs: int
    episodes: int
    output: str | None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    binding: str = ""
    binding_ok: bool | None = None
    task_plan: str | None = None
    scenes: dict[str, int] | None = None
    envs_per_scene: dict[str, int] | None = None
    episodes_per_scene: dict[str, float] | None = None
    warnings: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    # Unmet requirements (mshab_env.Missing: key, what, commands, note).
    missing: list[Any] = field(default_factory=list)
    # What a real run would still verify that this check cannot.
    unverified: str = ""

    @property
    def ok(self) -> bool:
        return not self.missing and not self.errors and self.binding_ok is not False

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "ok": self.ok}

    def format(self) -> str:
        """The plan as the CLI prints it."""
        split = f", split {self.split}" if self.split else ""
        lines = [
            f"plan for '{self.task}' ({self.kind}: {self.env_id}{split}, sim {self.sim_backend}):",
            f"  envs: {self.num_envs} per batch x {max(self.workers, 1)} process(es)"
            + (" (in this process)" if self.workers == 0 else " (one env each)"),
            f"  episodes wanted: {self.episodes}" + (f" -> {self.output}" if self.output else ""),
        ]
        if self.scenes is not None:
            lines.append(
                f"  scenes: {len(self.scenes)} in {self.task_plan} "
                f"({sum(self.scenes.values())} task plans)"
            )
            if self.envs_per_scene is not None and self.episodes_per_scene is not None:
                built = sum(1 for n in self.envs_per_scene.values() if n)
                counts = sorted({round(v, 1) for v in self.episodes_per_scene.values()})
                lines.append(
                    f"  scenes built: {built}/{len(self.scenes)}; episodes per scene "
                    f"(expected, before the expert's success rate): "
                    + ", ".join(f"{c:g}" for c in counts)
                )
        elif self.kind == "mshab":
            lines.append("  scenes: unknown (no task plan file to count them)")
        lines.append(f"  env kwargs: {json.dumps(self.env_kwargs, sort_keys=True, default=str)}")
        lines.append(f"  kwargs check: {self.binding}")
        lines += [f"  warning: {w}" for w in self.warnings]
        lines += [f"  error: {e}" for e in self.errors]
        if self.missing:
            lines.append(f"  missing ({len(self.missing)}):")
            for item in self.missing:
                lines.append(f"    - {item.what}")
                lines += [f"        $ {c}" for c in item.commands]
                if item.note:
                    lines.append(f"        ({item.note})")
        if self.ok:
            lines.append("ready" + (f" ({self.unverified})" if self.unverified else ""))
        else:
            lines.append("NOT ready: fix the items above, then run again")
        return "\n".join(lines)


def plan_builtin_run(
    task: Any,
    *,
    episodes: int,
    workers: int | None = None,
    num_envs: int | None = None,
    sim_backend: str | None = None,
    output: str | Path | None = None,
) -> RunPlan:
    """`--check` of a built-in task: the layout and the env kwargs bound against the env class
    (the scene itself needs no assets)."""
    import importlib

    backend = resolve_backend(sim_backend or task.sim_backend)
    plan = RunPlan(
        task=task.name,
        kind=task.kind,
        env_id=task.env_id,
        split=None,
        sim_backend=backend,
        workers=0,
        num_envs=int(num_envs or 1),
        episodes=int(episodes),
        output=str(output) if output is not None else None,
        unverified="nothing needs downloading; the run builds the scene offline",
    )
    try:
        batch = plan_env_batching(task, backend, workers, num_envs)
        plan.workers, plan.num_envs = batch.workers, batch.num_envs
    except ValueError as exc:
        plan.errors.append(str(exc))
    kwargs = {**task.env_kwargs, "sim_backend": backend}
    if plan.num_envs > 1:
        kwargs["num_envs"] = plan.num_envs
    plan.env_kwargs = kwargs
    importlib.import_module(task.env_module)
    binding = bind_env_kwargs(task.env_id, kwargs)
    plan.binding, plan.binding_ok = binding.describe(), binding.ok
    return plan


def plan_run(task: Any, *, need_expert: bool = True, **kwargs: Any) -> RunPlan:
    """The `--check` plan of `task` (kwargs as for `plan_builtin_run`; MS-HAB tasks also take
    asset_dir, checkpoint_root, expert_checkpoint, allow_uneven_scenes). `need_expert` is False
    for evaluate, which loads no expert."""
    if task.kind == "mshab":
        from geohat_data.sim.mshab_env import plan_mshab_run

        return plan_mshab_run(task, need_expert=need_expert, **kwargs)
    for key in ("asset_dir", "checkpoint_root", "expert_checkpoint", "allow_uneven_scenes"):
        kwargs.pop(key, None)
    return plan_builtin_run(task, **kwargs)
