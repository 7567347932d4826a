"""Export: throughput (steps/s, wall and CPU seconds) and size on disk of each export format
against the zarr store it reads, on a synthetic store (two 128x128 cameras, Fetch embodiment).
The baseline is reading the same episodes from the store (what every export does first).

    python bench/bench_export.py [--episodes 6] [--steps 40] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.export import ExportError, export_store  # noqa: E402
from geohat_data.export.common import ExportPlan, dir_bytes  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}
VARIANTS = [
    ("diffusion_policy", "diffusion_policy", "dp.zarr", {}),
    ("robomimic", "robomimic", "rm.hdf5", {}),
    ("robomimic next_obs copied", "robomimic", "rm_copy.hdf5", {"next_obs": "copy"}),
    ("lerobot (h264 4:4:4, FFV1)", "lerobot", "lr_h264", {}),
    ("lerobot depth HEVC lossless", "lerobot", "lr_hevc", {"depth_codec": "hevc"}),
    ("lerobot AV1 4:2:0 crf 30", "lerobot", "lr_av1", {"video_codec": "av1"}),
    ("lerobot --pointmaps", "lerobot", "lr_pm", {"pointmaps": True}),
    ("mcap (zstd chunks)", "mcap", "out.mcap", {}),
    ("mcap --point-stride 2", "mcap", "out_s2.mcap", {"point_stride": 2}),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="geohat_bench_export_"))
    try:
        emb = Embodiment.load("fetch_mshab")
        path = work / "store.zarr"
        with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="b", source="sim") as w:
            for s in range(args.episodes):
                w.append(synthetic_episode(emb, args.steps, seed=s))
        store = open_store(path)
        steps = store.num_steps
        store_bytes = dir_bytes(path)
        raw = sum(a.dtype.itemsize * a.size // a.shape[0] for a in store.arrays.values())
        print(
            f"store: {args.episodes} episodes x {args.steps} steps = {steps} steps, "
            f"{store_bytes / steps / 1024:.1f} KiB/step on disk, raw arrays {raw / 1024:.1f} "
            "KiB/step"
        )
        # Baseline: read every episode (all cameras) from the store.
        plan = ExportPlan(store, list(range(store.num_episodes)), store.cameras, progress=False)
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in plan.iter_episodes("read"):
            pass
        read_wall, read_cpu = time.perf_counter() - wall, time.process_time() - cpu
        print(
            f"{'format':<27} {'steps/s':>8} {'wall s':>7} {'CPU s':>6} {'KiB/step':>9} "
            f"{'x store size':>12}"
        )
        print(
            f"{'read the store (baseline)':<27} {steps / read_wall:8.0f} {read_wall:7.2f} "
            f"{read_cpu:6.2f} {store_bytes / steps / 1024:9.1f} {1.0:12.2f}"
        )
        for label, fmt, name, options in VARIANTS:
            try:
                report = export_store(store, fmt, work / name, progress=False, options=options)
            except ExportError as exc:  # e.g. the [export] extra is not installed
                print(f"{label:<27} skipped: {exc}")
                continue
            print(
                f"{label:<27} {steps / report.seconds:8.0f} {report.seconds:7.2f} "
                f"{report.cpu_seconds:6.2f} {report.bytes / steps / 1024:9.1f} "
                f"{report.bytes / store_bytes:12.2f}"
            )
        # The way back: import the default LeRobot export into a new store.
        if (work / "lr_h264").is_dir():
            from geohat_data.sources.lerobot import import_lerobot

            back = import_lerobot(work / "lr_h264", work / "back.zarr", progress=False)
            print(
                f"{'import lerobot (h264)':<27} {steps / back.seconds:8.0f} {back.seconds:7.2f} "
                f"{back.cpu_seconds:6.2f} {dir_bytes(work / 'back.zarr') / steps / 1024:9.1f} "
                f"{dir_bytes(work / 'back.zarr') / store_bytes:12.2f}"
            )
        print(f"load average {os.getloadavg()[0]:.1f}")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
