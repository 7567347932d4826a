"""ROS bag conversion speed: recorded seconds converted per wall second, one core and all cores.

Recordings: two RealSense-like 30 FPS 640x480 RGB-D streams (rgb8 with sensor noise, 16UC1
depth, camera info), 150 Hz joint states, leader commands, gripper, Twist and odometry, written
with rosbags' writers (tests/helpers/bags.py). Printed, all measured in this run:
  * baseline: a bare rosbags AnyReader pass over every message (no deserialization), the floor
    any rosbags-based converter pays;
  * decode + align (episodes in memory, no store), one core, in this process;
  * end to end into a dataset through EpisodeWriter, one core (`workers=1`; again with the
    process pinned to one CPU, threads included), `convert`'s default (one process for under 3
    recordings, else the writer plus cores - 1 decoding workers), and the worker pool forced:
    the writer plus cores - 1 workers, and the writer plus one worker per core;
  * the EpisodeWriter share (the same episodes appended again, timed alone).
Each figure is "x real time" (recorded s / wall s), a ratio against the baseline, and the CPU
seconds used (this process and its workers): "x per core" = recorded s / CPU s is the one-core
speed even when other jobs share the machine.

    python bench/bench_bags.py [--recordings 2] [--seconds 15] [--formats ros1,sqlite3,mcap]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # tests.helpers writes the bags

import geohat_data.sources.bags.convert as bag_convert  # noqa: E402
from geohat_data.sources.bags import convert_bags, convert_recording, find_recordings, load_bag_map  # noqa: E402
from geohat_data.sources.bags.convert import worker_init  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from tests.helpers.bags import write_bag  # noqa: E402


def bare_read_s(folder: Path) -> float:
    from rosbags.highlevel import AnyReader

    t0 = time.perf_counter()
    for rec in find_recordings([folder])[0]:
        with AnyReader(list(rec.paths)) as reader:
            for _ in reader.messages():
                pass
    return time.perf_counter() - t0


def best_of(n: int, fn):
    """(wall s, CPU s of this process and its finished children, result) of the fastest of n
    runs: the machine is shared, the minimum is the least disturbed."""
    best, out = (float("inf"), 0.0), None
    for _ in range(n):
        t0, c0 = time.perf_counter(), _cpu_s()
        out = fn()
        wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
        if wall < best[0]:
            best = (wall, cpu)
    return best[0], best[1], out


def _cpu_s() -> float:
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run_format(fmt: str, args: argparse.Namespace, tmp: Path) -> None:
    folder = tmp / f"bags_{fmt}"
    folder.mkdir()
    t0 = time.perf_counter()
    for i in range(args.recordings):
        name = f"ep{i}.bag" if fmt == "ros1" else f"ep{i}"
        write_bag(
            folder / name,
            fmt=fmt,
            duration_s=args.seconds,
            start_s=1.7e9 + 100 * i,
            seed=i,
            noise=True,
            compression=args.compression,
        )
    size_gb = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) / 1e9
    print(
        f"\n[{fmt}{' ' + args.compression if args.compression else ''}] {args.recordings} recordings x "
        f"{args.seconds:.0f} s, {size_gb:.2f} GB (written in {time.perf_counter() - t0:.0f} s, not timed)"
    )
    bag_map = load_bag_map()
    recs = find_recordings([folder])[0]
    bare_read_s(folder)  # page cache warm for everyone

    t_base, c_base, _ = best_of(args.repeat, lambda: bare_read_s(folder))
    worker_init()

    def decode_all():
        return [convert_recording(r, bag_map) for r in recs]

    t_dec, c_dec, results = best_of(args.repeat, decode_all)
    assert all(r.ok for r in results), [r.error for r in results if not r.ok]
    steps = sum(e.length for r in results for e in r.episodes)
    recorded = steps / bag_map.embodiment.control_hz

    def write_all():
        out = tmp / f"w_{fmt}.zarr"
        shutil.rmtree(out, ignore_errors=True)
        with EpisodeWriter(
            out,
            embodiment=bag_map.embodiment,
            cameras=bag_map.camera_sizes(),
            task="bench",
            source="ros_bag",
        ) as w:
            for r in results:
                for ep in r.episodes:
                    w.append(ep)

    t_write, c_write, _ = best_of(args.repeat, write_all)

    def end_to_end(workers: int | None):
        def go():
            out = tmp / f"e2e_{fmt}_{workers}.zarr"
            shutil.rmtree(out, ignore_errors=True)
            rep = convert_bags(folder, out, workers=workers, progress=False)
            assert rep.failed == 0 and rep.steps == steps, rep.summary()

        return go

    t_one, c_one, _ = best_of(args.repeat, end_to_end(1))
    pinned = None
    if hasattr(os, "sched_setaffinity"):
        # The strict one-core figure: this process and every thread it starts (zarr's event
        # loop, Blosc) on a single CPU.
        allowed = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(allowed)})
        try:
            pinned = best_of(args.repeat, end_to_end(1))
        finally:
            os.sched_setaffinity(0, allowed)
    cores = os.cpu_count() or 1
    t_default, c_default, _ = best_of(args.repeat, end_to_end(None))
    # The pool lines force the worker pool, which the default skips for under 3 recordings.
    min_pool, bag_convert.MIN_POOL_RECORDINGS = bag_convert.MIN_POOL_RECORDINGS, 0
    try:
        t_all, c_all, _ = best_of(args.repeat, end_to_end(args.workers))
        t_all2, c_all2, _ = best_of(args.repeat, end_to_end(cores))
    finally:
        bag_convert.MIN_POOL_RECORDINGS = min_pool

    def line(label: str, secs: float, cpu: float) -> str:
        return (
            f"  {label:<46} {secs:6.2f} s {recorded / secs:6.1f}x real time "
            f"({secs / t_base:4.2f}x baseline) | CPU {cpu:6.2f} s, {recorded / cpu:5.1f}x per core"
        )

    print(f"  recorded: {recorded:.1f} s ({steps} steps at {bag_map.embodiment.control_hz:g} Hz)")
    print(f"  load average before: {os.getloadavg()[0]:.2f} on {cores} cores")
    print(line("baseline: bare rosbags read of every message", t_base, c_base))
    print(line("decode + align + PointMaps, 1 core", t_dec, c_dec))
    print(line("EpisodeWriter alone (same episodes)", t_write, c_write))
    print(line("end to end, 1 core (workers=1)", t_one, c_one))
    if pinned is not None:
        print(line("end to end, pinned to one CPU (workers=1)", pinned[0], pinned[1]))
    print(line("end to end, `convert` default", t_default, c_default))
    default = args.workers or max(1, cores - 1)
    print(line(f"end to end, pool: writer + {default} worker(s)", t_all, c_all))
    print(line(f"end to end, pool: writer + {cores} workers", t_all2, c_all2))
    print(
        f"  pool speed-up {t_one / min(t_all, t_all2):.2f}x on {cores} cores; "
        f"load average after: {os.getloadavg()[0]:.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--formats", default="ros1")
    parser.add_argument(
        "--compression", default=None, help="lz4 | bz2 (ros1), message | storage (ros2)"
    )
    parser.add_argument("--workers", type=int, default=None, help="default: cores - 1")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="geohat_bench_bags_"))
    try:
        for fmt in args.formats.split(","):
            run_format(fmt.strip(), args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
