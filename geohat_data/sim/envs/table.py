"""Pick and place a cube on a table of kinematic boxes (MS-HAB pick / place interface).

Table: top surface at `TABLE_HEIGHT` (0.72 m), spanning x in [0, 0.8] and y in [-0.6, 0.6], its
near edge at x = 0 facing the robot. Cube: 4 cm, dynamic.

- `GeoHAT-PickCube-v0`: the cube lies on the table at x in [0.10, 0.20], y in [-0.2, 0.2], any
  yaw. Success (MS-HAB pick): grasped, end effector back at rest (0.05 m), torso / head / arm
  within 0.6 rad of the rest keyframe, robot static, cumulative contact force < 5000 N.
- `GeoHAT-PlaceCube-v0`: like MS-HAB's place, the episode starts with the cube grasped and the
  arm at rest; the goal is an invisible point on the table (cube centre height) at x in
  [0.10, 0.25], y in [-0.25, 0.25]. Success (MS-HAB place): released, cube within 0.15 m of the
  goal, end effector at rest, torso within 1 cm and head / arm within 0.2 rad of rest, static,
  cumulative contact force < 7500 N.

Both start the base 0.25 - 0.6 m behind and up to 0.35 m beside a standoff in front of the
table, yawed by up to 0.5 rad.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor, Pose

from geohat_data.sim.envs.common import GeoHATSubtaskEnv, reach_reward

TABLE_HEIGHT = 0.72
TABLE_TOP_THICKNESS = 0.04
TABLE_X = (0.0, 0.8)
TABLE_HALF_WIDTH = 0.6
CUBE_HALF_SIZE = 0.02
# MS-HAB's place radius around the goal (m).
PLACE_GOAL_THRESH = 0.15
# Cube-centre spawn / goal regions on the table (x range, half width in y), m.
PICK_REGION = ((0.10, 0.20), 0.20)
PLACE_REGION = ((0.10, 0.25), 0.25)
MAX_EPISODE_STEPS = 200


class _TableCubeEnv(GeoHATSubtaskEnv):
    """Table + cube scene shared by pick and place."""

    nominal_standoff = (-0.5, 0.0, 0.0)

    def _build_task_scene(self) -> None:
        self.table = self._build_table()
        self.cube = actors.build_cube(
            self.scene,
            half_size=CUBE_HALF_SIZE,
            color=[0.85, 0.15, 0.1, 1.0],
            name="cube",
            initial_pose=sapien.Pose(p=[0.15, 0.0, TABLE_HEIGHT + CUBE_HALF_SIZE]),
        )
        # The place goal is an invisible point: shown only in human renders, never to sensors.
        self.goal_site = actors.build_sphere(
            self.scene,
            radius=0.02,
            color=[0.1, 0.8, 0.2, 0.6],
            name="goal_site",
            body_type="kinematic",
            add_collision=False,
            initial_pose=sapien.Pose(p=[0.15, 0.0, TABLE_HEIGHT + CUBE_HALF_SIZE]),
        )
        self._hidden_objects.append(self.goal_site)

    def _build_table(self) -> Actor:
        builder = self.scene.create_actor_builder()
        x0, x1 = TABLE_X
        cx = 0.5 * (x0 + x1)
        top_half = [0.5 * (x1 - x0), TABLE_HALF_WIDTH, 0.5 * TABLE_TOP_THICKNESS]
        top_pose = sapien.Pose(p=[cx, 0.0, TABLE_HEIGHT - 0.5 * TABLE_TOP_THICKNESS])
        wood = [0.55, 0.4, 0.25]
        builder.add_box_collision(top_pose, top_half)
        builder.add_box_visual(top_pose, top_half, material=wood)
        leg_h = TABLE_HEIGHT - TABLE_TOP_THICKNESS
        for lx in (x0 + 0.05, x1 - 0.05):
            for ly in (-TABLE_HALF_WIDTH + 0.05, TABLE_HALF_WIDTH - 0.05):
                pose = sapien.Pose(p=[lx, ly, 0.5 * leg_h])
                half = [0.025, 0.025, 0.5 * leg_h]
                builder.add_box_collision(pose, half)
                builder.add_box_visual(pose, half, material=[0.3, 0.3, 0.3])
        builder.initial_pose = sapien.Pose()
        return builder.build_kinematic(name="table")

    def _sample_on_table(self, env_idx: torch.Tensor, region: tuple) -> torch.Tensor:
        """(b, 3) cube-centre points on the table top in `region` (seeded episode RNG)."""
        rng = self._batched_episode_rng[env_idx]
        (xlo, xhi), half_y = region
        xyz = np.stack(
            [
                rng.uniform(xlo, xhi),
                rng.uniform(-half_y, half_y),
                np.full(len(env_idx), TABLE_HEIGHT + CUBE_HALF_SIZE),
            ],
            axis=-1,
        ).reshape(len(env_idx), 3)
        return torch.as_tensor(xyz, dtype=torch.float32, device=self.device)

    def task_object_pose(self) -> Pose:
        return self.cube.pose

    def grasp_target(self) -> Actor:
        return self.cube

    def task_goal_pos(self) -> torch.Tensor:
        return self.goal_site.pose.p


@register_env("GeoHAT-PickCube-v0", max_episode_steps=MAX_EPISODE_STEPS)
class GeoHATPickCubeEnv(_TableCubeEnv):
    """Pick the cube from the table and bring the arm back to rest (module docstring)."""

    subtask: ClassVar[str] = "pick"
    force_limit: ClassVar[float] = 5_000.0

    def _initialize_task(self, env_idx: torch.Tensor, qpos: torch.Tensor, options: dict) -> None:
        b = len(env_idx)
        self.agent.robot.set_qpos(qpos)
        rng = self._batched_episode_rng[env_idx]
        # The cube is 90-degree symmetric, so a yaw in [-45, 45] degrees covers every pose.
        yaw = torch.as_tensor(rng.uniform(-np.pi / 4, np.pi / 4), dtype=torch.float32).reshape(b)
        q = torch.zeros(b, 4, device=self.device)
        q[:, 0] = torch.cos(yaw / 2)
        q[:, 3] = torch.sin(yaw / 2)
        self.cube.set_pose(Pose.create_from_pq(p=self._sample_on_table(env_idx, PICK_REGION), q=q))
        # No goal in pick: park the (invisible) site at the cube's start.
        self.goal_site.set_pose(Pose.create_from_pq(p=self.cube.pose.p[env_idx]))

    def _task_success(
        self, snap: dict[str, np.ndarray], is_grasped: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        lifted = snap["obj"][:, 2] > TABLE_HEIGHT + CUBE_HALF_SIZE + 0.05
        return is_grasped, {"cube_lifted": lifted}

    def _dense_reward(self, snap: dict[str, np.ndarray], info: dict[str, np.ndarray]) -> np.ndarray:
        reach = reach_reward(np.linalg.norm(snap["obj"][:, :3] - snap["tcp_p"], axis=1))
        grasped = info["is_grasped"].astype(np.float64)
        return reach + grasped * (1.0 + 2.0 * reach_reward(info["ee_rest_dist"]))


@register_env("GeoHAT-PlaceCube-v0", max_episode_steps=MAX_EPISODE_STEPS)
class GeoHATPlaceCubeEnv(_TableCubeEnv):
    """Start holding the cube at rest; put it at the invisible goal and return to rest."""

    subtask: ClassVar[str] = "place"
    force_limit: ClassVar[float] = 7_500.0

    def _initialize_task(self, env_idx: torch.Tensor, qpos: torch.Tensor, options: dict) -> None:
        b = len(env_idx)
        # Fingers just touching the 4 cm cube; the reset settle closes them on it.
        qpos[:, -2:] = CUBE_HALF_SIZE
        self.agent.robot.set_qpos(qpos)
        # Cube centred between the fingers, axes aligned with the gripper (as MS-HAB spawns the
        # object at a pose relative to the tcp).
        self.cube.set_pose(Pose.create(self.agent.tcp.pose.raw_pose[env_idx]))
        goal = self._sample_on_table(env_idx, PLACE_REGION)
        self.goal_site.set_pose(Pose.create_from_pq(p=goal))
        assert goal.shape == (b, 3)

    def _settle_gripper_target(self) -> float:
        return -0.01  # the gripper controller's own "closed" target, so it squeezes

    def _task_success(
        self, snap: dict[str, np.ndarray], is_grasped: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        dist = np.linalg.norm(snap["obj"][:, :3] - snap["goal"], axis=1)
        at_goal = dist <= PLACE_GOAL_THRESH
        return ~is_grasped & at_goal, {"obj_at_goal": at_goal, "obj_goal_dist": dist}

    def _dense_reward(self, snap: dict[str, np.ndarray], info: dict[str, np.ndarray]) -> np.ndarray:
        released = (~info["is_grasped"] & info["obj_at_goal"]).astype(np.float64)
        return 2.0 * reach_reward(info["obj_goal_dist"]) + released * (1.0 + reach_reward(info["ee_rest_dist"]))
