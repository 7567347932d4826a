"""Kill safety: SIGKILL `geohat-data convert` and `geohat-data collect` at random moments, again
and again on the same dataset, validate it after every kill, and at the end finish it with one
more run that must equal an uninterrupted run array by array.

Each cycle starts the same command as a subprocess (its own process group, workers included),
waits a random time drawn from [0, the uninterrupted run's wall time], sends SIGKILL to the whole
group and runs `validate_store` on what is left. A run that finished before its kill completed
the dataset: it is compared with the reference, set aside and the next cycle starts a new one.
Printed: kills, where they landed (before the writer made anything, while the store was being
created, in a store holding k episodes), validation failures (must be 0), final equality, and
the wall / CPU seconds of the whole exercise with the load average.

    python bench/bench_kill.py [--convert-kills 100] [--collect-kills 20] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # tests.helpers writes the bags

import numpy as np  # noqa: E402
import zarr  # noqa: E402

from geohat_data.store.reader import all_arrays  # noqa: E402
from geohat_data.store.validate import validate_store  # noqa: E402
from geohat_data.store.writer import store_exists  # noqa: E402
from tests.helpers.bags import write_bag  # noqa: E402

SMALL = {"width": 320, "height": 240, "fx": 193.0, "fy": 192.5, "cx": 160.7, "cy": 119.1}
# Episode metadata that records when or how fast a run went, not what it wrote.
_VOLATILE_META = ("converted_at", "wall_s", "created")


def _cli(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "geohat_data.cli", *args]


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")


def _run(args: list[str]) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(_cli(args), env=_env(), capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"uninterrupted run failed: {' '.join(args)}\n{done.stderr[-2000:]}")
    return time.perf_counter() - t0


def _episode_meta(path: Path) -> list[dict]:
    raw = zarr.open_array(str(path / "meta/episodes"), mode="r")[:]
    return [{k: v for k, v in json.loads(str(m)).items() if k not in _VOLATILE_META} for m in raw]


def differences(got: Path, want: Path) -> list[str]:
    """Arrays (data/ and meta/) and episode metadata of `got` that differ from `want`."""
    a, b = zarr.open_group(str(got), mode="r"), zarr.open_group(str(want), mode="r")
    out = []
    for group in ("data", "meta"):
        ga, gb = all_arrays(a[group]), all_arrays(b[group])
        if sorted(ga) != sorted(gb):
            out.append(f"{group}: arrays {sorted(set(ga) ^ set(gb))} differ")
        for key in sorted(set(ga) & set(gb)):
            if key == "episodes":
                continue
            x, y = ga[key][:], gb[key][:]
            if x.shape != y.shape or not np.array_equal(x, y):
                out.append(f"{group}/{key}: {x.shape} vs {y.shape}, contents differ")
    if _episode_meta(got) != _episode_meta(want):
        out.append("meta/episodes: episode metadata differs")
    return out


def _where(path: Path) -> str:
    """Where a kill landed, judged from what it left."""
    if store_exists(path):
        n = zarr.open_array(str(path / "meta/episode_ends"), mode="r").shape[0]
        return f"store with {n} episode(s)"
    if list(path.parent.glob(f".{path.name}.creating-*")):
        return "during creation"
    return "before the writer started"


def kill_cycles(
    name: str, args: list[str], out: Path, reference: Path, kills: int, budget_s: float, rng
) -> dict:
    landed: Counter = Counter()
    invalid: list[str] = []
    completed, completed_mismatch = 0, []
    t0 = time.perf_counter()
    k = sent = 0
    while sent < kills:
        k += 1
        proc = subprocess.Popen(
            _cli([*args, "-o", str(out)]),
            env=_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            proc.wait(timeout=rng.uniform(0.0, budget_s))
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            sent += 1
            landed[_where(out)] += 1
        else:
            if proc.returncode != 0:
                invalid.append(
                    f"{name} cycle {k}: exited {proc.returncode}: {proc.stderr.read()[-500:]}"
                )
            completed += 1
            completed_mismatch += differences(out, reference)
            landed["after the run finished"] += 1
            shutil.rmtree(out)  # set aside: the next cycles build a new dataset
            continue
        finally:
            if proc.stderr:
                proc.stderr.close()
        if store_exists(out):
            report = validate_store(out)
            if not report.ok:
                invalid.append(f"{name} cycle {k}: {report.errors[:3]}")
        elif out.exists():  # atomic creation: the path holds a whole store or nothing
            invalid.append(f"{name} cycle {k}: {out} exists but is not a store")
        print(f"  {name} kill {sent}/{kills}: {_where(out)}", flush=True)
    _run([*args, "-o", str(out)])  # the rerun that finishes the dataset
    report = validate_store(out)
    final = differences(out, reference)
    return {
        "kills": sum(v for k_, v in landed.items() if k_ != "after the run finished"),
        "landed": dict(landed),
        "invalid_after_kill": invalid,
        "completed_runs": completed,
        "completed_mismatch": completed_mismatch,
        "final_valid": report.ok,
        "final_differences": final,
        "wall_s": time.perf_counter() - t0,
    }


def _cpu_children_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _print(name: str, r: dict, ref_s: float, cpu_s: float) -> None:
    print(f"\n{name}: {r['kills']} SIGKILLs (uninterrupted run {ref_s:.1f} s wall)")
    for where, n in sorted(r["landed"].items(), key=lambda kv: -kv[1]):
        print(f"  {n:4d}  {where}")
    print(f"  invalid after a kill: {len(r['invalid_after_kill'])}")
    for line in r["invalid_after_kill"][:5]:
        print(f"    {line}")
    print(
        f"  runs that finished before their kill: {r['completed_runs']} "
        f"(differences from the reference: {len(r['completed_mismatch'])})"
    )
    print(
        f"  final rerun: {'valid' if r['final_valid'] else 'INVALID'}, "
        f"{'equal to' if not r['final_differences'] else 'DIFFERENT from'} the uninterrupted run "
        f"array by array {r['final_differences'][:3] or ''}"
    )
    print(f"  {r['wall_s']:.0f} s wall, {cpu_s:.0f} s CPU (all processes)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--convert-kills", type=int, default=100)
    ap.add_argument("--collect-kills", type=int, default=20)
    ap.add_argument("--collect-episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--keep", type=Path, default=None, help="Work here and keep it (default: a temp dir)."
    )
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_kill_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"bench_kill: work in {work}; load average {os.getloadavg()[0]:.2f}")
    failures = 0
    try:
        if args.convert_kills:
            bags = work / "real_bags"
            bags.mkdir(exist_ok=True)
            for i, fmt in enumerate(("ros1", "mcap", "sqlite3")):
                name = f"rec_{i}" + (".bag" if fmt == "ros1" else "")
                if not (bags / name).exists():
                    write_bag(bags / name, fmt=fmt, duration_s=2.5, seed=i, **SMALL)
            convert = ["convert", str(bags), "--no-progress"]
            ref = work / "convert_ref.zarr"
            shutil.rmtree(ref, ignore_errors=True)
            ref_s = _run([*convert, "-o", str(ref)])
            c0 = _cpu_children_s()
            r = kill_cycles(
                "convert", convert, work / "convert_kill.zarr", ref, args.convert_kills, ref_s, rng
            )
            _print(
                "convert (3 recordings: ROS1, MCAP, ROS2 sqlite3)", r, ref_s, _cpu_children_s() - c0
            )
            failures += (
                len(r["invalid_after_kill"])
                + len(r["final_differences"])
                + len(r["completed_mismatch"])
            )
        if args.collect_kills:
            collect = [
                "collect",
                "--task",
                "builtin_pick_cube",
                "--episodes",
                str(args.collect_episodes),
                "--workers",
                "1",
                "--no-progress",
            ]
            ref = work / "collect_ref.zarr"
            shutil.rmtree(ref, ignore_errors=True)
            ref_s = _run([*collect, "-o", str(ref)])
            c0 = _cpu_children_s()
            r = kill_cycles(
                "collect", collect, work / "collect_kill.zarr", ref, args.collect_kills, ref_s, rng
            )
            _print(
                f"collect (builtin_pick_cube, {args.collect_episodes} episodes)",
                r,
                ref_s,
                _cpu_children_s() - c0,
            )
            failures += (
                len(r["invalid_after_kill"])
                + len(r["final_differences"])
                + len(r["completed_mismatch"])
            )
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}; failures: {failures}")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
