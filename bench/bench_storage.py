"""Storage: bytes per step on disk for a recorded ManiSkill episode set, against the raw size,
against ManiSkill's own RecordEpisode h5 of the same episodes and against MS-HAB's ~52 KB per
step (RGB + depth of both cameras, gzip); plus the layout alternatives the choice was made from
(write MB/s, whole-store load time, random single-frame reads), all in one run.

    python bench/bench_storage.py [--episodes 4] [--steps 60] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from geohat_data.resources import pipelines_dir  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402

MSHAB_KB_PER_STEP = 52.0


def _disk(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _variant(base: dict, name: str, **changes) -> dict:
    layout = yaml.safe_load(yaml.safe_dump(base))
    layout["name"] = name
    for key, value in changes.items():
        group, array, field = key.split(".")
        layout[group][array][field] = value
    return layout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    from geohat_data.sources.maniskill_h5 import convert_h5
    from geohat_data.sources.record_demo import record_demo_episodes

    work = args.workdir or Path(tempfile.mkdtemp(prefix="geohat_bench_storage_"))
    try:
        t0 = time.perf_counter()
        h5 = record_demo_episodes(work / "rec", num_episodes=args.episodes, max_steps=args.steps)
        print(f"recorded {args.episodes} x {args.steps} steps with RecordEpisode in {time.perf_counter() - t0:.0f} s")
        chosen = work / "chosen.zarr"
        convert_h5(h5, chosen, task="bench", progress=False, keep_failed=True, truncate_at_success=False)
        store = open_store(chosen)
        steps = store.num_steps
        episodes = [store.load_episode(i) for i in range(store.num_episodes)]
        raw = sum(a.nbytes for e in episodes for c in e.cameras.values()
                  for a in (c.rgb, c.pointmap, c.pointmap_valid)) + sum(e.state.nbytes + e.action.nbytes for e in episodes)
        h5_bytes = h5.stat().st_size
        print(f"\nsteps {steps}; raw (RGB + float32 PointMap + mask of 2 cameras, state, action): "
              f"{raw / steps / 1000:.1f} KB/step")
        print(f"ManiSkill RecordEpisode h5 of the same episodes (all its cameras' RGB + depth, gzip): "
              f"{h5_bytes / steps / 1000:.1f} KB/step")

        base = yaml.safe_load((pipelines_dir() / "layouts" / "geohat_v1.yaml").read_text())
        naive_codecs = dict(base["codecs"])
        naive_codecs["plain_zstd4"] = {"blosc": {"cname": "zstd", "clevel": 3, "shuffle": "shuffle", "typesize": 4}}
        naive_codecs["plain_zstd1"] = {"blosc": {"cname": "zstd", "clevel": 3, "shuffle": "shuffle", "typesize": 1}}
        variants = [
            ("geohat_v1 (chosen): chunk 16, int16 planar delta", base),
            ("float32 PointMap + zstd, plain RGB zstd", dict(
                _variant(base, "naive", **{"camera_arrays.pointmap.codec": "plain_zstd4",
                                           "camera_arrays.rgb.codec": "plain_zstd1"}), codecs=naive_codecs)),
            ("chunk 1 frame, shards of 64", _variant(base, "c1s64", **{
                f"camera_arrays.{k}.{f}": v for k in ("rgb", "pointmap", "pointmap_valid")
                for f, v in (("chunk_steps", 1), ("shard_steps", 64))})),
            ("chunk 64 frames", _variant(base, "c64", **{
                f"camera_arrays.{k}.chunk_steps": 64 for k in ("rgb", "pointmap", "pointmap_valid")})),
        ]
        rng = np.random.default_rng(0)
        picks = rng.integers(0, steps, size=50)
        print(f"\n{'layout':48s} {'KB/step':>8s} {'vs raw':>7s} {'vs 52KB':>8s} {'write MB/s':>10s} "
              f"{'load s':>7s} {'1-frame ms':>10s}")
        for label, layout in variants:
            layout_path = work / f"{layout['name']}.yaml"
            layout_path.write_text(yaml.safe_dump(layout))
            out = work / f"{layout['name']}.zarr"
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            with EpisodeWriter(out, embodiment=store.embodiment, task="bench", source="bench",
                               cameras={c: {"height": 128, "width": 128} for c in store.cameras},
                               layout=str(layout_path)) as w:
                for ep in episodes:
                    w.append(ep)
            t_write = time.perf_counter() - t0
            data_bytes = _disk(out / "data")
            s = open_store(out)
            t0 = time.perf_counter()
            for key in s.arrays:
                s.read(key)
            t_load = time.perf_counter() - t0
            t0 = time.perf_counter()
            for t in picks.tolist():
                for cam in s.cameras:
                    s.arrays[f"{cam}/rgb"][t]
                    s.arrays[f"{cam}/pointmap"][t]
            t_frame = (time.perf_counter() - t0) / len(picks) * 1000
            kb = data_bytes / steps / 1000
            print(f"{label:48s} {kb:8.1f} {raw / data_bytes:6.1f}x {kb / MSHAB_KB_PER_STEP:7.2f}x "
                  f"{raw / 1e6 / t_write:10.1f} {t_load:7.2f} {t_frame:10.2f}")
        print(f"\ntarget: chosen layout <= {MSHAB_KB_PER_STEP:.0f} KB/step (MS-HAB, RGB + depth only) while storing PointMaps and masks")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
