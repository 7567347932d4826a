"""Writer throughput: MB/s of raw episode data appended with the layout's codecs.

Prints, per layout (default: geohat_v1 and geohat_v2, which adds a crc32c checksum to every
chunk), raw MB/s (uncompressed bytes of all arrays per wall second, commit included), steps/s,
CPU seconds, bytes on disk and the time to read every array back (checksums verified); the
layouts are run alternately (A B A B ...) and medians reported, with the ratio of each layout
to the first. Then, in the same run, a baseline of plain `np.save` of the same arrays,
uncompressed, to the same disk.

    python bench/bench_writer.py [--episodes 8] [--length 150] [--repeats 3]
                                 [--layouts geohat_v1,geohat_v2]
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
import zarr  # noqa: E402

from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}


def episode_bytes(ep) -> int:
    n = ep.state.nbytes + ep.action.nbytes
    for cam in ep.cameras.values():
        n += cam.rgb.nbytes + cam.pointmap.nbytes + cam.pointmap_valid.nbytes + 36 * ep.length
    return n


def write_once(path: Path, emb: Embodiment, eps: list, layout: str) -> dict[str, float]:
    """Wall / CPU seconds to write `eps` with `layout`, bytes on disk, seconds to read back."""
    from geohat_data.store.reader import all_arrays

    t0, c0 = time.perf_counter(), time.process_time()
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="bench", source="synthetic", layout=layout) as w:
        for ep in eps:
            w.append(ep)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    disk = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    t0, c0 = time.perf_counter(), time.process_time()
    for arr in all_arrays(zarr.open_group(str(path / "data"), mode="r")).values():
        arr[:]
    read, read_cpu = time.perf_counter() - t0, time.process_time() - c0
    shutil.rmtree(path)
    return {"wall": wall, "cpu": cpu, "disk": disk, "read": read, "read_cpu": read_cpu}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--length", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--layouts", default="geohat_v1,geohat_v2")
    args = parser.parse_args()
    layouts = args.layouts.split(",")
    emb = Embodiment.load("fetch_mshab")
    eps = [synthetic_episode(emb, args.length, seed=i) for i in range(args.episodes)]
    raw = sum(episode_bytes(e) for e in eps)
    steps = sum(e.length for e in eps)
    tmp = Path(tempfile.mkdtemp(prefix="geohat_bench_writer_"))
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in layouts}
    try:
        for _ in range(args.repeats):
            for name in layouts:  # alternated: A B A B
                runs[name].append(write_once(tmp / f"{name}.zarr", emb, eps, name))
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

    def med(name: str, key: str) -> float:
        return float(np.median([r[key] for r in runs[name]]))

    print(f"episodes {args.episodes} x {args.length} steps, raw {raw / 1e6:.1f} MB; "
          f"{args.repeats} alternating runs per layout, medians; load average {os.getloadavg()[0]:.2f}")
    base = layouts[0]
    for name in layouts:
        wall, cpu, disk, read, read_cpu = (
            med(name, k) for k in ("wall", "cpu", "disk", "read", "read_cpu")
        )
        ratio = "" if name == base else (
            f"  vs {base}: write x{wall / med(base, 'wall'):.3f} wall, x{cpu / med(base, 'cpu'):.3f} CPU, "
            f"read x{read / med(base, 'read'):.3f} wall, x{read_cpu / med(base, 'read_cpu'):.3f} CPU, bytes +{disk - med(base, 'disk'):.0f} "
            f"({(disk / med(base, 'disk') - 1) * 100:+.3f}%)"
        )
        print(f"EpisodeWriter {name}: {raw / 1e6 / wall:.1f} MB/s raw, {steps / wall:.0f} steps/s "
              f"({wall:.2f} s wall, {cpu:.2f} s CPU), on disk {disk / 1e6:.2f} MB "
              f"({disk / steps / 1000:.2f} KB/step), read back {read:.2f} s ({read_cpu:.2f} s CPU){ratio}")
    print(f"np.save baseline (uncompressed): {raw / 1e6 / dt_npy:.1f} MB/s ({dt_npy:.2f} s)")
    print(f"ratio writer ({base})/np.save = {dt_npy / med(base, 'wall'):.2f}")


if __name__ == "__main__":
    main()
