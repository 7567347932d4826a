"""Synthetic episodes with known geometry, for tests, benchmarks and smoke runs.

Each camera looks at a tilted floor plane with a box in front of it; depth is rendered
analytically (int16 mm, 0 beyond the plane's horizon), so PointMaps have a known ground truth.
"""

from __future__ import annotations

import numpy as np

from geohat_data.embodiment import Embodiment
from geohat_data.episode import CameraFrames, Episode

FETCH_K = np.array([[41.0939, 0.0, 64.0], [0.0, 41.0939, 64.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def synthetic_depth_mm(
    length: int, size: int, rng: np.random.Generator, phase: float
) -> np.ndarray:
    """(T, H, W) int16 depth in mm of a plane receding upwards plus a moving box."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)
    t = np.arange(length, dtype=np.float32)[:, None, None]
    # Plane: depth grows towards the top of the image and is invalid (0) past a horizon.
    rows_from_bottom = (size - v)[None] + 3.0 * np.sin(0.1 * t + phase)
    plane_m = 0.6 + 0.03 * rows_from_bottom
    plane_m = np.where(plane_m > 4.0, 0.0, plane_m)
    box = (np.abs(u - size / 2 - 10 * np.sin(0.05 * t + phase)) < size / 8) & (
        np.abs(v - size * 0.6) < size / 8
    )
    depth_m = np.where(box, 0.45 + 0.01 * np.cos(0.2 * t), plane_m)
    depth_mm = np.round(depth_m * 1000.0)
    holes = rng.random(depth_mm.shape) < 0.02  # sensor dropouts
    depth_mm[holes] = 0
    return depth_mm.astype(np.int16)


def synthetic_episode(
    embodiment: Embodiment,
    length: int,
    seed: int,
    cameras: tuple[str, ...] = ("head", "wrist"),
    size: int = 128,
    K: np.ndarray = FETCH_K,
) -> Episode:
    """A deterministic episode of `length` steps whose values depend on `seed`."""
    from geohat_data.geometry import pointmap_from_depth

    rng = np.random.default_rng(seed)
    frames = {}
    for i, cam in enumerate(cameras):
        depth = synthetic_depth_mm(length, size, rng, phase=seed + i)
        pointmap, valid = pointmap_from_depth(depth, K)
        base = rng.integers(0, 255, size=3)
        v, u = np.mgrid[0:size, 0:size]
        rgb = np.empty((length, size, size, 3), dtype=np.uint8)
        rgb[...] = (
            (
                base[None, None, None, :]
                + (u // 16 + v // 16)[None, :, :, None] * 20
                + np.arange(length)[:, None, None, None]
            )
            % 256
        ).astype(np.uint8)
        frames[cam] = CameraFrames(
            rgb=rgb, pointmap=pointmap, pointmap_valid=valid, intrinsic_cv=K.copy()
        )
    t = np.arange(length, dtype=np.float32)[:, None]
    state = (
        np.sin(0.05 * t + np.arange(embodiment.state_dim)[None] + seed)
        + 0.01 * rng.standard_normal((length, embodiment.state_dim))
    ).astype(np.float32)
    action = np.clip(rng.standard_normal((length, embodiment.action_dim)) * 0.5, -1, 1).astype(
        np.float32
    )
    return Episode(
        cameras=frames,
        state=state,
        action=action,
        meta={
            "source": "synthetic",
            "task": "synthetic",
            "seed": int(seed),
            "success_step": length - 1,
        },
    )
