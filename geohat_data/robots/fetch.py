"""Every Fetch fact the project relies on, in one place: ManiSkill's joint order with its three
virtual base joints, the rest keyframe, arm and body joints, the `pd_joint_delta_pos` action
layout and controller bounds, head geometry, the cameras, and the base / TCP kinematics that
turn what ManiSkill records into MS-HAB's base-frame terms.

The values are ManiSkill 3.0.1's (mani_skill/agents/robots/fetch/fetch.py and fetch.urdf);
tests/test_robots_fetch.py checks them against ManiSkill's Fetch class.
"""

from __future__ import annotations

import numpy as np

from geohat_data.pose import (
    quat_canonical,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate,
)

# ManiSkill's active joint order (`agent.robot.get_active_joints()`): qpos / qvel have 15 dims,
# the first three a virtual x / y / yaw chain that moves the base. MS-HAB drops those three from
# what it records (agent/qpos, agent/qvel: 12 dims).
JOINT_NAMES = (
    "root_x_axis_joint",
    "root_y_axis_joint",
    "root_z_rotation_joint",
    "torso_lift_joint",
    "head_pan_joint",
    "shoulder_pan_joint",
    "head_tilt_joint",
    "shoulder_lift_joint",
    "upperarm_roll_joint",
    "elbow_flex_joint",
    "forearm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
    "r_gripper_finger_joint",
    "l_gripper_finger_joint",
)
DOF = len(JOINT_NAMES)
VIRTUAL_BASE_JOINTS = JOINT_NAMES[:3]
NUM_VIRTUAL_JOINTS = len(VIRTUAL_BASE_JOINTS)
# The joints MS-HAB records (and the dataset's qpos_* / qvel_* names follow).
RECORDED_JOINT_NAMES = JOINT_NAMES[NUM_VIRTUAL_JOINTS:]
R_FINGER = JOINT_NAMES.index("r_gripper_finger_joint")
L_FINGER = JOINT_NAMES.index("l_gripper_finger_joint")

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "upperarm_roll_joint",
    "elbow_flex_joint",
    "forearm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
)
BODY_JOINTS = ("head_pan_joint", "head_tilt_joint", "torso_lift_joint")
# The `rest` keyframe (JOINT_NAMES order): arm folded, torso up 0.386 m.
REST_QPOS = np.array(
    [0, 0, 0, 0.386, 0, -0.370, 0.562, -1.032, 0.695, 0.955, -0.1, 2.077, 0, 0.015, 0.015]
)

# pd_joint_delta_pos: 13 normalized dims in [-1, 1] = arm 7 (joint deltas), gripper 1 (absolute
# finger target, -1 closed .. +1 open), body 3 (head_pan, head_tilt, torso_lift deltas), base 2
# (forward velocity, yaw rate).
CONTROL_MODE = "pd_joint_delta_pos"
ACTION_DIM = 13
GRIPPER_ACTION_DIM = 7
HEAD_ACTION_DIMS = (8, 9)
ARM_DELTA = 0.1  # rad per unit arm action
BODY_DELTA = 0.1  # rad (m for the torso) per unit body action
BASE_V_MAX = 1.0  # m/s per unit forward action
BASE_W_MAX = 3.14  # rad/s per unit yaw action
CONTROL_DT = 0.05  # s per control step (20 Hz)

# Head geometry from fetch.urdf (m): the head_pan joint in the torso_lift_link frame, the
# head_tilt joint in the head_pan_link frame.
HEAD_PAN_IN_TORSO = np.array([0.053125, 0.0, 0.603001])
HEAD_TILT_IN_PAN = np.array([0.14253, 0.0, 0.057999])
HEAD_PAN_LIMIT = 1.57
HEAD_TILT_LIMITS = (-0.76, 1.45)

# The two RGB-D cameras (128x128, fov 2 rad) as the dataset names them.
CAMERAS = {"fetch_head": "head", "fetch_hand": "wrist"}


def base_pose_world(root_pose: np.ndarray, qpos_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World pose of `base_link`: the articulation root pose composed with the virtual x / y
    prismatic and yaw joints (qpos[0:3]; their URDF origins are identity).

    root_pose: (T, 7) p + wxyz q; qpos_full: (T, 15). Returns (p (T, 3), q (T, 4))."""
    root_p = root_pose[:, :3].astype(np.float64)
    root_q = quat_normalize(root_pose[:, 3:7].astype(np.float64))
    x_m, y_m, yaw_rad = (qpos_full[:, i].astype(np.float64) for i in range(3))
    local_p = np.stack([x_m, y_m, np.zeros_like(x_m)], axis=-1)
    half = 0.5 * yaw_rad
    yaw_q = np.stack(
        [np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=-1
    )
    return root_p + quat_rotate(root_q, local_p), quat_mul(root_q, yaw_q)


def tcp_wrt_base_from_world(
    tcp_pose_world: np.ndarray, root_pose: np.ndarray, qpos_full: np.ndarray
) -> np.ndarray:
    """MS-HAB's `tcp_pose_wrt_base` (= base_link.pose.inv() * gripper_link.pose) from what a
    ManiSkill Fetch env records as `extra/tcp_pose`.

    ManiSkill's `agent.tcp_pose` for Fetch is the midpoint of the two finger links (with their
    averaged quaternion), not `agent.tcp` (gripper_link) that MS-HAB uses. The fingers slide
    along gripper_link's y axis from +-0.015425 m (URDF), so the midpoint sits
    (q_r - q_l) / 2 along that axis off gripper_link, with the same orientation; undoing that
    offset makes both sources mean the same link. Returns (T, 7) float32, xyz + wxyz, w >= 0."""
    mid_p = tcp_pose_world[:, :3].astype(np.float64)
    tcp_q = quat_normalize(tcp_pose_world[:, 3:7].astype(np.float64))
    offset_m = 0.5 * (qpos_full[:, R_FINGER] - qpos_full[:, L_FINGER]).astype(np.float64)
    zeros = np.zeros_like(offset_m)
    gripper_p = mid_p - quat_rotate(tcp_q, np.stack([zeros, offset_m, zeros], axis=-1))
    base_p, base_q = base_pose_world(root_pose, qpos_full)
    inv_q = quat_conj(base_q)
    rel_p = quat_rotate(inv_q, gripper_p - base_p)
    rel_q = quat_canonical(quat_normalize(quat_mul(inv_q, tcp_q)))
    return np.concatenate([rel_p, rel_q], axis=-1).astype(np.float32)
