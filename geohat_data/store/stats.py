"""Normalization statistics: per-dimension state/action figures and PointMap figures over valid
pixels only.

PointMap statistics are built from per-episode accumulators (counts, sums, extrema and a fixed
histogram per axis) stored beside each committed episode, so they merge exactly and never need
the images re-read. State/action statistics are computed from the in-memory low-dim arrays.
"""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = (0.01, 0.02, 0.05, 0.25, 0.5, 0.75, 0.95, 0.98, 0.99)
# Scaled PointMap coordinates stay within +-0.6 * tan(half fov) (3 m * 0.2); +-1.5 covers any
# camera with a horizontal fov under ~136 deg. Bin width 0.002 scaled = 1 cm real.
POINTMAP_HIST_RANGE = (-1.5, 1.5)
POINTMAP_HIST_BINS = 1500


_ACC_BLOCK_PIXELS = 1 << 17  # ~1.5 MB of float32 points: temporaries stay in cache


def pointmap_accumulator(pointmap: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """Mergeable summary of one episode's valid points: count, moments (3, 4) = per axis
    [sum, sum of squares, min, max], histogram (3, bins). Two flags come with it for the
    writer's checks in the same pass: `finite` (every valid point is finite; a block holding a
    NaN or inf adds nothing to the histogram) and `invalid_nonzero` (some invalid pixel is not
    all zero)."""
    # Blocks of pixels, not the whole episode at once: whole-episode temporaries (tens of MB
    # each) are fresh pages on every call and made this ~4x slower (bench/bench_bags.py).
    # Per block, (3, n) rows: per-axis reductions over contiguous rows are several times faster
    # than axis-0 reductions of an (n, 3) array; np.compress gathers ~6x faster than boolean
    # indexing.
    flat = np.asarray(pointmap).reshape(-1, 3)
    flat_valid = np.asarray(valid).reshape(-1)
    moments = np.zeros((3, 4), dtype=np.float64)
    moments[:, 2] = np.inf
    moments[:, 3] = -np.inf
    hist = np.zeros(3 * POINTMAP_HIST_BINS, dtype=np.int64)
    lo, hi = POINTMAP_HIST_RANGE
    bins_per_unit = np.float32(POINTMAP_HIST_BINS / (hi - lo))
    # One bincount over the three axes' bins laid end to end.
    axis_offset = (np.arange(3, dtype=np.intp) * POINTMAP_HIST_BINS)[:, None]
    count, finite, invalid_nonzero = 0, True, False
    for s in range(0, flat.shape[0], _ACC_BLOCK_PIXELS):
        block = slice(s, s + _ACC_BLOCK_PIXELS)
        block_valid = flat_valid[block]
        if not invalid_nonzero:
            invalid_nonzero = bool(np.compress(~block_valid, flat[block], axis=0).any())
        picked = np.compress(block_valid, flat[block], axis=0)
        pts = np.ascontiguousarray(picked.T, dtype=np.float32)
        if not pts.shape[1]:
            continue
        count += pts.shape[1]
        # Sums accumulate in float64 (an episode has millions of points); the rest stays float32.
        moments[:, 0] += pts.sum(axis=1, dtype=np.float64)
        moments[:, 1] += np.einsum("ij,ij->i", pts, pts, dtype=np.float64)
        block_min, block_max = pts.min(axis=1), pts.max(axis=1)
        np.minimum(moments[:, 2], block_min, out=moments[:, 2])
        np.maximum(moments[:, 3], block_max, out=moments[:, 3])
        if not (np.isfinite(block_min).all() and np.isfinite(block_max).all()):
            finite = False  # NaN propagates through min/max; NaN bins would be garbage
            continue
        pts -= np.float32(lo)
        pts *= bins_per_unit
        np.clip(pts, 0, POINTMAP_HIST_BINS - 1, out=pts)
        idx = pts.astype(np.intp)
        idx += axis_offset
        hist += np.bincount(idx.ravel(), minlength=3 * POINTMAP_HIST_BINS)
    return {
        "count": np.int64(count),
        "moments": moments,
        "hist": hist.reshape(3, -1),
        "finite": finite,
        "invalid_nonzero": invalid_nonzero,
    }


def _hist_quantiles(hist: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """(3, len(qs)) quantiles from (3, bins) histograms, linear within a bin."""
    lo, hi = POINTMAP_HIST_RANGE
    width = (hi - lo) / hist.shape[1]
    out = np.zeros((hist.shape[0], len(qs)))
    for axis in range(hist.shape[0]):
        cum = np.cumsum(hist[axis])
        total = cum[-1]
        if total == 0:
            continue
        for j, q in enumerate(qs):
            target = q * total
            b = int(np.searchsorted(cum, target, side="left"))
            b = min(b, len(cum) - 1)
            before = cum[b - 1] if b > 0 else 0
            inside = hist[axis, b]
            frac = (target - before) / inside if inside else 0.0
            out[axis, j] = lo + (b + frac) * width
    return out


def pointmap_stats(count: np.ndarray, moments: np.ndarray, hist: np.ndarray) -> dict[str, Any]:
    """Combine per-episode accumulators (E,), (E, 3, 4), (E, 3, bins) into one camera's figures."""
    n = int(np.sum(count))
    if n == 0:
        return {"count": 0}
    s = moments[:, :, 0].sum(axis=0)
    ss = moments[:, :, 1].sum(axis=0)
    mean = s / n
    var = np.maximum(ss / n - mean**2, 0.0)
    qs = _hist_quantiles(hist.sum(axis=0), QUANTILES)
    return {
        "count": n,
        "min": moments[:, :, 2].min(axis=0).tolist(),
        "max": moments[:, :, 3].max(axis=0).tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "quantiles": {f"q{q:g}": qs[:, j].tolist() for j, q in enumerate(QUANTILES)},
        "quantile_resolution": (POINTMAP_HIST_RANGE[1] - POINTMAP_HIST_RANGE[0])
        / POINTMAP_HIST_BINS,
    }


def lowdim_stats(x: np.ndarray) -> dict[str, Any]:
    """Per-dimension min/max/mean/std/quantiles of a (T, D) array."""
    if x.shape[0] == 0:
        return {"count": 0}
    x64 = x.astype(np.float64)
    qs = np.quantile(x64, QUANTILES, axis=0)
    return {
        "count": int(x.shape[0]),
        "min": x64.min(axis=0).tolist(),
        "max": x64.max(axis=0).tolist(),
        "mean": x64.mean(axis=0).tolist(),
        "std": x64.std(axis=0).tolist(),
        "quantiles": {f"q{q:g}": qs[j].tolist() for j, q in enumerate(QUANTILES)},
    }


def dataset_stats(
    state: np.ndarray,
    action: np.ndarray,
    pointmap_acc: dict[str, dict[str, np.ndarray]],
    num_episodes: int,
) -> dict[str, Any]:
    """The `stats` root attribute: what GeoHATDataset normalizes with."""
    return {
        "num_episodes": int(num_episodes),
        "num_steps": int(state.shape[0]),
        "state": lowdim_stats(state),
        "action": lowdim_stats(action),
        "pointmap": {
            cam: pointmap_stats(acc["count"], acc["moments"], acc["hist"])
            for cam, acc in pointmap_acc.items()
        },
    }
