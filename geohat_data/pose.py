"""Rigid-body poses and unit quaternions on numpy arrays, vectorized over any leading axes.

Conventions (ManiSkill's and MS-HAB's): a quaternion is (..., 4) `w, x, y, z`; a pose is
(..., 7) `x, y, z` (m) then the quaternion; `pose_mul(a, b)` is a * b (b's frame expressed in a's
parent frame). Components are written out instead of calling np.cross / np.einsum: on the
small (num_envs, 3) arrays of a control step that is several times faster.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geohat_data.arrays import to_numpy

_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse of a unit quaternion)."""
    return q * _CONJ


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """q or -q (the same rotation), whichever has w >= 0: one hemisphere keeps a recorded
    orientation continuous for learning."""
    return np.where(q[..., :1] < 0, -q, q)


def quat_slerp(a: np.ndarray, b: np.ndarray, w: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (..., 4) from a (w = 0) to b (w = 1)
    along the shorter arc (b or -b, the same rotation): constant angular speed in w."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin = np.sin(theta)
    # Nearly equal rotations: sin(theta) -> 0, and the weights tend to the linear ones.
    near = sin < 1e-9
    safe = np.where(near, 1.0, sin)
    wa = np.where(near, 1.0 - w, np.sin((1.0 - w) * theta) / safe)
    wb = np.where(near, w, np.sin(w * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of (..., 3) vectors."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors v (..., 3) rotated by unit quaternions q (..., 4)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def quat_axis(q: np.ndarray, axis: int) -> np.ndarray:
    """The rotated unit `axis` (0 = x, 1 = y, 2 = z) of quaternions q (..., 4)."""
    e = np.zeros((*q.shape[:-1], 3))
    e[..., axis] = 1.0
    return quat_rotate(q, e)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of unit quaternions (..., 4)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions w, x, y, z (w >= 0).

    The largest of the four diagonal combinations picks the formula, so no branch divides by a
    small number (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cand = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    pick = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, pick[..., None], -1)[..., 0], 1e-300)) * 2
    d21, d02, d10 = (
        r[..., 2, 1] - r[..., 1, 2],
        r[..., 0, 2] - r[..., 2, 0],
        r[..., 1, 0] - r[..., 0, 1],
    )
    s21, s02, s10 = (
        r[..., 2, 1] + r[..., 1, 2],
        r[..., 0, 2] + r[..., 2, 0],
        r[..., 1, 0] + r[..., 0, 1],
    )
    q = np.select(
        [c[..., None] for c in (pick == 0, pick == 1, pick == 2, pick == 3)],
        [
            np.stack([s / 4, d21 / s, d02 / s, d10 / s], -1),
            np.stack([d21 / s, s / 4, s10 / s, s02 / s], -1),
            np.stack([d02 / s, s10 / s, s / 4, s21 / s], -1),
            np.stack([d10 / s, s02 / s, s21 / s, s / 4], -1),
        ],
    )
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """(..., 4, 4) homogeneous transforms of poses (..., 7)."""
    t = np.zeros((*pose.shape[:-1], 4, 4))
    t[..., :3, :3] = quat_to_matrix(pose[..., 3:7])
    t[..., :3, 3] = pose[..., :3]
    t[..., 3, 3] = 1.0
    return t


def pose_inv(pose: np.ndarray) -> np.ndarray:
    q_inv = quat_conj(pose[..., 3:])
    return np.concatenate([-quat_rotate(q_inv, pose[..., :3]), q_inv], axis=-1)


def pose_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.concatenate(
        [a[..., :3] + quat_rotate(a[..., 3:], b[..., :3]), quat_mul(a[..., 3:], b[..., 3:])],
        axis=-1,
    )


def transform_points(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points p (..., 3) given in the pose's frame, in its parent frame."""
    return pose[..., :3] + quat_rotate(pose[..., 3:], p)


def rotation_log(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad) of one 3x3 rotation matrix."""
    c = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(c)
    if angle < 1e-7:
        return np.zeros(3)
    if angle > np.pi - 1e-4:
        w, v = np.linalg.eigh((r + r.T) / 2)
        return v[:, np.argmax(w)] * angle
    vec = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return vec * angle / (2 * np.sin(angle))


def quat_yaw(q: np.ndarray) -> np.ndarray:
    """(...,) yaw in rad (rotation about z of the z-y-x Euler angles) of (..., 4) wxyz quaternions."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) in rad wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def pose_array(pose: Any) -> np.ndarray:
    """(b, 7) float64 of a batched ManiSkill Pose (its `raw_pose`) or any (b, 7) array-like."""
    raw = getattr(pose, "raw_pose", pose)
    return to_numpy(raw).astype(np.float64).reshape(-1, 7)


def camera_pose_wrt_base(extrinsic_cv: np.ndarray, base_pose_world: np.ndarray) -> np.ndarray:
    """(..., 4, 4) float64 camera-to-base transforms (OpenCV camera axes) from ManiSkill's
    world-to-camera `extrinsic_cv` (..., 3, 4) and the base-to-world transforms (..., 4, 4)."""
    ext = np.asarray(extrinsic_cv, dtype=np.float64)
    world_to_cam = np.zeros((*ext.shape[:-2], 4, 4))
    world_to_cam[..., :3, :] = ext
    world_to_cam[..., 3, 3] = 1.0
    cam_to_world = np.linalg.inv(world_to_cam)
    return np.linalg.inv(np.asarray(base_pose_world, dtype=np.float64)) @ cam_to_world


def rigid_transforms(pose: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """(T,) bool of (T, 4, 4) transforms: True where a step is rigid (finite, last row
    (0, 0, 0, 1), a rotation block with |R R^T - I| <= tol and det > 0)."""
    pose = np.asarray(pose, dtype=np.float64)
    r = pose[:, :3, :3]
    ortho = np.abs(r @ np.swapaxes(r, 1, 2) - np.eye(3)).max(axis=(1, 2))
    last_row = np.abs(pose[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    return (ortho <= tol) & (np.linalg.det(r) > 0) & (last_row <= 1e-6)
