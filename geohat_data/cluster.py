"""Ray, the cluster backend of the worker pools (`pip install geohat-data[ray]`).

`collect` and `evaluate` run sessions (an env and what drives it, `sim/runtime.run_worker_pool`)
in Ray actors instead of local processes; `convert` runs one Ray task per recording or block of
trajectories. `ray.init` connects to `--ray-address`, else `RAY_ADDRESS`, else a Ray instance
started on this machine, so one command serves one machine and a cluster. The driver keeps the
one EpisodeWriter: everything is written to the store on this machine, as in a local run.

Faults: a job whose actor died (its process, or its node) is handed to another actor and a
replacement actor is started, so its seeds run elsewhere; results are keyed by job, and a job is
reported once, when its actor returned it. Memory: at most one job in flight per actor, and the
driver drops each result's object reference as soon as it has the result.
"""

from __future__ import annotations

import os
import socket
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

INSTALL_HINT = "pip install 'geohat-data[ray]'  (or: pip install 'ray>=2.50,<3')"


class RayUnavailableError(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached."""


@dataclass(frozen=True)
class RayOptions:
    """Where and how a run uses Ray. `address`: a cluster ("ray://host:10001", "host:6379",
    "auto"); None means RAY_ADDRESS, else a Ray instance started here. `actor_resources`: what
    each actor reserves ({"num_cpus": 1} for the CPU sim, {"num_gpus": 1} for the GPU sim)."""

    address: str | None = None
    actor_resources: dict[str, float] = field(default_factory=lambda: {"num_cpus": 1})
    # Replacement actors started after deaths, at most, before the run gives up.
    max_replacements: int = 16


def require_ray() -> Any:
    """The `ray` module, or a RayUnavailableError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(
            f"--ray needs Ray, which is not installed: {INSTALL_HINT}"
        ) from None
    return ray


def init_ray(options: RayOptions) -> Any:
    """Connect to (or start) Ray once per process; returns the module."""
    ray = require_ray()
    if ray.is_initialized():
        return ray
    address = options.address or os.environ.get("RAY_ADDRESS") or None
    try:
        ray.init(
            address=address,
            ignore_reinit_error=True,
            log_to_driver=False,
            include_dashboard=False,
            logging_level="warning",
            # The workers import geohat_data from this checkout, as spawned processes do.
            runtime_env={"env_vars": _worker_env()},
        )
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = address or "a Ray instance on this machine"
        raise RayUnavailableError(f"cannot connect to {where}: {exc}") from exc
    return ray


def _worker_env() -> dict[str, str]:
    env = {"OMP_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
    for key in ("PYTHONPATH", "GEOHAT_MSHAB_SRC", "MS_ASSET_DIR", "GEOHAT_CACHE_DIR"):
        if os.environ.get(key):
            env[key] = os.environ[key]
    return env


def cluster_slots(options: RayOptions) -> int:
    """How many actors the cluster holds at once with `options.actor_resources` each."""
    ray = init_ray(options)
    have = ray.cluster_resources()
    slots = []
    for name, amount in options.actor_resources.items():
        key = {"num_cpus": "CPU", "num_gpus": "GPU"}.get(name, name)
        if amount > 0:
            slots.append(int(have.get(key, 0) // amount))
    return max(0, min(slots)) if slots else 0


def plan_ray_batching(
    task: Any, workers: int | None, num_envs: int | None, options: RayOptions
) -> tuple[Any, RayOptions]:
    """(runtime.BatchPlan, options with the actors' resources) of a sim run on Ray. CPU sim:
    one single-env actor per CPU of the cluster (`num_cpus=1`); GPU sim: one actor per GPU
    with the task's GPU batch in it (`num_gpus=1`; ManiSkill advises one GPU-sim process per
    GPU). `workers` caps the actors; the sim backend "auto" means the GPU sim when the cluster
    has a GPU."""
    from geohat_data.sim.runtime import BatchPlan, resolve_backend

    ray = init_ray(options)
    declared = (getattr(task, "sim_backend", None) or "auto").lower()
    gpus = int(ray.cluster_resources().get("GPU", 0))
    backend = ("gpu" if gpus else "cpu") if declared == "auto" else resolve_backend(declared)
    if backend == "cpu":
        if num_envs is not None and num_envs > 1:
            raise ValueError(
                f"num_envs={num_envs} (--num-envs) batches envs in one process, which needs the "
                f"GPU sim; on Ray the CPU sim runs one env per actor (one actor per CPU)"
            )
        opts = replace(options, actor_resources={"num_cpus": 1})
        n = cluster_slots(opts)
        return BatchPlan("cpu", min(workers, n) if workers else n, 1, "ray"), opts
    opts = replace(options, actor_resources={"num_gpus": 1, "num_cpus": 1})
    n = cluster_slots(opts)
    batch = int(num_envs) if num_envs else int(task.num_envs("gpu"))
    return BatchPlan(backend, min(workers, n) if workers else n, batch, "ray"), opts


class _SessionActor:
    """A Ray actor holding one worker session (see runtime.run_worker_pool)."""

    def __init__(self, session_cls: Any, args: tuple[Any, ...]) -> None:
        from geohat_data.sim.runtime import limit_worker_threads

        limit_worker_threads()
        self.session = session_cls(*args)

    def ready(self) -> tuple[str, Any]:
        return socket.gethostname() + f":{os.getpid()}", self.session.ready()

    def run(self, job: Any) -> list[tuple[str, Any]]:
        return self.session.run(job)

    def close(self) -> None:
        self.session.close()


# A result still held in a removed node's object store is lost with it: the job ran, but the
# driver never got (and so never committed) what it made, so it runs again like a dead actor's.
_DEATHS = (
    "RayActorError", "ActorDiedError", "ActorUnavailableError", "NodeDiedError",
    "ObjectReconstructionFailedError", "ObjectReconstructionFailedMaxAttemptsExceededError",
    "ObjectReconstructionFailedLineageEvictedError", "OwnerDiedError", "ObjectFetchTimedOutError",
)  # fmt: skip


def _is_death(exc: BaseException, ray: Any) -> bool:
    """True when a call failed because its actor or node died, or the node holding its result
    went away (not because the job raised)."""
    lost = tuple(getattr(ray.exceptions, name) for name in _DEATHS if hasattr(ray.exceptions, name))
    return isinstance(exc, lost) and not isinstance(exc, ray.exceptions.RayTaskError)


def run_actor_pool(
    session_cls: Any,
    args: tuple[Any, ...],
    workers: int | None,
    next_job: Callable[[], Any],
    what: str,
    options: RayOptions,
) -> Iterator[tuple[str, Any]]:
    """runtime.run_worker_pool on Ray: `workers` actors (default: as many as the cluster
    holds), jobs only to idle actors, the jobs of dead actors run again on others. Also yields
    ("workers", {host: actors alive}) whenever that changes."""
    ray = init_ray(options)
    n = workers or cluster_slots(options)
    if n < 1:
        raise RayUnavailableError(
            f"the Ray cluster has no room for a {what} actor ({options.actor_resources} each; "
            f"cluster resources {ray.cluster_resources()})"
        )
    actor_cls = ray.remote(max_restarts=0, max_task_retries=0, **options.actor_resources)(
        _SessionActor
    )
    starting: dict[Any, Any] = {}  # ready ref -> actor
    busy: dict[Any, tuple[Any, Any]] = {}  # run ref -> (actor, job)
    idle: list[Any] = []
    hosts: dict[Any, str] = {}
    retry: deque[Any] = deque()
    replacements = 0

    def start_actor() -> None:
        actor = actor_cls.remote(session_cls, args)
        starting[actor.ready.remote()] = actor

    def give(actor: Any) -> bool:
        job = retry.popleft() if retry else next_job()
        if job is None:
            idle.append(actor)
            return False
        busy[actor.run.remote(job)] = (actor, job)
        return True

    def alive() -> dict[str, int]:
        count: dict[str, int] = {}
        for actor in list(idle) + [a for a, _ in busy.values()]:
            host = hosts.get(actor, "?").rsplit(":", 1)[0]
            count[host] = count.get(host, 0) + 1
        return count

    for _ in range(n):
        start_actor()
    try:
        while busy or (starting and (retry or not idle)):
            done, _ = ray.wait(list(busy) + list(starting), num_returns=1)
            ref = done[0]
            if ref in starting:
                actor = starting.pop(ref)
                try:
                    host, payload = ray.get(ref)
                except Exception as exc:
                    if not _is_death(exc, ray):
                        raise RuntimeError(f"{what} actor failed to start: {exc}") from exc
                    replacements += 1
                    if replacements > options.max_replacements:
                        raise RuntimeError(
                            f"{what}: {replacements} actors died; giving up (last: {exc})"
                        ) from exc
                    start_actor()  # it died starting (its node went away): start another
                    yield "lost", {"job": None, "error": f"{type(exc).__name__}: {exc}"}
                    continue
                hosts[actor] = host
                yield "ready", payload
                give(actor)
                yield "workers", alive()
                continue
            actor, job = busy.pop(ref)
            try:
                messages = ray.get(ref)
            except Exception as exc:
                if not _is_death(exc, ray):
                    raise RuntimeError(f"{what} actor on {hosts.get(actor)} failed: {exc}") from exc
                retry.append(job)  # its seeds run elsewhere
                hosts.pop(actor, None)
                replacements += 1
                if replacements > options.max_replacements:
                    raise RuntimeError(
                        f"{what}: {replacements} actors died; giving up (last: {exc})"
                    ) from exc
                start_actor()
                yield "lost", {"job": job, "error": f"{type(exc).__name__}: {exc}"}
                yield "workers", alive()
                if idle:
                    give(idle.pop())
                continue
            del ref
            yield from messages
            give(actor)
            # Work that appeared since (failed attempts to make up) goes to parked actors too.
            while idle and give(idle.pop()):
                pass
    finally:
        for actor in list(idle) + [a for a, _ in busy.values()] + list(starting.values()):
            ray.kill(actor, no_restart=True)


def map_ordered(
    fn: Callable[..., Any],
    items: Iterable[Any],
    options: RayOptions,
    *,
    max_in_flight: int | None = None,
    retries: int = 3,
) -> Iterator[Any]:
    """fn(item) for every item as Ray tasks (one CPU each), results in input order, at most
    `max_in_flight` submitted at once (default: twice the cluster's CPUs) so the object store
    holds a bounded number of results. A task whose worker or node died is retried by Ray
    (`retries`); an exception fn raises is raised here."""
    ray = init_ray(options)
    remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(fn)
    limit = max_in_flight or max(
        2, 2 * cluster_slots(replace(options, actor_resources={"num_cpus": 1}))
    )
    window: deque[Any] = deque()
    for item in items:
        window.append(remote.remote(item))
        if len(window) >= limit:
            yield ray.get(window.popleft())
    while window:
        yield ray.get(window.popleft())
