"""Open and close a drawer of a cabinet built in code (MS-HAB open / close interface).

The cabinet is one articulation of boxes: a fixed body (solid lower block, top, sides and back
around a cavity), a drawer tray on a prismatic joint that slides out along the cabinet's front
normal by up to `DRAWER_TRAVEL` (0.30 m), and a horizontal handle bar on two posts fixed to the
drawer front (`handle` link, 0.74 m high: Fetch grasps it from above, one finger behind the bar,
so pulling and pushing need no friction). Cabinet frame: origin at the
centre of the front face at floor height, +x into the cabinet, +z up; the front faces -x.

- `GeoHAT-OpenDrawer-v0`: the drawer starts closed. Success (MS-HAB open, drawer threshold):
  joint past 90 % of its range, end effector at rest (0.05 m), torso within 1 cm and head / arm
  within 0.2 rad of the rest keyframe, robot static, cumulative contact force < 10000 N.
- `GeoHAT-CloseDrawer-v0`: the drawer starts 60 - 100 % open. Success (MS-HAB close): joint
  below 1 % of its range (3 mm) plus the same rest / static / force terms.

Per seed the cabinet's front centre is at x in [-0.05, 0.05], y in [-0.15, 0.15] with a yaw in
[-0.25, 0.25] rad, and the base starts 0.25 - 0.6 m behind and up to 0.35 m beside a nominal
standoff, yawed by up to 0.5 rad. `obj_pose_wrt_base` is the handle pose; `goal_pos_wrt_base`
is where the handle is when the drawer is fully open (open) or closed (close).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Articulation, Link, Pose

from geohat_data.arrays import to_numpy
from geohat_data.pose import pose_array, transform_points
from geohat_data.sim.envs.common import CABINET_COLLISION_BIT, GeoHATSubtaskEnv, reach_reward

CABINET_DEPTH = 0.45
CABINET_HALF_WIDTH = 0.35
CABINET_HEIGHT = 0.90
PANEL = 0.02
CAVITY_BOTTOM = 0.60  # top of the solid lower block, m
DRAWER_TRAVEL = 0.30
DRAWER_TRAY_DEPTH = 0.40
# Handle: a 2 cm square horizontal bar, 14 cm long, its centre 6 cm in front of the drawer's
# front panel (room for a finger behind it), at the height of the front panel's centre.
HANDLE_POS = (-PANEL - 0.06, 0.0, 0.74)
HANDLE_HALF = (0.01, 0.07, 0.01)
# Joint friction and damping (N, N s / m): light enough to pull with the arm's PD without much
# lag, heavy enough that the drawer stays where it is left.
DRAWER_FRICTION = 0.1
DRAWER_DAMPING = 10.0
OPEN_THRESH_FRAC = 0.9  # MS-HAB's kitchen_counter drawer threshold
CLOSE_THRESH_FRAC = 0.01  # MS-HAB's close threshold
MAX_EPISODE_STEPS = 200

_ROT_Z_180 = [0.0, 0.0, 0.0, 1.0]


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """(b, 4) wxyz quaternions of rotations by `yaw` (rad) about +z."""
    q = torch.zeros(yaw.shape[0], 4, device=yaw.device)
    q[:, 0] = torch.cos(yaw / 2)
    q[:, 3] = torch.sin(yaw / 2)
    return q


class _DrawerEnv(GeoHATSubtaskEnv):
    """Cabinet + drawer scene shared by open and close."""

    # The cabinet's front centre may move by this much (x range, half y range, half yaw range).
    cabinet_x: ClassVar[tuple[float, float]] = (-0.05, 0.05)
    cabinet_half_y: ClassVar[float] = 0.15
    cabinet_half_yaw: ClassVar[float] = 0.25

    def _build_task_scene(self) -> None:
        self.cabinet = self._build_cabinet()
        self.drawer_link: Link = self.cabinet.links_map["drawer"]
        self.handle_link: Link = self.cabinet.links_map["handle"]
        self.drawer_joint = self.cabinet.joints_map["drawer_joint"]
        # ManiSkill's build ignores the builder's friction argument: set it on the joint.
        self.drawer_joint.set_friction(DRAWER_FRICTION)
        for link in self.cabinet.links:
            link.set_collision_group_bit(group=2, bit_idx=CABINET_COLLISION_BIT, bit=1)

    def _build_cabinet(self) -> Articulation:
        builder = self.scene.create_articulation_builder()
        builder.disable_self_collisions = True
        body_color = [0.75, 0.72, 0.65]
        d, w, h, t = CABINET_DEPTH, CABINET_HALF_WIDTH, CABINET_HEIGHT, PANEL

        def box(link: Any, lo: tuple, hi: tuple, color: list, density: float = 1000.0) -> None:
            lo_a, hi_a = np.asarray(lo), np.asarray(hi)
            pose = sapien.Pose(p=(0.5 * (lo_a + hi_a)).tolist())
            half = (0.5 * (hi_a - lo_a)).tolist()
            link.add_box_collision(pose, half, density=density)
            link.add_box_visual(pose, half, material=color)

        body = builder.create_link_builder()
        body.set_name("body")
        box(body, (0, -w, 0), (d, w, CAVITY_BOTTOM), body_color)  # solid lower block
        box(body, (0, -w, h - t), (d, w, h), body_color)  # top
        box(body, (0, w - t, CAVITY_BOTTOM), (d, w, h - t), body_color)  # sides
        box(body, (0, -w, CAVITY_BOTTOM), (d, -w + t, h - t), body_color)
        box(body, (d - t, -w + t, CAVITY_BOTTOM), (d, w - t, h - t), body_color)  # back

        drawer = builder.create_link_builder(body)
        drawer.set_name("drawer")
        drawer.set_joint_name("drawer_joint")
        # The joint axis is the joint frame's +x: turned 180 degrees about z it points out of
        # the cabinet, and the drawer link frame coincides with the cabinet frame when closed.
        drawer.set_joint_properties(
            "prismatic",
            limits=[[0.0, DRAWER_TRAVEL]],
            pose_in_parent=sapien.Pose(q=_ROT_Z_180),
            pose_in_child=sapien.Pose(q=_ROT_Z_180),
            damping=DRAWER_DAMPING,
        )
        front_color, tray_color = [0.55, 0.35, 0.2], [0.6, 0.5, 0.4]
        lo_z, hi_z = CAVITY_BOTTOM + 0.005, h - t - 0.005
        iw = w - t - 0.005  # inner half width of the tray
        rho = 300.0  # light wood, so the ~2.5 kg drawer does not fight the gripper
        box(drawer, (-t, -w + 0.005, lo_z), (0, w - 0.005, hi_z), front_color, rho)  # front
        box(drawer, (0, -iw, lo_z), (DRAWER_TRAY_DEPTH, iw, lo_z + 0.01), tray_color, rho)
        box(drawer, (0, iw - 0.01, lo_z), (DRAWER_TRAY_DEPTH, iw, lo_z + 0.16), tray_color, rho)
        box(drawer, (0, -iw, lo_z), (DRAWER_TRAY_DEPTH, -iw + 0.01, lo_z + 0.16), tray_color, rho)
        box(drawer, (DRAWER_TRAY_DEPTH - 0.01, -iw, lo_z), (DRAWER_TRAY_DEPTH, iw, lo_z + 0.16), tray_color, rho)

        handle = builder.create_link_builder(drawer)
        handle.set_name("handle")
        handle.set_joint_name("handle_joint")
        handle.set_joint_properties(
            "fixed",
            limits=[],
            pose_in_parent=sapien.Pose(p=list(HANDLE_POS)),
            pose_in_child=sapien.Pose(),
        )
        metal = [0.2, 0.2, 0.22]
        box(handle, (-HANDLE_HALF[0], -HANDLE_HALF[1], -HANDLE_HALF[2]), HANDLE_HALF, metal, rho)
        post_x = (HANDLE_HALF[0], -HANDLE_POS[0] - PANEL)  # from the bar back to the panel
        for py in (-0.06, 0.06):
            box(handle, (post_x[0], py - 0.008, -0.008), (post_x[1], py + 0.008, 0.008), metal, rho)

        builder.initial_pose = sapien.Pose()
        return builder.build(name="cabinet", fix_root_link=True)

    # ------------------------------------------------------------------ episodes
    def _initialize_task(self, env_idx: torch.Tensor, qpos: torch.Tensor, options: dict) -> None:
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        xy = np.stack(
            [rng.uniform(*self.cabinet_x), rng.uniform(-self.cabinet_half_y, self.cabinet_half_y)],
            axis=-1,
        ).reshape(b, 2)
        yaw = rng.uniform(-self.cabinet_half_yaw, self.cabinet_half_yaw).reshape(b)
        p = torch.zeros(b, 3, device=self.device)
        p[:, :2] = torch.as_tensor(xy, dtype=torch.float32)
        self.cabinet.set_pose(
            Pose.create_from_pq(p=p, q=_yaw_quat(torch.as_tensor(yaw, dtype=torch.float32)))
        )
        frac = torch.as_tensor(self._initial_open_fraction(rng, b), dtype=torch.float32)
        self.cabinet.set_qpos(frac.reshape(b, 1) * DRAWER_TRAVEL)
        self.cabinet.set_qvel(torch.zeros(b, 1, device=self.device))
        self.agent.robot.set_qpos(qpos)

    def _initial_open_fraction(self, rng: Any, b: int) -> np.ndarray:
        raise NotImplementedError

    # ------------------------------------------------------------------ task quantities
    def drawer_qpos(self) -> torch.Tensor:
        """(num_envs,) drawer opening, m (0 = closed)."""
        return self.cabinet.get_qpos()[:, 0]

    def handle_pos_at(self, opening: float) -> np.ndarray:
        """(num_envs, 3) world position of the handle bar's centre when the drawer is open by
        `opening` (m)."""
        local = np.tile(np.asarray(HANDLE_POS, dtype=np.float64), (self.num_envs, 1))
        local[:, 0] -= opening  # the drawer slides out along the cabinet's -x
        return transform_points(pose_array(self.cabinet.pose), local)

    def task_object_pose(self) -> Pose:
        return self.handle_link.pose

    def grasp_target(self) -> Link:
        return self.handle_link

    def _open_fraction(self) -> np.ndarray:
        return to_numpy(self.drawer_qpos()).astype(np.float64) / DRAWER_TRAVEL

    def _dense_reward(self, snap: dict[str, np.ndarray], info: dict[str, np.ndarray]) -> np.ndarray:
        reach = reach_reward(np.linalg.norm(snap["obj"][:, :3] - snap["tcp_p"], axis=1))
        done = info["drawer_done"].astype(np.float64)
        progress = self._progress(info["open_fraction"])
        return reach * (1.0 - done) + 2.0 * progress + done * (1.0 + reach_reward(info["ee_rest_dist"]))

    def _progress(self, open_fraction: np.ndarray) -> np.ndarray:
        raise NotImplementedError


@register_env("GeoHAT-OpenDrawer-v0", max_episode_steps=MAX_EPISODE_STEPS)
class GeoHATOpenDrawerEnv(_DrawerEnv):
    """Open the closed drawer past 90 % and bring the arm back to rest (module docstring)."""

    subtask: ClassVar[str] = "open"
    nominal_standoff = (-0.73, 0.0, 0.0)

    def _initial_open_fraction(self, rng: Any, b: int) -> np.ndarray:
        return np.zeros(b)

    def task_goal_pos(self) -> torch.Tensor:
        return torch.as_tensor(self.handle_pos_at(DRAWER_TRAVEL), device=self.device)

    def _task_success(
        self, snap: dict[str, np.ndarray], is_grasped: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        frac = self._open_fraction()
        is_open = frac > OPEN_THRESH_FRAC
        return is_open, {"drawer_done": is_open, "open_fraction": frac}

    def _progress(self, open_fraction: np.ndarray) -> np.ndarray:
        return np.clip(open_fraction / OPEN_THRESH_FRAC, 0.0, 1.0)


@register_env("GeoHAT-CloseDrawer-v0", max_episode_steps=MAX_EPISODE_STEPS)
class GeoHATCloseDrawerEnv(_DrawerEnv):
    """Close the open drawer below 1 % and bring the arm back to rest (module docstring)."""

    subtask: ClassVar[str] = "close"
    nominal_standoff = (-0.97, 0.0, 0.0)

    def _initial_open_fraction(self, rng: Any, b: int) -> np.ndarray:
        return rng.uniform(0.6, 1.0).reshape(b)

    def task_goal_pos(self) -> torch.Tensor:
        return torch.as_tensor(self.handle_pos_at(0.0), device=self.device)

    def _task_success(
        self, snap: dict[str, np.ndarray], is_grasped: np.ndarray
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        frac = self._open_fraction()
        closed = frac < CLOSE_THRESH_FRAC
        return closed, {"drawer_done": closed, "open_fraction": frac}

    def _progress(self, open_fraction: np.ndarray) -> np.ndarray:
        return np.clip(1.0 - open_fraction, 0.0, 1.0)
