"""Throughput of depth -> PointMap and per-patch statistics against a memory-copy baseline.

Run: ``.venv/bin/python bench/bench_pointmap.py [--frames 256] [--repeats 15]``.

The baseline is ``np.copyto`` of a float32 (frames, H, W, 3) array into a preallocated one, i.e.
the cost of just writing the PointMap once; the target is pointmap_from_depth (NumPy) within 3x.
"""

from __future__ import annotations

import os

# Single-threaded figures, comparable across machines: set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from geohat_data.crops import CROP_SIZE  # noqa: E402
from geohat_data.geometry import patch_statistics, pointmap_from_depth  # noqa: E402


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time in seconds over ``repeats`` calls (after one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--invalid", type=float, default=0.3, help="fraction of invalid pixels")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(1)

    n, s = args.frames, args.size
    rng = np.random.default_rng(0)
    depth = rng.integers(200, 2900, size=(n, s, s)).astype(np.int16)
    depth[rng.random(depth.shape) < args.invalid] = 0
    K = np.array([[41.0939, 0.0, 64.0], [0.0, 41.0939, 64.0], [0.0, 0.0, 1.0]])
    depth_t = torch.from_numpy(depth)
    K_t = torch.from_numpy(K)

    src = np.ones((n, s, s, 3), np.float32)
    dst = np.empty_like(src)
    t_copy = best_of(lambda: np.copyto(dst, src), args.repeats)
    t_np = best_of(lambda: pointmap_from_depth(depth, K), args.repeats)
    bufs = (np.empty((n, s, s, 3), np.float32), np.empty((n, s, s), bool))
    t_np_out = best_of(lambda: pointmap_from_depth(depth, K, out=bufs), args.repeats)
    t_th = best_of(lambda: pointmap_from_depth(depth_t, K_t), args.repeats)
    # The pure torch-ops kernel (what runs for autograd inputs or on an accelerator): depth in
    # metres that requires grad takes it.
    depth_m = (depth_t.to(torch.float32) / 1000.0).requires_grad_(True)
    t_th_ops = best_of(lambda: pointmap_from_depth(depth_m, K_t), args.repeats)

    pm, valid = pointmap_from_depth(depth, K)
    pm_t, valid_t = torch.from_numpy(pm), torch.from_numpy(valid)
    t_ps_np = best_of(lambda: patch_statistics(pm, valid, crop=CROP_SIZE), args.repeats)
    t_ps_th = best_of(lambda: patch_statistics(pm_t, valid_t, crop=CROP_SIZE), args.repeats)

    def fps(t: float) -> str:
        return f"{n / t:,.0f} frames/s ({t * 1e3:.2f} ms per batch)"

    print(
        f"batch: {n} frames of {s}x{s} int16 mm depth, {args.invalid:.0%} invalid; "
        f"best of {args.repeats}; OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}"
    )
    print(f"copy (np.copyto of ({n},{s},{s},3) float32): {fps(t_copy)}")
    print(
        f"pointmap_from_depth numpy: {fps(t_np)}, copy: {n / t_copy:,.0f} frames/s, "
        f"ratio pointmap/copy time = {t_np / t_copy:.2f} (target <= 3)"
    )
    print(
        f"pointmap_from_depth numpy, out= reused buffers: {fps(t_np_out)}, "
        f"ratio pointmap/copy time = {t_np_out / t_copy:.2f}"
    )
    print(
        f"pointmap_from_depth torch CPU tensors (shares the NumPy kernel): {fps(t_th)}, "
        f"ratio pointmap/copy time = {t_th / t_copy:.2f}"
    )
    print(
        f"pointmap_from_depth torch-ops kernel (autograd/accelerator path) on CPU: "
        f"{fps(t_th_ops)}, ratio = {t_th_ops / t_copy:.2f}"
    )
    print(f"patch_statistics numpy (crop {CROP_SIZE}, 81 patches): {fps(t_ps_np)}")
    print(f"patch_statistics torch CPU (crop {CROP_SIZE}, 81 patches): {fps(t_ps_th)}")


if __name__ == "__main__":
    main()
