"""Shared base of the built-in subtask scenes: Fetch, the MS-HAB observation interface and the
MS-HAB success checkers.

Everything here is built from primitives plus the Fetch robot shipped in the mani-skill wheel,
so nothing is ever downloaded. Units: metres, radians, seconds, newtons; poses are xyz + wxyz.

World layout: the work object (table or cabinet) sits near the world origin with its front at
x ~ 0 facing -x; the robot root stays at the world origin and the base moves through its three
virtual joints, so `qpos[0:3]` is the base's world (x, y, yaw).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.agents.robots.fetch import FETCH_WHEELS_COLLISION_BIT, Fetch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building.ground import build_ground
from mani_skill.utils.structs import Actor, Link, Pose
from mani_skill.utils.structs.types import SimConfig

from geohat_data.arrays import to_numpy
from geohat_data.pose import pose_array, pose_inv, pose_mul, quat_axis, transform_points

# Group-2 collision bit shared by all links of a built cabinet (self collisions off) and by the
# ground (so the cabinet never touches the floor), as ManiSkill's own drawer task does.
CABINET_COLLISION_BIT = 29

# MS-HAB: the end effector is "at rest" within 0.05 m of this point in the base_link frame. The
# Fetch `rest` keyframe puts the finger centre 0.011 m from it.
EE_REST_POS_WRT_BASE = (0.5, 0.0, 1.25)
EE_REST_THRESH = 0.05
# MS-HAB tolerances on |qpos[3:-2] - rest| (torso, head and arm joints), rad or m.
ROBOT_REST_TOL = 0.2
ROBOT_REST_TOL_GRASPING = 0.6
TORSO_REST_TOL = 0.01
# MS-HAB `is_static(threshold=0.2, base_threshold=0.05)`, in rad/s (m/s for the base).
STATIC_QVEL = 0.2
STATIC_BASE_QVEL = 0.05
# MS-HAB grasp test: both fingers push with >= 0.5 N within 30 degrees of their closing axis.
GRASP_MAX_ANGLE = 30

# Settle time simulated at the end of every reset so that contact-based quantities (is_grasped,
# robot force) at the first observation come from this episode, not from the last one.
SETTLE_SIM_STEPS = 5


class GeoHATSubtaskEnv(BaseEnv):
    """Base of the four built-in subtask envs (MS-HAB interface, see the module docstring).

    Observations (obs_mode "state_dict" / "rgbd" / ...):
    - `agent/qpos`, `agent/qvel` (12 each): Fetch's joints without the three virtual base joints
      (torso, head_pan, shoulder_pan, head_tilt, shoulder_lift, upperarm_roll, elbow_flex,
      forearm_roll, wrist_flex, wrist_roll, r_finger, l_finger), m or rad (per second).
    - `extra/tcp_pose_wrt_base` (7): `agent.tcp` (gripper_link) pose in the base_link frame.
    - `extra/obj_pose_wrt_base` (7): the task object (cube, or drawer handle) in the base frame.
    - `extra/goal_pos_wrt_base` (3): place goal / handle target position (zeros for pick).
    - `extra/is_grasped` (1): MS-HAB's grasp test on the task object (cube or handle).
    - `sensor_data`, `sensor_param`: Fetch's own `fetch_head` and `fetch_hand` cameras only.

    `info` re-evaluates every step: `success`, `fail` (cumulative robot contact force over
    MS-HAB's limit), and the checkers `is_grasped`, `ee_rest`, `robot_rest`, `is_static`,
    `cumulative_force_within_limit` plus task-specific ones.
    """

    SUPPORTED_ROBOTS: ClassVar[list[str]] = ["fetch"]
    SUPPORTED_REWARD_MODES = ("normalized_dense", "dense", "sparse", "none")
    agent: Fetch

    # Subtask name ("pick", "place", "open", "close"); the scripted expert dispatches on it.
    subtask: ClassVar[str] = ""
    # MS-HAB's cumulative contact force limit on the robot (N, summed over control steps).
    force_limit: ClassVar[float] = 10_000.0
    # Nominal base standoff (x, y, yaw) in world and the half-ranges of the start-pose noise.
    # The base starts `back` metres further away than the standoff (along -x), so it must move.
    base_start_back: ClassVar[tuple[float, float]] = (0.25, 0.6)
    base_start_lateral: ClassVar[float] = 0.35
    base_start_yaw: ClassVar[float] = 0.5
    nominal_standoff: ClassVar[tuple[float, float, float]] = (-0.6, 0.0, 0.0)

    def __init__(self, *args: Any, robot_uids: str = "fetch", **kwargs: Any) -> None:
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self) -> SimConfig:
        return SimConfig(sim_freq=100, control_freq=20, spacing=10)

    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        # The observation cameras are Fetch's own (fetch_head, fetch_hand), added by the agent.
        return []

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at(eye=[0.4, -2.3, 1.9], target=[-0.5, 0.0, 0.5])
        return CameraConfig("render_camera", pose, 512, 512, 1.0, 0.01, 10)

    def _load_agent(self, options: dict) -> None:
        # The root stays at the origin; the base pose lives in the virtual joints qpos[0:3].
        super()._load_agent(options, sapien.Pose())

    def _load_scene(self, options: dict) -> None:
        self.ground = build_ground(self.scene)
        # Fetch's wheels must not drag on the floor (the base is driven kinematically through
        # virtual joints), and cabinets must not touch it.
        self.ground.set_collision_group_bit(group=2, bit_idx=FETCH_WHEELS_COLLISION_BIT, bit=1)
        self.ground.set_collision_group_bit(group=2, bit_idx=CABINET_COLLISION_BIT, bit=1)
        self._build_task_scene()

    def _build_task_scene(self) -> None:
        """Build the task's actors / articulations (subclasses)."""
        raise NotImplementedError

    def _after_reconfigure(self, options: dict) -> None:
        fingers = {self.agent.finger1_link.name, self.agent.finger2_link.name}
        # MS-HAB counts contact forces on every robot link except the two fingers.
        self._force_link_names = [
            link.name for link in self.agent.robot.get_links() if link.name not in fingers
        ]
        self.robot_cumulative_force = torch.zeros(self.num_envs, device=self.device)
        self.rest_qpos = torch.tensor(
            self.agent.keyframes["rest"].qpos, dtype=torch.float32, device=self.device
        )
        self.ee_rest_pos_wrt_base = Pose.create_from_pq(p=EE_REST_POS_WRT_BASE, device=self.device)

    # ------------------------------------------------------------------ episodes
    def _sample_base_pose(self, env_idx: torch.Tensor) -> np.ndarray:
        """(b, 3) start base poses (x, y, yaw): behind and beside the nominal standoff, with a
        yaw that does not face the work area exactly, so the base has to drive and turn."""
        rng = self._batched_episode_rng[env_idx]
        x0, y0, yaw0 = self.nominal_standoff
        back = rng.uniform(*self.base_start_back)
        lateral = rng.uniform(-self.base_start_lateral, self.base_start_lateral)
        yaw = rng.uniform(-self.base_start_yaw, self.base_start_yaw)
        out = np.stack([x0 - back, y0 + lateral, yaw0 + yaw], axis=-1)
        return out.reshape(len(env_idx), 3)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            b = len(env_idx)
            qpos = self.rest_qpos.repeat(b, 1)
            qpos[:, :3] = torch.as_tensor(self._sample_base_pose(env_idx), dtype=torch.float32)
            self.agent.robot.set_pose(Pose.create_from_pq(p=torch.zeros(b, 3)))
            self._initialize_task(env_idx, qpos, options)
            self.robot_cumulative_force[env_idx] = 0.0
            self._settle(env_idx)

    def _initialize_task(self, env_idx: torch.Tensor, qpos: torch.Tensor, options: dict) -> None:
        """Place the task objects and set the robot qpos (subclasses; `qpos` is (b, 15) with
        the sampled base pose, the rest of it the `rest` keyframe)."""
        raise NotImplementedError

    def _settle_gripper_target(self) -> float:
        """Finger joint drive target during the reset settle (m): rest (open a bit) by default."""
        return float(self.rest_qpos[-1])

    def _settle(self, env_idx: torch.Tensor) -> None:
        """Simulate a few physics steps holding the robot where it was put, so contacts (grasp,
        robot force) in the first observation are this episode's own.

        CPU sim only: on the GPU a physics step would also advance the envs not being reset, so
        there the first observation's contact terms are those of the previous step.
        """
        if self.gpu_sim_enabled:
            return
        robot = self.agent.robot
        joints = robot.get_active_joints()
        target = robot.get_qpos().clone()
        target[:, -2:] = self._settle_gripper_target()
        robot.set_qvel(torch.zeros_like(target))
        robot.set_joint_drive_targets(target, joints=joints)
        robot.set_joint_drive_velocity_targets(torch.zeros_like(target), joints=joints)
        for _ in range(SETTLE_SIM_STEPS):
            self.scene.step()
        # Put the base joints back exactly: they are velocity driven and must not drift.
        qpos = robot.get_qpos().clone()
        qpos[:, :3] = target[:, :3]
        robot.set_qpos(qpos)
        robot.set_qvel(torch.zeros_like(qpos))

    # ------------------------------------------------------------------ stepping
    def _after_control_step(self) -> None:
        # Accumulated here (once per control step) rather than in evaluate(), which wrappers
        # may call more than once per step.
        forces = self.agent.robot.get_net_contact_forces(self._force_link_names)
        self.robot_cumulative_force += forces.norm(dim=-1).sum(dim=-1)

    # ------------------------------------------------------------------ task quantities
    def task_object_pose(self) -> Pose:
        """World pose of the task object (cube or handle), batched."""
        raise NotImplementedError

    def task_goal_pos(self) -> torch.Tensor:
        """(num_envs, 3) world goal position (place goal / handle target); zeros if none."""
        return torch.zeros(self.num_envs, 3, device=self.device)

    def grasp_target(self) -> Actor | Link:
        """The body whose grasp `is_grasped` reports."""
        raise NotImplementedError

    # ------------------------------------------------------------------ per-step snapshot
    def _take_snapshot(self) -> dict[str, np.ndarray]:
        """Read every pose the checkers, observations and rewards need once per evaluation, as
        float64 numpy (num_envs, ...) arrays: ManiSkill's per-call torch pose math cost several
        milliseconds per step on CPU, more than the physics."""
        agent = self.agent
        base = pose_array(agent.base_link.pose)
        f1 = pose_array(agent.finger1_link.pose)
        f2 = pose_array(agent.finger2_link.pose)
        gripper = pose_array(agent.tcp.pose)
        obj = pose_array(self.task_object_pose())
        goal = to_numpy(self.task_goal_pos())
        # Fetch.tcp_pose: the mean of the finger poses (MS-HAB's ee_rest uses this one).
        tcp_p = 0.5 * (f1[:, :3] + f2[:, :3])
        snap = {
            "base": base,
            "f1": f1,
            "f2": f2,
            "tcp_p": tcp_p,
            "gripper": gripper,
            "obj": obj,
            "goal": goal,
            "qpos": to_numpy(agent.robot.get_qpos()),
            "qvel": to_numpy(agent.robot.get_qvel()),
        }
        base_inv = pose_inv(base)
        snap["gripper_wrt_base"] = pose_mul(base_inv, gripper)
        snap["obj_wrt_base"] = pose_mul(base_inv, obj)
        snap["goal_wrt_base"] = transform_points(base_inv, goal)
        snap["tcp_p_wrt_base"] = transform_points(base_inv, tcp_p)
        self._snap = snap
        return snap

    def _is_grasping(self, target: Actor | Link, snap: dict[str, np.ndarray]) -> torch.Tensor:
        """Fetch.is_grasping(target, min_force=0.5, max_angle=GRASP_MAX_ANGLE) with the finger
        poses of the snapshot."""
        agent = self.agent
        left = to_numpy(self.scene.get_pairwise_contact_forces(agent.finger1_link, target))
        right = to_numpy(self.scene.get_pairwise_contact_forces(agent.finger2_link, target))
        # Directions in which the fingers open: -y of the left finger, +y of the right one.
        l_dir = -quat_axis(snap["f1"][:, 3:], 1)
        r_dir = quat_axis(snap["f2"][:, 3:], 1)
        ok = np.ones(self.num_envs, dtype=bool)
        for force, direction in ((left, l_dir), (right, r_dir)):
            norm = np.linalg.norm(force, axis=1)
            cos = np.sum(force * direction, axis=1) / np.maximum(norm, 1e-12)
            angle = np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))
            ok &= (norm >= 0.5) & (angle <= GRASP_MAX_ANGLE)
        return torch.as_tensor(ok, device=self.device)

    # ------------------------------------------------------------------ evaluation
    def _rest_checkers(self, snap: dict[str, np.ndarray], grasping: bool) -> dict[str, np.ndarray]:
        """MS-HAB's ee_rest / robot_rest / is_static / force checkers. With `grasping` (pick),
        the looser joint tolerance over torso, head and arm; otherwise the tight one plus the
        torso within 1 cm."""
        qpos, qvel = snap["qpos"], snap["qvel"]
        rest = to_numpy(self.rest_qpos)
        ee_dist = np.linalg.norm(snap["tcp_p_wrt_base"] - np.asarray(EE_REST_POS_WRT_BASE), axis=1)
        dist = np.abs(qpos[:, 3:-2] - rest[3:-2])
        if grasping:
            robot_rest = np.all(dist < ROBOT_REST_TOL_GRASPING, axis=1)
        else:
            robot_rest = np.all(dist[:, 1:] < ROBOT_REST_TOL, axis=1) & (
                dist[:, 0] < TORSO_REST_TOL
            )
        # MS-HAB compares signed velocities (so any negative one passes); magnitudes are meant.
        is_static = np.all(np.abs(qvel[:, 3:-2]) <= STATIC_QVEL, axis=1) & np.all(
            np.abs(qvel[:, :3]) <= STATIC_BASE_QVEL, axis=1
        )
        force_ok = to_numpy(self.robot_cumulative_force) < self.force_limit
        return {
            "ee_rest": ee_dist <= EE_REST_THRESH,
            "robot_rest": robot_rest,
            "is_static": is_static,
            "cumulative_force_within_limit": force_ok,
            "ee_rest_dist": ee_dist,
        }

    def _task_success(
        self, snap: dict[str, np.ndarray], is_grasped: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Task-specific success (before the shared rest / force terms) and extra checkers."""
        raise NotImplementedError

    def evaluate(self) -> dict[str, torch.Tensor]:
        snap = self._take_snapshot()
        is_grasped = self._is_grasping(self.grasp_target(), snap)
        checkers = self._rest_checkers(snap, grasping=self.subtask == "pick")
        task_ok, extra = self._task_success(snap, to_numpy(is_grasped))
        checkers.update(extra)
        success = (
            task_ok
            & checkers["ee_rest"]
            & checkers["robot_rest"]
            & checkers["is_static"]
            & checkers["cumulative_force_within_limit"]
        )
        out = {k: torch.as_tensor(v, device=self.device) for k, v in checkers.items()}
        out["is_grasped"] = is_grasped
        out["success"] = torch.as_tensor(success, device=self.device)
        out["fail"] = ~out["cumulative_force_within_limit"]
        out["robot_cumulative_force"] = self.robot_cumulative_force.clone()
        return out

    # ------------------------------------------------------------------ observations
    def _get_obs_agent(self) -> dict[str, torch.Tensor]:
        obs = super()._get_obs_agent()
        # MS-HAB drops the three virtual base joints (x, y, yaw) from proprioception.
        obs["qpos"] = obs["qpos"][..., 3:]
        obs["qvel"] = obs["qvel"][..., 3:]
        return obs

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        snap = self._snap  # taken by the evaluate() that produced `info`
        goal = snap["goal_wrt_base"]
        if self.subtask == "pick":
            goal = np.zeros_like(goal)  # MS-HAB's pick has no goal

        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float32, device=self.device)

        return {
            "tcp_pose_wrt_base": t(snap["gripper_wrt_base"]),
            "obj_pose_wrt_base": t(snap["obj_wrt_base"]),
            "goal_pos_wrt_base": t(goal),
            "is_grasped": info["is_grasped"].reshape(-1, 1).to(torch.float32),
        }

    # ------------------------------------------------------------------ rewards
    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        """Staged dense reward in [0, 5] (5 on success), from `_dense_reward` of the task."""
        reward = torch.as_tensor(
            self._dense_reward(self._snap, {k: to_numpy(v) for k, v in info.items()}),
            dtype=torch.float32,
            device=self.device,
        )
        reward[info["success"]] = 5.0
        return reward

    def _dense_reward(self, snap: dict[str, np.ndarray], info: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def compute_normalized_dense_reward(
        self, obs: Any, action: torch.Tensor, info: dict
    ) -> torch.Tensor:
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 5.0


def reach_reward(distance: np.ndarray) -> np.ndarray:
    """1 at distance 0, decaying with a 0.2 m scale (the usual ManiSkill shaping)."""
    return 1.0 - np.tanh(5.0 * distance)
