"""Ray overhead: `collect` with its workers as Ray actors (a local Ray instance) against the local
process pool, on this machine, same task, same seeds, same number of workers.

Runs alternate (local, ray, local, ray, ...) into fresh stores; printed per side: the median wall
seconds of the whole collect call, env steps per wall second, and the CPU seconds of this
process; the Ray instance's start-up is timed once, apart (a cluster is started once for many
runs). The figure is the ratio of the medians (target: Ray <= 1.05x the local pool's time), with
the load average before and after.

    python bench/bench_ray.py [--task builtin_pick_cube] [--episodes 8] [--workers 2] [--repeats 2]

`--shipping` measures, instead, what decides between the driver writing every episode (the
default) and per-node shard stores merged at the end: one episode's bytes as shipped (the
uncompressed arrays an actor returns), the driver's CPU seconds to compress and commit one
(EpisodeWriter.append), a put/get through the object store, what `merge` costs per episode, and
one actor's episode rate. It prints how many actors one driver keeps up with, by CPU and by
network bandwidth (--link-gbit, default 10).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


class RayCpuMeter:
    """CPU seconds of this machine's Ray processes (actors, raylet, GCS, ...), sampled on a
    thread: an actor is not a child of this process, so rusage misses it, and it exits before
    it could be read at the end. Each process counts with its last sample."""

    def __init__(self, interval_s: float = 0.25) -> None:
        import threading

        import psutil

        self._psutil = psutil
        self._seen: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval_s,), daemon=True)
        self._thread.start()

    def _run(self, interval_s: float) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            for proc in self._psutil.process_iter(["pid", "name", "cmdline"]):
                try:
                    if proc.pid == me:
                        continue
                    name = proc.info["name"] or ""
                    cmd = " ".join(proc.info["cmdline"] or [])
                    if name.startswith("ray::") or "ray/" in cmd and "site-packages" in cmd:
                        t = proc.cpu_times()
                        self._seen[proc.pid] = t.user + t.system
                except (self._psutil.NoSuchProcess, self._psutil.AccessDenied):
                    continue
            self._stop.wait(interval_s)

    def total_s(self) -> float:
        return sum(self._seen.values())

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="builtin_pick_cube")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--shipping", action="store_true", help="Measure driver-writes vs shards.")
    ap.add_argument("--link-gbit", type=float, default=10.0)
    args = ap.parse_args()
    if args.shipping:
        shipping(args)
        return

    from geohat_data.cluster import RayOptions, init_ray
    from geohat_data.sim.collector import collect, rollout_spec_for_task
    from geohat_data.sim.tasks import load_catalog

    spec = rollout_spec_for_task(load_catalog().tasks[args.task])
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    opts = RayOptions()
    ray = init_ray(opts)
    ray_start_s = time.perf_counter() - t0
    work = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    runs: dict[str, list[tuple[float, float, float]]] = {"local": [], "ray": []}
    meter = RayCpuMeter()
    try:
        for rep in range(args.repeats):
            for side in ("local", "ray"):
                out = work / f"{side}{rep}.zarr"
                c0, w0, r0 = _cpu_s(), time.perf_counter(), meter.total_s()
                report = collect(
                    spec,
                    out,
                    episodes=args.episodes,
                    workers=args.workers,
                    progress=False,
                    ray=opts if side == "ray" else None,
                )
                # This process and its children (the local workers) plus the Ray processes.
                wall = time.perf_counter() - w0
                time.sleep(1.0)  # a last sample of the actors that just finished
                cpu = _cpu_s() - c0 + meter.total_s() - r0
                runs[side].append((wall, report.env_steps / wall, cpu))
                print(
                    f"  {side:5s} run {rep}: {wall:6.1f} s wall, {report.env_steps} env steps "
                    f"({report.env_steps / wall:.1f}/s), {cpu:.1f} s CPU "
                    f"({report.env_steps / cpu:.2f} steps per CPU s), {report.layout}",
                    flush=True,
                )
                shutil.rmtree(out)
    finally:
        meter.close()
        shutil.rmtree(work, ignore_errors=True)
        ray.shutdown()

    def med(side: str, k: int) -> float:
        return statistics.median(r[k] for r in runs[side])

    print(
        f"\ncollect {args.task}: {args.episodes} episodes, {args.workers} workers, "
        f"{args.repeats} alternating runs per side (medians); Ray start-up {ray_start_s:.1f} s "
        f"(once, not in the runs)"
    )
    for side in ("local", "ray"):
        print(
            f"  {side:5s}: {med(side, 0):6.1f} s wall, {med(side, 1):.1f} env steps/s, "
            f"{med(side, 2):.1f} CPU s (workers, driver and Ray's own processes)"
        )
    print(
        f"  Ray / local wall time: {med('ray', 0) / med('local', 0):.3f}x "
        f"(target <= 1.05x), CPU {med('ray', 2) / med('local', 2):.3f}x; load average {load0:.2f} -> {os.getloadavg()[0]:.2f}"
    )


def shipping(args: argparse.Namespace) -> None:
    """Driver-writes vs per-node shards, from per-episode costs measured here."""
    from geohat_data.cluster import RayOptions, init_ray
    from geohat_data.sim.collector import collect, rollout_spec_for_task, spec_embodiment
    from geohat_data.sim.tasks import load_catalog
    from geohat_data.store.merge import merge_stores
    from geohat_data.store.reader import open_store
    from geohat_data.store.writer import EpisodeWriter

    spec = rollout_spec_for_task(load_catalog().tasks[args.task])
    work = Path(tempfile.mkdtemp(prefix="bench_ship_"))
    load0 = os.getloadavg()[0]
    try:
        # One env in one process, as in one CPU actor. Two runs, both with the env's start-up:
        # their difference is rollouts only.
        src = work / "src.zarr"
        first = collect(spec, work / "one.zarr", episodes=1, workers=0, progress=False)
        report = collect(spec, src, episodes=args.episodes, workers=0, progress=False)
        s_per_step = (report.wall_s - first.wall_s) / max(1, report.env_steps - first.env_steps)
        store = open_store(src)
        episodes = [store.load_episode(i) for i in range(store.num_episodes)]
        metas = [store.episode_meta(i) for i in range(store.num_episodes)]
        for ep, meta in zip(episodes, metas, strict=True):
            ep.meta = dict(meta)
        raw = [sum(a.nbytes for a in _arrays(ep)) for ep in episodes]
        cams = {name: {"height": 128, "width": 128} for name in spec.cameras.values()}
        append_cpu, append_wall = [], []
        for rep in range(args.repeats):
            out = work / f"w{rep}.zarr"
            with EpisodeWriter(
                out, embodiment=spec_embodiment(spec), cameras=cams, task=spec.task, source="sim"
            ) as writer:
                for ep in episodes:
                    c0, w0 = time.process_time(), time.perf_counter()
                    writer.append(ep)
                    append_cpu.append(time.process_time() - c0)
                    append_wall.append(time.perf_counter() - w0)
        stored = sum(f.stat().st_size for f in (work / "w0.zarr").rglob("*") if f.is_file()) / len(
            episodes
        )
        merge_cpu = []
        for rep in range(args.repeats):
            c0 = time.process_time()
            merge_stores([work / "w0.zarr"], work / f"m{rep}.zarr", progress=False)
            merge_cpu.append((time.process_time() - c0) / len(episodes))
        ray = init_ray(RayOptions())
        put_get = []
        for ep in episodes:
            w0 = time.perf_counter()
            ref = ray.put(ep)
            ray.get(ref)
            put_get.append(time.perf_counter() - w0)
            del ref
        ray.shutdown()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    steps = statistics.median(e.length for e in episodes)
    actor_s_per_ep = s_per_step * report.env_steps / len(episodes)  # attempts included
    raw_mb = statistics.median(raw) / 1e6
    commit_s = statistics.median(append_cpu)
    link_mb_s = args.link_gbit * 1e9 / 8 / 1e6
    by_cpu = actor_s_per_ep / commit_s
    by_link = actor_s_per_ep / (raw_mb / link_mb_s)
    print(
        f"{args.task}: {len(episodes)} episodes, median {steps} steps; load average {load0:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    print(
        f"  one actor (1 CPU):           {actor_s_per_ep:6.2f} s per episode "
        f"({1 / s_per_step:.1f} env steps/s)"
    )
    print(f"  shipped to the driver:       {raw_mb:6.1f} MB per episode (uncompressed arrays)")
    print(f"  stored:                      {stored / 1e6:6.2f} MB per episode")
    print(
        f"  driver commit (append):      {commit_s:6.3f} CPU s ({statistics.median(append_wall):.3f}"
        f" s wall) per episode"
    )
    print(f"  object store put+get:        {statistics.median(put_get):6.3f} s per episode (local)")
    print(f"  merge of shards:             {statistics.median(merge_cpu):6.3f} CPU s per episode")
    print(
        f"  one driver keeps up with ~{by_cpu:.0f} actors by its commit thread's CPU and "
        f"~{by_link:.0f} by a {args.link_gbit:g} Gbit/s link"
    )


def _arrays(ep: object) -> list:
    """Every array of an Episode (what pickling ships)."""
    import dataclasses

    import numpy as np

    out = [np.asarray(ep.action), np.asarray(ep.state)]
    for cam in ep.cameras.values():
        out += [
            getattr(cam, f.name)
            for f in dataclasses.fields(cam)
            if isinstance(getattr(cam, f.name), np.ndarray)
        ]
    return out


if __name__ == "__main__":
    main()
