"""A small synthetic store (32 px cameras, a few short episodes) for export tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geohat_data.embodiment import Embodiment
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import FETCH_K, synthetic_episode

SIZE = 32
SMALL_CAMERAS = {"head": {"height": SIZE, "width": SIZE}, "wrist": {"height": SIZE, "width": SIZE}}
LENGTHS = (5, 7, 4, 6, 8)


def synthetic_camera_poses(n: int, seed: int) -> dict[str, np.ndarray]:
    """Camera-to-base transforms (n, 4, 4) float32 (OpenCV axes): a head camera 1.1 m up looking
    forward and 30 degrees down, and a wrist camera that turns about its optical axis and moves
    forward by step."""
    # OpenCV camera (x right, y down, z forward) looking along the base's +x: columns are the
    # camera axes in base coordinates.
    forward = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    tilt = np.radians(30.0)
    down = np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(tilt), -np.sin(tilt)], [0.0, np.sin(tilt), np.cos(tilt)]]
    )
    head = np.eye(4)
    head[:3, :3] = forward @ down
    head[:3, 3] = [0.15, 0.0, 1.1]
    poses = {"head": np.repeat(head[None], n, axis=0)}
    wrist = np.repeat(np.eye(4)[None], n, axis=0)
    for t in range(n):
        a = 0.1 * t + seed
        roll = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])
        wrist[t, :3, :3] = forward @ roll
        wrist[t, :3, 3] = [0.5 + 0.01 * t, 0.05 * seed, 0.9]
    poses["wrist"] = wrist
    return {k: v.astype(np.float32) for k, v in poses.items()}


def small_store(
    path: Path, lengths: tuple[int, ...] = LENGTHS, size: int = SIZE, camera_poses: bool = False
) -> Path:
    """Episodes of `lengths` steps; the middle one without a success, the others succeed at
    their last step but one; intrinsics change over the steps of episode 1. `camera_poses`:
    with per-step camera poses (`synthetic_camera_poses`)."""
    emb = Embodiment.load("fetch_mshab")
    k = FETCH_K.copy()
    k[0, 2] = k[1, 2] = size / 2
    cams = {c: {"height": size, "width": size} for c in SMALL_CAMERAS}
    with EpisodeWriter(
        path, embodiment=emb, cameras=cams, task="t", source="sim", camera_poses=camera_poses
    ) as w:
        for i, n in enumerate(lengths):
            ep = synthetic_episode(emb, n, seed=i, size=size, K=k)
            if i == 1:
                ks = np.repeat(k[None], n, axis=0)
                ks[:, 0, 0] += np.arange(n, dtype=np.float32)
                ep.cameras["head"].intrinsic_cv = ks
            if camera_poses:
                for cam, pose in synthetic_camera_poses(n, i).items():
                    ep.cameras[cam].cam_pose_wrt_base = pose
            success = None if i == len(lengths) // 2 else n - 2
            ep.meta.update(
                source="sim",
                env_id="Synthetic-v0",
                env_kwargs={"obs_mode": "rgbd", "control_mode": "pd_joint_delta_pos"},
                task="t",
                success_step=success,
            )
            w.append(ep)
    return path
