"""ROS bag conversion speed per storage and compression: recorded seconds converted per CPU
second and per wall second, on one core, and (`--workers-sweep`) one process against the pool.

Recordings: two RealSense-like 30 FPS 640x480 RGB-D streams (rgb8 with sensor noise, 16UC1
depth, camera info), 150 Hz joint states, leader commands, gripper, Twist and odometry, written
with rosbags' writers (tests/helpers/bags.py) in each storage x compression asked for:

  ros1, ros1:lz4, ros1:bz2              ROS1 bags: chunks uncompressed / lz4 / bz2
  sqlite3, sqlite3:message              ROS2 sqlite3: uncompressed / per-message zstd
  mcap, mcap:zstd, mcap:lz4, mcap:message   ROS2 MCAP: uncompressed / zstd / lz4 chunks /
                                        per-message zstd
  sqlite3:file, mcap:file               (only with --formats all) per-file zstd, decompressed
                                        by rosbags when the bag is opened

Per format, every line is the median of --repeat runs, the lines alternated run by run
(A B C D A B C D ...) so that a noisy machine disturbs them alike:
  * baseline: a bare rosbags AnyReader pass over every message (no deserialization);
  * the converter's reader alone (`iter_raw` over the map's topics, image messages lazy as
    `convert` asks for them): what reading and decompressing costs;
  * decode + align + PointMaps (episodes in memory, no store);
  * end to end into a new dataset with `workers=1`: the goal's one-core figure.
All but the baseline run with this process and its threads pinned to one CPU.
"x per CPU s" = the recordings' own length (first to last message) / CPU seconds of this
process and its children (user + system): the one-core speed even when other jobs share the
machine; "x wall" = the same / wall seconds. The load average is printed before and after,
and a table of every format at the end.

`--workers-sweep 2,3,6` instead converts that many recordings of the first format in one
process and with the worker pool (unpinned, alternated): the figures behind `convert`'s
`--workers` default (`plan_workers`).

    python bench/bench_bags.py [--formats ros1,mcap:zstd|all] [--seconds 10]
        [--bz2-seconds 1.5] [--repeat 3] [--data DIR (keeps the recordings for the next run)]
    python bench/bench_bags.py --formats mcap:zstd --workers-sweep 2,3,6 --data DIR
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # tests.helpers writes the bags

import geohat_data.sources.bags.convert as bag_convert  # noqa: E402
from geohat_data.sim.runtime import usable_cpus  # noqa: E402
from geohat_data.sources.bags import convert_bags, convert_recording, find_recordings, load_bag_map  # noqa: E402
from geohat_data.sources.bags.convert import plan_workers, worker_init  # noqa: E402
from geohat_data.sources.bags.reader import iter_raw, open_reader, raw_plan  # noqa: E402
from tests.helpers.bags import write_bag  # noqa: E402

DEFAULT_FORMATS = (
    "ros1,ros1:lz4,ros1:bz2,sqlite3,sqlite3:message,mcap,mcap:zstd,mcap:lz4,mcap:message"
)
ALL_FORMATS = DEFAULT_FORMATS + ",sqlite3:file,mcap:file"
# the helper's names for what a format line asks for
_HELPER_COMPRESSION = {"zstd": "storage"}


def write_recordings(folder: Path, fmt: str, n: int, seconds: float) -> None:
    """`n` recordings of `fmt` ("storage[:compression]") of `seconds` each in `folder`, unless
    already there (a marker per recording names its length)."""
    storage, _, compression = fmt.partition(":")
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        name = f"ep{i}.bag" if storage == "ros1" else f"ep{i}"
        done = folder / f".{name}.{seconds:g}s.done"  # a dot file: never taken for a recording
        if done.exists():
            continue
        for old in folder.glob(f".{name}.*.done"):
            old.unlink()
        target = folder / name
        if target.is_dir():
            shutil.rmtree(target)
        else:
            target.unlink(missing_ok=True)
        write_bag(
            folder / name,
            fmt=storage,
            duration_s=seconds,
            start_s=1.7e9 + 100 * i,
            seed=i,
            noise=True,
            compression=_HELPER_COMPRESSION.get(compression, compression) or None,
        )
        done.touch()


def recorded_seconds(recs: list) -> float:
    total = 0.0
    for rec in recs:
        with open_reader(rec) as reader:
            total += (int(reader.end_time) - int(reader.start_time)) / 1e9
    return total


def _cpu_s() -> float:
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _set_affinity(cpus: set[int]) -> None:
    """This process's every thread (zarr's event loop, Blosc) and the threads it starts."""
    tids = os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else ["0"]
    for tid in tids:
        with suppress(OSError):  # a thread that has just ended
            os.sched_setaffinity(int(tid), cpus)


class Lines:
    """Timed lines, run in rounds (every line once per round), reported as medians."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, Callable[[], object], bool]] = []
        self.runs: dict[str, list[tuple[float, float]]] = {}

    def add(self, label: str, fn: Callable[[], object], pinned: bool = False) -> None:
        self.lines.append((label, fn, pinned))
        self.runs[label] = []

    def run(self, repeat: int) -> None:
        allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        for _ in range(repeat):
            for label, fn, pinned in self.lines:
                if pinned and allowed:
                    _set_affinity({min(allowed)})
                try:
                    t0, c0 = time.perf_counter(), _cpu_s()
                    fn()
                    self.runs[label].append((time.perf_counter() - t0, _cpu_s() - c0))
                finally:
                    if pinned and allowed:
                        _set_affinity(allowed)

    def median(self, label: str) -> tuple[float, float]:
        runs = self.runs[label]
        return statistics.median(w for w, _ in runs), statistics.median(c for _, c in runs)


def run_format(fmt: str, args: argparse.Namespace, data: Path, tmp: Path) -> dict:
    seconds = args.bz2_seconds if fmt.endswith(":bz2") else args.seconds
    folder = data / fmt.replace(":", "_")
    t0 = time.perf_counter()
    write_recordings(folder, fmt, 1, seconds)
    wrote = time.perf_counter() - t0
    bag_map = load_bag_map()
    recs = find_recordings([folder])[0][:1]
    size_gb = sum(f.stat().st_size for f in recs[0].files()) / 1e9
    recorded = recorded_seconds(recs)
    with open_reader(recs[0]) as reader:
        plan = raw_plan(reader, list(reader.connections))
        reader_label = f"{plan.reader} reader, {plan.compression}" + (
            f" ({plan.why})" if plan.why else ""
        )
    print(
        f"\n[{fmt}] {recorded:.1f} s recorded, {size_gb:.2f} GB (written in {wrote:.0f} s, not "
        f"timed); {reader_label}",
        flush=True,
    )

    def bare_read() -> None:
        from rosbags.highlevel import AnyReader

        for rec in recs:
            with AnyReader(list(rec.paths)) as reader:
                for _ in reader.messages():
                    pass

    def raw_read() -> None:
        for rec in recs:
            with open_reader(rec) as reader:
                topics = list(reader.topics)
                lazy = [t for t in topics if "image" in t]
                for _ in iter_raw(reader, rec, topics, lazy=lazy):
                    pass

    bare_read()  # page cache warm for everyone
    worker_init()
    steps = sum(e.length for r in (convert_recording(x, bag_map) for x in recs) for e in r.episodes)

    def decode_all() -> None:
        results = [convert_recording(r, bag_map) for r in recs]
        assert all(r.ok for r in results), [r.error for r in results if not r.ok]

    def end_to_end() -> None:
        out = tmp / f"e2e_{fmt.replace(':', '_')}.zarr"
        shutil.rmtree(out, ignore_errors=True)
        rep = convert_bags([r.path for r in recs], out, workers=1, progress=False)
        assert rep.failed == 0 and rep.steps == steps, rep.summary()

    end_to_end()  # once untimed: first-use costs (zarr's event loop, codecs) stay out
    lines = Lines()
    lines.add("baseline: bare rosbags read of every message", bare_read)
    lines.add("the converter's reader alone", raw_read, pinned=True)
    lines.add("decode + align + PointMaps", decode_all, pinned=True)
    lines.add("end to end (workers=1)", end_to_end, pinned=True)
    load0 = os.getloadavg()[0]
    lines.run(args.repeat)
    load1 = os.getloadavg()[0]
    print(f"  {steps} steps kept; load average {load0:.2f} before, {load1:.2f} after")
    for label, _, pinned in lines.lines:
        wall, cpu = lines.median(label)
        print(
            f"  {label:<46} {'1 CPU' if pinned else 'free ':5} {wall:6.2f} s wall "
            f"{recorded / wall:5.1f}x | CPU {cpu:6.2f} s {recorded / cpu:5.1f}x per CPU s",
            flush=True,
        )
    wall, cpu = lines.median("end to end (workers=1)")
    raw_wall, raw_cpu = lines.median("the converter's reader alone")
    return {
        "format": fmt,
        "reader": reader_label,
        "recorded": recorded,
        "cpu_x": recorded / cpu,
        "wall_x": recorded / wall,
        "raw_cpu_x": recorded / raw_cpu,
        "load": (load0 + load1) / 2,
    }


def print_table(rows: list[dict]) -> None:
    print(
        "\nend to end, one core (workers=1), median of the runs:\n"
        f"  {'format':<16} {'recorded':>8} {'x per CPU s':>11} {'x wall':>7} "
        f"{'reader alone':>13} {'load':>5}  reader"
    )
    for r in rows:
        print(
            f"  {r['format']:<16} {r['recorded']:7.1f}s {r['cpu_x']:10.1f}x {r['wall_x']:6.1f}x "
            f"{r['raw_cpu_x']:9.1f}x/CPU {r['load']:5.2f}  {r['reader']}"
        )


def workers_sweep(args: argparse.Namespace, data: Path, tmp: Path) -> None:
    """One process against the pool for n recordings, n from --workers-sweep."""
    fmt = args.formats.split(",")[0].strip()
    counts = [int(x) for x in args.workers_sweep.split(",")]
    folder = data / fmt.replace(":", "_")
    write_recordings(folder, fmt, max(counts), args.seconds)
    recs = find_recordings([folder])[0]
    cpus = usable_cpus()
    print(
        f"\n[{fmt}] one process vs the pool on {cpus} usable CPUs (os.sched_getaffinity), "
        f"recordings of {args.seconds:g} s, wall and CPU medians of {args.repeat} alternated runs"
    )
    for n in counts:
        sub = tmp / f"sweep_{n}"
        sub.mkdir()
        for rec in recs[:n]:
            (sub / rec.path.name).symlink_to(rec.path, target_is_directory=rec.path.is_dir())
        recorded = recorded_seconds(recs[:n])

        def go(workers: int | None, sub: Path = sub) -> Callable[[], None]:
            def run() -> None:
                out = tmp / "sweep.zarr"
                shutil.rmtree(out, ignore_errors=True)
                min_pool, bag_convert.MIN_POOL_RECORDINGS = bag_convert.MIN_POOL_RECORDINGS, 0
                try:  # the threshold off: None starts the default's pool even for few
                    rep = convert_bags(sub, out, workers=workers, progress=False)
                finally:
                    bag_convert.MIN_POOL_RECORDINGS = min_pool
                assert rep.failed == 0, rep.summary()

            return run

        lines = Lines()
        lines.add("one process", go(1))
        lines.add(f"pool of {max(1, cpus - 1)}", go(None))
        if cpus > 1 and n > 1:
            lines.add(f"pool of {cpus}", go(cpus))
        load0 = os.getloadavg()[0]
        lines.run(args.repeat)
        one = lines.median("one process")[0]
        cells = []
        for label, _, _ in lines.lines:
            wall, cpu = lines.median(label)
            cells.append(
                f"{label}: {wall:5.2f} s wall ({one / wall:4.2f}x), {recorded / wall:4.1f}x real "
                f"time, {cpu:5.2f} s CPU"
            )
        default = plan_workers(n)
        print(
            f"  {n} x {args.seconds:g} s, load {load0:.1f}, default "
            f"{'one process' if not default else f'pool of {default}'}: " + " | ".join(cells),
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--formats", default=DEFAULT_FORMATS, help=f"or all: {ALL_FORMATS}")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument(
        "--bz2-seconds",
        type=float,
        default=1.5,
        help="length of the bz2 recording (rosbags' writer compresses bz2 at a few MB/s, and "
        "it decompresses at ~20 MB/s of the 92 MB/s these streams record)",
    )
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--data", type=Path, default=None, help="keep the recordings here")
    parser.add_argument("--workers-sweep", default=None, metavar="N,N,...")
    args = parser.parse_args()
    if args.formats == "all":
        args.formats = ALL_FORMATS
    tmp = Path(tempfile.mkdtemp(prefix="geohat_bench_bags_"))
    data = args.data or tmp / "recordings"
    try:
        print(f"{usable_cpus()} usable CPUs, load average {os.getloadavg()[0]:.2f}")
        if args.workers_sweep:
            workers_sweep(args, data, tmp)
            return
        rows = [run_format(fmt.strip(), args, data, tmp) for fmt in args.formats.split(",")]
        print_table(rows)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
