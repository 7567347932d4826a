"""Two cores for one training run: 2 intra-op threads in one process against 2 DDP processes
(gloo, one thread each), both at the same effective batch, beside the 1-thread baseline.

Run: ``.venv/bin/python bench/bench_train_parallel.py [--store PATH] [--batch 64] [--steps 60]
[--repeat 2] [--config geohat_cpu_tiny]``.

Every row is a real `geohat-data train` in a subprocess (in-RAM cache, no loader workers), so
what is measured is what a user gets from ``--devices 2 --accelerator cpu --strategy ddp``:

- 1 thread: one process, ``OMP_NUM_THREADS=1``, batch B (the baseline).
- 2 threads: one process, ``OMP_NUM_THREADS=2``, batch B.
- 2 DDP: two processes on one host, one thread each, B / 2 per rank (the same B samples per
  optimizer step: every rank reads its own batches, gradients all-reduced with gloo).

The rows alternate (A B C A B C ...) because this machine is shared; each figure is the median
over --repeat runs of the training steps' samples/s (the first step left out, as train() times
it), with the wall and CPU seconds of the whole command (start-up, cache build, the final
validation) and the load average before each run. Without --store a synthetic store is written.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

ROWS = {
    "1 thread": {"threads": 1, "devices": 1},
    "2 threads": {"threads": 2, "devices": 1},
    "2 DDP (gloo)": {"threads": 1, "devices": 2},
}


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_row(
    store: Path, out: Path, config: str, batch: int, steps: int, threads: int, devices: int
) -> dict[str, float]:
    """One `geohat-data train` of `steps` steps; samples/s, wall s and CPU s of the command."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "train", "--dataset", str(store),
        "--config", config, "--out", str(out), "--max-steps", str(steps),
        "--batch-size", str(batch // devices), "--num-workers", "0", "--cache", "ram",
        "--no-progress", "--accelerator", "cpu", "--devices", str(devices),
        "--strategy", "ddp" if devices > 1 else "auto",
    ]  # fmt: skip
    env = dict(
        os.environ,
        PYTHONPATH=str(REPO),
        OMP_NUM_THREADS=str(threads),
        MKL_NUM_THREADS=str(threads),
        LP_NUM_THREADS="1",
    )
    load = os.getloadavg()[0]
    cpu0, t0 = _children_cpu_s(), time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "train_summary.json").read_text())
    return {
        "samples_per_s": float(summary["samples_per_s"]),
        "devices": float(summary["devices"]),
        "wall_s": wall,
        "cpu_s": cpu,
        "load": load,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None, help="Existing store (default: synthetic).")
    ap.add_argument("--config", default="geohat_cpu_tiny")
    ap.add_argument("--batch", type=int, default=64, help="Samples per optimizer step, all ranks.")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=8, help="Synthetic store: episodes.")
    args = ap.parse_args()
    if args.batch % 2:
        ap.error("--batch must be even (the DDP row splits it over 2 ranks)")

    tmp = tempfile.TemporaryDirectory()
    store = args.store
    if store is None:
        from bench.bench_train import build_store

        store = Path(tmp.name) / "bench_train.zarr"
        build_store(store, args.episodes, 100)
    print(
        f"store {store}; config {args.config}; {args.batch} samples per step; {args.steps} steps "
        f"per run; {args.repeat} runs per row, alternating; {os.cpu_count()} CPUs"
    )
    results: dict[str, list[dict[str, float]]] = {name: [] for name in ROWS}
    for r in range(args.repeat):
        for name, row in ROWS.items():
            res = run_row(store, Path(tmp.name) / "run", args.config, args.batch, args.steps, **row)
            results[name].append(res)
            print(
                f"  run {r + 1} {name:<13} {res['samples_per_s']:7.1f} samples/s  "
                f"wall {res['wall_s']:6.1f} s  cpu {res['cpu_s']:6.1f} s  load {res['load']:.2f}"
            )

    base = statistics.median(x["samples_per_s"] for x in results["1 thread"])
    print()
    print(
        f"{'row':<14} | {'samples/s':>9} | {'x 1 thread':>10} | {'wall s':>7} | {'cpu s':>7} | "
        f"{'load':>5}"
    )
    print("-" * 68)
    for name, runs in results.items():
        sps = statistics.median(x["samples_per_s"] for x in runs)
        wall = statistics.median(x["wall_s"] for x in runs)
        cpu = statistics.median(x["cpu_s"] for x in runs)
        load = statistics.median(x["load"] for x in runs)
        print(
            f"{name:<14} | {sps:>9.1f} | {sps / base:>9.2f}x | {wall:>7.1f} | {cpu:>7.1f} | "
            f"{load:>5.2f}"
        )
    print(
        "\nsamples/s of the training steps (medians); wall and CPU seconds of the whole command, "
        "start-up and final validation included."
    )


if __name__ == "__main__":
    main()
