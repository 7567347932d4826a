"""The in-memory Episode record that every source (sim rollouts, ManiSkill h5, ROS bags) yields.

An Episode holds per-step arrays, already in dataset form (PointMaps, not depth), plus its
metadata. Only `store.writer.EpisodeWriter` turns Episodes into zarr; nothing else writes a store.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geohat_data.pose import rigid_transforms

CAMERA_NAMES = ("head", "wrist")


@dataclass
class CameraFrames:
    """One camera over an episode of T steps.

    rgb: (T, H, W, 3) uint8. pointmap: (T, H, W, 3) float32, XYZ in the camera's own OpenCV frame
    (x right, y down, z forward) multiplied by the PointMap scale, 0 where invalid.
    pointmap_valid: (T, H, W) bool. intrinsic_cv: (3, 3) or (T, 3, 3) float, pixels.
    cam_pose_wrt_base: (T, 4, 4) float, the camera-to-base transform of each step (p_base =
    R p_cam + t, metres, the same OpenCV camera axes), or None where the source does not know it.
    """

    rgb: np.ndarray
    pointmap: np.ndarray
    pointmap_valid: np.ndarray
    intrinsic_cv: np.ndarray
    cam_pose_wrt_base: np.ndarray | None = None

    def per_step_intrinsics(self) -> np.ndarray:
        """(T, 3, 3) float32, repeating a constant K."""
        k = np.asarray(self.intrinsic_cv, dtype=np.float32)
        if k.ndim == 2:
            k = np.broadcast_to(k, (self.rgb.shape[0], 3, 3))
        return np.ascontiguousarray(k)


@dataclass
class Episode:
    """A whole episode: observation t and the action executed right after it, for t < T."""

    cameras: dict[str, CameraFrames]
    state: np.ndarray  # (T, S) float32
    action: np.ndarray  # (T, A) float32
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.state.shape[0])

    def check(self, image_size: tuple[int, int] | dict[str, tuple[int, int]] | None = None) -> None:
        """Raise ValueError naming the array at fault if shapes, dtypes or lengths disagree.
        `image_size`: (H, W) every camera must have, or {camera: (H, W)}."""
        t = self.length
        if t == 0:
            raise ValueError("episode has no steps")
        if self.state.ndim != 2 or self.action.ndim != 2:
            raise ValueError(
                f"state must be (T, S) and action (T, A); got {self.state.shape}, {self.action.shape}"
            )
        if self.action.shape[0] != t:
            raise ValueError(f"action has {self.action.shape[0]} steps, state has {t}")
        for name, cam in self.cameras.items():
            if cam.rgb.dtype != np.uint8 or cam.rgb.ndim != 4 or cam.rgb.shape[-1] != 3:
                raise ValueError(
                    f"{name}/rgb must be (T, H, W, 3) uint8; got {cam.rgb.shape} {cam.rgb.dtype}"
                )
            h, w = cam.rgb.shape[1:3]
            want = image_size.get(name) if isinstance(image_size, dict) else image_size
            if want is not None and (h, w) != tuple(want):
                raise ValueError(f"{name}/rgb is {h}x{w}, the dataset stores {want[0]}x{want[1]}")
            if cam.pointmap.shape != (t, h, w, 3):
                raise ValueError(
                    f"{name}/pointmap must be {(t, h, w, 3)}; got {cam.pointmap.shape}"
                )
            if cam.pointmap_valid.shape != (t, h, w) or cam.pointmap_valid.dtype != np.bool_:
                raise ValueError(
                    f"{name}/pointmap_valid must be {(t, h, w)} bool; got "
                    f"{cam.pointmap_valid.shape} {cam.pointmap_valid.dtype}"
                )
            if cam.rgb.shape[0] != t:
                raise ValueError(f"{name}/rgb has {cam.rgb.shape[0]} steps, state has {t}")
            k = np.asarray(cam.intrinsic_cv)
            if k.shape not in ((3, 3), (t, 3, 3)):
                raise ValueError(
                    f"{name}/intrinsic_cv must be (3, 3) or ({t}, 3, 3); got {k.shape}"
                )
            if cam.cam_pose_wrt_base is not None:
                pose = np.asarray(cam.cam_pose_wrt_base)
                if pose.shape != (t, 4, 4):
                    raise ValueError(
                        f"{name}/cam_pose_wrt_base must be {(t, 4, 4)}; got {pose.shape}"
                    )
                if not np.all(np.isfinite(pose)):
                    raise ValueError(f"{name}/cam_pose_wrt_base has non-finite values")
                rigid = rigid_transforms(pose)
                if not rigid.all():
                    t_bad = int(np.argwhere(~rigid)[0, 0])
                    raise ValueError(
                        f"{name}/cam_pose_wrt_base at step {t_bad} is not a rigid transform"
                    )
        for key, arr in (("state", self.state), ("action", self.action)):
            if not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                raise ValueError(f"{key} has a non-finite value at step {bad[0]}, dim {bad[1]}")
