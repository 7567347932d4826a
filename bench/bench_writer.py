"""Writer throughput: MB/s of raw episode data appended with the layout's codecs.

Prints raw MB/s (uncompressed bytes of all arrays per wall second, commit included), steps/s,
and, in the same run, a baseline of plain `np.save` of the same arrays, uncompressed, to the same disk.

    python bench/bench_writer.py [--episodes 8] [--length 150]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}


def episode_bytes(ep) -> int:
    n = ep.state.nbytes + ep.action.nbytes
    for cam in ep.cameras.values():
        n += cam.rgb.nbytes + cam.pointmap.nbytes + cam.pointmap_valid.nbytes + 36 * ep.length
    return n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--length", type=int, default=150)
    args = parser.parse_args()
    emb = Embodiment.load("fetch_mshab")
    eps = [synthetic_episode(emb, args.length, seed=i) for i in range(args.episodes)]
    raw = sum(episode_bytes(e) for e in eps)
    steps = sum(e.length for e in eps)
    tmp = Path(tempfile.mkdtemp(prefix="geohat_bench_writer_"))
    try:
        t0 = time.perf_counter()
        with EpisodeWriter(tmp / "w.zarr", embodiment=emb, cameras=CAMERAS, task="bench", source="synthetic") as w:
            for ep in eps:
                w.append(ep)
        dt = time.perf_counter() - t0
        disk = sum(p.stat().st_size for p in (tmp / "w.zarr").rglob("*") if p.is_file())
        t0 = time.perf_counter()
        for i, ep in enumerate(eps):
            d = tmp / f"npy{i}"
            d.mkdir()
            for name, arr in (("state", ep.state), ("action", ep.action)):
                np.save(d / name, arr)
            for cam, f in ep.cameras.items():
                np.save(d / f"{cam}_rgb", f.rgb)
                np.save(d / f"{cam}_pm", f.pointmap)
                np.save(d / f"{cam}_valid", f.pointmap_valid)
        dt_npy = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"episodes {args.episodes} x {args.length} steps, raw {raw / 1e6:.1f} MB, on disk {disk / 1e6:.1f} MB "
          f"({disk / steps / 1000:.1f} KB/step)")
    print(f"EpisodeWriter: {raw / 1e6 / dt:.1f} MB/s raw, {steps / dt:.0f} steps/s ({dt:.2f} s)")
    print(f"np.save baseline (uncompressed): {raw / 1e6 / dt_npy:.1f} MB/s ({dt_npy:.2f} s)")
    print(f"ratio writer/np.save = {dt_npy / dt:.2f}")


if __name__ == "__main__":
    main()
