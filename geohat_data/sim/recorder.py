"""Raw ManiSkill observations -> the per-step arrays of an Episode (where a sim frame is made).

A `FrameRecorder` keeps one buffer per parallel env: RGB, int16 depth and intrinsics of the
mapped cameras, the state vector, the executed action and the success flag. `finish(i, k)`
turns env i's buffer into an Episode holding steps 0..k, converting depth to PointMaps once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geohat_data.arrays import to_numpy
from geohat_data.embodiment import DERIVED_EXTRAS
from geohat_data.episode import CameraFrames, Episode
from geohat_data.geometry import MAX_DEPTH_M, POINTMAP_SCALE, pointmap_from_depth
from geohat_data.pose import camera_pose_wrt_base
from geohat_data.robots import fetch


def state_from_obs(obs: dict[str, Any], terms: list[str], extras: list[str]) -> np.ndarray:
    """(num_envs, S) float32: `terms` (qpos, qvel from obs["agent"], others from obs["extra"])
    then the privileged `extras` from obs["extra"] (or derived from another of its terms,
    embodiment.DERIVED_EXTRAS), each flattened per env."""
    parts = []
    for term in [*terms, *extras]:
        if term in ("qpos", "qvel"):
            x = to_numpy(obs["agent"][term])
            # ManiSkill's full Fetch qpos / qvel start with the virtual base joints, which
            # MS-HAB drops from what it records.
            if x.shape[-1] == fetch.DOF:
                x = x[..., fetch.NUM_VIRTUAL_JOINTS :]
        else:
            extra = obs.get("extra", {})
            source, derive = DERIVED_EXTRAS.get(term, (term, None))
            if term not in extra and source not in extra:
                raise KeyError(f"observation has no extra/{source} (has: {sorted(extra)})")
            x = to_numpy(extra[term]) if term in extra else derive(to_numpy(extra[source]))
        parts.append(x.reshape(x.shape[0], -1).astype(np.float32))
    return np.concatenate(parts, axis=1)


def base_pose_matrices(env: Any) -> np.ndarray:
    """(num_envs, 4, 4) base_link-to-world transforms of the env's robot, now."""
    from geohat_data.pose import pose_array, pose_to_matrix

    agent = getattr(env, "unwrapped", env).agent
    return pose_to_matrix(pose_array(agent.base_link.pose))


@dataclass
class _Buffer:
    rgb: dict[str, list[np.ndarray]] = field(default_factory=dict)
    depth: dict[str, list[np.ndarray]] = field(default_factory=dict)
    K: dict[str, list[np.ndarray]] = field(default_factory=dict)
    pose: dict[str, list[np.ndarray]] = field(default_factory=dict)
    state: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)


class FrameRecorder:
    """Per-env buffers of what GeoHAT needs from each step.

    cameras: recorded sensor uid -> dataset camera name (e.g. {"fetch_head": "head"}).
    """

    def __init__(
        self,
        num_envs: int,
        cameras: dict[str, str],
        state_terms: list[str],
        privileged_extras: list[str],
        *,
        pointmap_scale: float = POINTMAP_SCALE,
        max_depth_m: float = MAX_DEPTH_M,
    ) -> None:
        self.cameras = dict(cameras)
        self.state_terms = list(state_terms)
        self.extras = list(privileged_extras)
        self.scale = pointmap_scale
        self.max_depth_m = max_depth_m
        self.buffers = [_Buffer() for _ in range(num_envs)]

    def clear(self, env_ids: np.ndarray | list[int]) -> None:
        for i in env_ids:
            self.buffers[int(i)] = _Buffer()

    def length(self, i: int) -> int:
        return len(self.buffers[i].action)

    def observe(
        self,
        obs: dict[str, Any],
        env_ids: np.ndarray | list[int],
        base_pose_world: np.ndarray | None = None,
    ) -> None:
        """Record observation t of the given envs (before their action t). `base_pose_world`:
        (num_envs, 4, 4) robot base-to-world transforms; with it each camera's pose in the base
        frame is recorded too (from the camera's world-to-camera `extrinsic_cv`)."""
        state = state_from_obs(obs, self.state_terms, self.extras)
        sensors = obs["sensor_data"]
        params = obs["sensor_param"]
        images = {}
        for uid in self.cameras:
            if uid not in sensors:
                raise KeyError(f"observation has no sensor_data/{uid} (has: {sorted(sensors)})")
            pose = None
            if base_pose_world is not None:
                pose = camera_pose_wrt_base(to_numpy(params[uid]["extrinsic_cv"]), base_pose_world)
            images[uid] = (
                to_numpy(sensors[uid]["rgb"]),
                to_numpy(sensors[uid]["depth"]),
                to_numpy(params[uid]["intrinsic_cv"]),
                pose,
            )
        for i in env_ids:
            i = int(i)
            buf = self.buffers[i]
            buf.state.append(state[i])
            for uid, name in self.cameras.items():
                rgb, depth, K, pose = images[uid]
                buf.rgb.setdefault(name, []).append(rgb[i])
                buf.depth.setdefault(name, []).append(
                    depth[i, ..., 0] if depth.ndim == 4 else depth[i]
                )
                buf.K.setdefault(name, []).append(K[i])
                if pose is not None:
                    buf.pose.setdefault(name, []).append(pose[i])

    def act(
        self, actions: np.ndarray, success: np.ndarray, env_ids: np.ndarray | list[int]
    ) -> None:
        """Record the executed action t and whether the step it led to succeeded."""
        for i in env_ids:
            i = int(i)
            self.buffers[i].action.append(actions[i].astype(np.float32))
            self.buffers[i].success.append(bool(success[i]))

    def first_success(self, i: int) -> int | None:
        flags = self.buffers[i].success
        return flags.index(True) if True in flags else None

    def finish(self, i: int, last_step: int, meta: dict[str, Any]) -> Episode:
        """Env i's steps 0..last_step as an Episode (depth -> PointMap here, once)."""
        buf = self.buffers[i]
        n = last_step + 1
        cams = {}
        for name in self.cameras.values():
            depth = np.stack(buf.depth[name][:n])
            K = np.stack(buf.K[name][:n]).astype(np.float32)
            pointmap, valid = pointmap_from_depth(
                depth, K, scale=self.scale, max_depth_m=self.max_depth_m
            )
            poses = buf.pose.get(name, [])
            if poses and len(poses) < n:
                raise ValueError(f"camera {name}: poses recorded for {len(poses)} of {n} steps")
            cams[name] = CameraFrames(
                rgb=np.ascontiguousarray(np.stack(buf.rgb[name][:n]).astype(np.uint8)),
                pointmap=pointmap,
                pointmap_valid=valid,
                intrinsic_cv=K,
                cam_pose_wrt_base=np.stack(poses[:n]).astype(np.float32) if poses else None,
            )
        return Episode(
            cameras=cams,
            state=np.stack(buf.state[:n]).astype(np.float32),
            action=np.stack(buf.action[:n]).astype(np.float32),
            meta=meta,
        )
