"""Whole-body scripted experts for the built-in scenes (`geohat_data.sim.envs`).

Each expert is a per-env phase machine over privileged simulator state (object, goal and drawer
poses read from the env), driving every part of Fetch through `pd_joint_delta_pos`:

- base: a heading-then-distance P controller to a standoff pose in front of the work object
  (turn towards the target, drive while roughly facing it, then turn to the final yaw); it may
  reverse, which the drawer tasks use to pull and push;
- head: pan / tilt pointed at the work area while working, back to the rest pose at the end;
- arm: damped-least-squares IK on the 7-joint chain torso_lift_link -> gripper_link (parsed
  with pytorch_kinematics from Fetch's `fetch_torso_up.urdf`, evaluated in numpy), tracking a
  Cartesian waypoint that moves in straight lines at a bounded speed; free moves (to a "ready"
  posture, back to rest) are straight lines in joint space;
- gripper: +1 open, -1 closed; torso held at the rest keyframe's height.

`pd_joint_delta_pos` adds each arm / body delta to the current joint positions, so a zero action
under load drifts: every step re-emits the delta towards the held joint target. Action layout
(13, normalized to [-1, 1]): arm 7 (delta rad / 0.1), gripper 1, body 3 (head_pan, head_tilt,
torso_lift deltas / 0.1), base 2 (forward m/s / 1.0, yaw rate rad/s / 3.14).

Episodes end at rest: the MS-HAB success checkers need the arm back at the rest keyframe and
the robot static, so every expert finishes by folding the arm and stopping.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geohat_data.arrays import to_numpy
from geohat_data.pose import pose_to_matrix, quat_to_matrix, quat_yaw, rotation_log, wrap_angle
from geohat_data.robots import fetch

# Task geometry (m). The gripper_link origin sits between the fingers; the finger pads reach
# 0.031 m beyond it along the approach (+x) axis.
REACH_TOP_DOWN = 0.60  # base centre -> cube, horizontally, for top-down grasps
REACH_DRAWER = 0.65  # base centre -> handle bar, top-down grasps
PREGRASP_HEIGHT = 0.12  # above the cube / goal before descending
GRASP_DZ = 0.015  # gripper above the cube centre at the grasp, so the fingertips clear the table
# Finger target while straddling the handle bar: 0.03 m per finger (gripper action 0.333), so
# the finger behind the bar clears the drawer front 6 cm behind the bar's centre.
HANDLE_OPEN = 1.0 / 3.0
LOST_HANDLE_DIST = 0.04  # gripper this far from the bar centre: the handle slipped out
PULL_SPEED = 0.015  # m per control step while pulling / pushing the drawer
BASE_CONTROLLERS = ("heading", "polar")
GRASP_YAWS = ("cube_face", "base")
PHASE_RULES = ("sequence", "state")
BASE_AFTER_APPROACH = ("track", "hold")
APPROACH_TOLERANCE = (0.03, 0.05)  # default (m, rad) of the standoff that ends the approach
# phases "state" (pick): the gripper counts as over the cube within this horizontal distance,
# the base as close enough to reach from within this distance / yaw of its standoff, and the
# fingers as open above this summed finger opening (m; fully open ~0.10).
STATE_NEAR_M = 0.02
STATE_REACH_M, STATE_REACH_YAW = 0.15, 0.3
STATE_FINGERS_OPEN_M = 0.06
# Polar base controller gains (1/s): v = K_RHO rho cos(alpha), w = K_ALPHA alpha + K_BETA beta.
POLAR_K_RHO = 1.5
POLAR_K_ALPHA = 5.0
POLAR_K_BETA = -1.5
# Within this distance of the standoff the polar controller only turns to the final yaw and
# holds the distance along the heading (m); the heading controller does so within 0.04 m.
# With these gains the arm's pull on a drawer handle pushes the base out of reach (open fails):
# the drawer tasks keep the heading controller.
SETTLE_RADIUS_M = 0.02
DRAWER_OVERSHOOT = 0.01  # pull / push this far past the joint limit so it is reached
HEAD_PAN_RANGE = (-fetch.HEAD_PAN_LIMIT, fetch.HEAD_PAN_LIMIT)  # default (rad), the joint's


# IK seeds for the ready postures (arm joint order): elbow out to the right like the rest
# keyframe, and two elbow-up folds.
READY_SEEDS = (
    (-0.8, -0.3, 1.5, 1.5, 0.0, 1.2, 0.0),
    (0.0, -0.5, 0.0, 1.5, 0.0, 1.2, 0.0),
    (-0.4, -0.6, 0.7, 1.6, -0.7, 0.8, 0.6),
)


# ---------------------------------------------------------------------------- kinematics
class FetchArmKinematics:
    """Forward kinematics, Jacobian and damped-least-squares IK of Fetch's arm, gripper_link in
    the torso_lift_link frame (m, rad).

    The chain is parsed once with pytorch_kinematics (joint order = `ARM_JOINTS`); evaluation is
    plain numpy, ~20x faster than pytorch_kinematics' torch Jacobian for one 7-joint chain.
    """

    def __init__(self) -> None:
        import pytorch_kinematics as pk
        from mani_skill import PACKAGE_ASSET_DIR

        urdf = f"{PACKAGE_ASSET_DIR}/robots/fetch/fetch_torso_up.urdf"
        # pytorch_kinematics logs every unknown URDF tag of Fetch's file; they are harmless.
        level = logging.root.manager.disable
        logging.disable(logging.WARNING)
        try:
            with open(urdf, "rb") as f:
                chain = pk.build_serial_chain_from_urdf(
                    f.read(), end_link_name="gripper_link", root_link_name="torso_lift_link"
                )
        finally:
            logging.disable(level)
        self.joint_names = tuple(chain.get_joint_parameter_names())
        if self.joint_names != fetch.ARM_JOINTS:
            raise RuntimeError(f"unexpected Fetch arm chain {self.joint_names}")
        self._offsets: list[np.ndarray] = []
        self._axes: list[int | None] = []  # index of the unit rotation axis, None if fixed
        for frame in chain._serial_frames:
            joint = frame.joint
            off = np.eye(4)
            if joint.offset is not None:
                off = to_numpy(joint.offset.get_matrix()[0], np.float64)
            self._offsets.append(off)
            if joint.joint_type == "revolute":
                axis = to_numpy(joint.axis)
                k = int(np.argmax(np.abs(axis)))
                if not np.isclose(abs(axis[k]), 1.0) or axis[k] < 0:
                    raise RuntimeError(f"unsupported joint axis {axis} of {joint.name}")
                self._axes.append(k)
            else:
                self._axes.append(None)
        low, high = (np.asarray(v, dtype=np.float64) for v in chain.get_joint_limits())
        # pytorch_kinematics reports continuous (roll) joints as [0, 0]: unlimited.
        unlimited = (low == 0) & (high == 0)
        self.lower = np.where(unlimited, -np.inf, low)
        self.upper = np.where(unlimited, np.inf, high)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(4x4 gripper pose in the torso frame, 6x7 geometric Jacobian [linear; angular])."""
        t = np.eye(4)
        origins, axes = [], []
        i = 0
        for off, k in zip(self._offsets, self._axes, strict=True):
            t = t @ off
            if k is None:
                continue
            axes.append(t[:3, k].copy())
            origins.append(t[:3, 3].copy())
            c, s = np.cos(q[i]), np.sin(q[i])
            r = np.eye(4)
            a, b = [(1, 2), (2, 0), (0, 1)][k]
            r[a, a], r[a, b], r[b, a], r[b, b] = c, -s, s, c
            t = t @ r
            i += 1
        jac = np.zeros((6, len(axes)))
        for j, (z, o) in enumerate(zip(axes, origins, strict=True)):
            jac[:3, j] = np.cross(z, t[:3, 3] - o)
            jac[3:, j] = z
        return t, jac

    def ik(
        self,
        target: np.ndarray,
        q0: np.ndarray,
        iters: int = 8,
        damping: float = 0.05,
        rot_weight: float = 0.4,
        max_step: float = 0.25,
        q_pref: np.ndarray | None = None,
        null_gain: float = 0.05,
    ) -> tuple[np.ndarray, float, float]:
        """Joint vector reaching the 4x4 `target` (torso frame) from `q0`: damped least squares
        with a weighted orientation error, per-iteration step clamp (rad), joint limits and an
        optional null-space pull towards `q_pref`. Returns (q, position error m, angle rad)."""
        q = np.array(q0, dtype=np.float64)
        w = np.array([1, 1, 1, rot_weight, rot_weight, rot_weight])
        pos_err = rot_err = np.inf
        for _ in range(iters):
            t, jac = self.fk(q)
            e_pos = target[:3, 3] - t[:3, 3]
            e_rot = rotation_log(target[:3, :3] @ t[:3, :3].T)
            pos_err, rot_err = float(np.linalg.norm(e_pos)), float(np.linalg.norm(e_rot))
            if pos_err < 5e-4 and rot_err < 5e-3:
                break
            jw = jac * w[:, None]
            jj = jw @ jw.T + damping**2 * np.eye(6)
            dq = jw.T @ np.linalg.solve(jj, np.concatenate([e_pos, e_rot]) * w)
            if q_pref is not None:
                j_pinv = jw.T @ np.linalg.inv(jj)
                dq += (np.eye(len(q)) - j_pinv @ jw) @ (null_gain * (q_pref - q))
            m = np.abs(dq).max()
            if m > max_step:
                dq *= max_step / m
            q = np.clip(q + dq, self.lower, self.upper)
        return q, pos_err, rot_err


def top_down_rotation(closing_yaw: float) -> np.ndarray:
    """Gripper orientation (world) pointing straight down, fingers closing along the horizontal
    direction at `closing_yaw` (rad)."""
    x = np.array([0.0, 0.0, -1.0])
    y = np.array([np.cos(closing_yaw), np.sin(closing_yaw), 0.0])
    return np.stack([x, y, np.cross(x, y)], axis=1)


# ---------------------------------------------------------------------------- commands
@dataclass
class _Command:
    """What one env should do this step (targets; the executor turns them into actions)."""

    base: tuple[float, float, float] | None = None  # world (x, y, yaw) or None = stop
    # Track the base target along the current heading only (no turning towards it): for
    # pulling / pushing, where the target moves straight along the base's own axis.
    base_track: bool = False
    arm_joint: np.ndarray | None = None  # 7 joint targets (rad), straight joint-space line
    arm_pos: np.ndarray | None = None  # gripper target position (world, m) ...
    arm_rot: np.ndarray | None = None  # ... and orientation (3x3 world)
    arm_speed: float = 0.03  # waypoint speed (m per step)
    gripper: float = 1.0
    look_at: np.ndarray | None = None  # world point for the head camera, None = rest


@dataclass
class _Plan:
    """Per-env memory of the phase machine."""

    phase: str = "approach"
    t: int = 0  # steps spent in the current phase
    waypoint: np.ndarray | None = None  # current Cartesian waypoint of the gripper (world)
    q_des: np.ndarray | None = None  # last IK solution (warm start)
    data: dict[str, Any] = field(default_factory=dict)
    retries: int = 0

    def goto(self, phase: str) -> None:
        self.phase, self.t, self.waypoint = phase, 0, None


@dataclass
class _State:
    """Privileged state of one env (world frame unless noted; m, rad)."""

    qpos: np.ndarray  # (15,) sim qpos: base x, y, yaw, then the rest
    arm_q: np.ndarray  # (7,) in fetch.ARM_JOINTS order
    torso: np.ndarray  # 4x4 torso_lift_link pose
    gripper: np.ndarray  # (7,) gripper_link pose
    obj: np.ndarray  # (7,) task object pose (cube or handle)
    goal: np.ndarray  # (3,) goal position
    grasped: bool
    extra: dict[str, Any]

    @property
    def base(self) -> np.ndarray:
        return self.qpos[:3]


# ---------------------------------------------------------------------------- the expert
class ScriptedExpert:
    """Whole-body scripted expert for the built-in pick / place / open / close scenes.

    `task` is the env's `subtask` ("pick", "place", "open", "close"); None reads it from the env
    at `reset`. Deterministic: the same seed gives the same episode.
    """

    name = "scripted"

    def __init__(
        self,
        task: str | None = None,
        base_gain: float = 3.0,
        yaw_gain: float = 4.0,
        base_speed: float = 0.8,
        yaw_speed: float = 2.5,
        ik_iters: int = 8,
        standoff_noise: tuple[float, float, float] = (0.0, 0.0, 0.0),
        base_controller: str = "heading",
        grasp_yaw: str = "cube_face",
        phases: str = "sequence",
        base_after_approach: str = "track",
        approach_tolerance: tuple[float, float] = APPROACH_TOLERANCE,
        head_pan_range_rad: tuple[float, float] = HEAD_PAN_RANGE,
        base_ramp_steps: int = 0,
    ) -> None:
        if task is not None and task not in ("pick", "place", "open", "close"):
            raise ValueError(f"unknown scripted task '{task}'")
        if base_controller not in BASE_CONTROLLERS:
            raise ValueError(
                f"base_controller must be one of {BASE_CONTROLLERS}, got {base_controller!r}"
            )
        # "heading": turn to face the target, drive, then turn to the final yaw (a switch a
        # policy must time to the step). "polar": one smooth law of the pose error in polar
        # coordinates (Siegwart et al., Autonomous Mobile Robots, 3.6.2), continuous in the
        # state except within SETTLE_RADIUS_M of the target.
        self.base_controller = base_controller
        if grasp_yaw not in GRASP_YAWS:
            raise ValueError(f"grasp_yaw must be one of {GRASP_YAWS}, got {grasp_yaw!r}")
        # "cube_face": the fingers close across the cube face nearest the base's left axis, so
        # the wrist follows the cube's yaw. "base": they close along the base's left axis
        # whatever the cube's yaw (on an edge or corner, turning the cube as they close): a
        # grasp that needs the cube's position only.
        self.grasp_yaw = grasp_yaw
        if phases not in PHASE_RULES:
            raise ValueError(f"phases must be one of {PHASE_RULES}, got {phases!r}")
        # "sequence": the phase machine advances on its own conditions and timers (approach ends
        # only at its own base standoff). "state" (pick; a labeller for states it did not reach
        # itself, as DAgger asks): each step first moves a reaching phase to the one the state
        # is in (grasped: lift; fingers open at grasp height over the cube: close; over the cube
        # below the pregrasp height: descend; base within reach of the standoff: pregrasp), so
        # a policy's own progress is continued instead of undone.
        self.phases = phases
        if base_after_approach not in BASE_AFTER_APPROACH:
            raise ValueError(
                f"base_after_approach must be one of {BASE_AFTER_APPROACH}, "
                f"got {base_after_approach!r}"
            )
        # "track": while the arm reaches, the base keeps settling onto its standoff (base and
        # arm share the last centimetres). "hold": the base stops where the approach ended
        # (within `approach_tolerance` of the standoff) and the arm alone makes up the
        # difference, so a policy sees one base behaviour near the object: stand still.
        self.base_after_approach = base_after_approach
        # (m, rad) of the standoff within which the approach ends (the arm at its ready pose).
        self.approach_tolerance = tuple(float(x) for x in approach_tolerance)
        if len(self.approach_tolerance) != 2 or min(self.approach_tolerance) <= 0:
            raise ValueError(f"approach_tolerance must be (m, rad) > 0, got {approach_tolerance}")
        # Where the head may pan towards the work area (rad; + is left; default Fetch's own
        # limits). The resting upper arm sits in the head's right half-view: panned right
        # towards a cube on that side, the head sees the arm instead (the cube hidden in 30-40 %
        # of the pick demonstrations at steps 3-10). A range that stops short of the right
        # leaves the turn to the base.
        low, high = (float(x) for x in head_pan_range_rad)
        if not -fetch.HEAD_PAN_LIMIT <= low <= high <= fetch.HEAD_PAN_LIMIT:
            raise ValueError(
                f"head_pan_range_rad must be (low, high) within +-{fetch.HEAD_PAN_LIMIT}, "
                f"got {head_pan_range_rad}"
            )
        self.head_pan_range_rad = (low, high)
        # 0: the base drives at once. N: its command is scaled by (t + 1) / N over the first N
        # steps of the approach, so it covers little ground while the cameras still find the
        # object (the polar base covers half its way in the first ~10 steps, where the head
        # sees the cube least well); the arm's rise from rest, at full speed then, tells a
        # policy how far into the ramp it is.
        if int(base_ramp_steps) != base_ramp_steps or base_ramp_steps < 0:
            raise ValueError(f"base_ramp_steps must be an integer >= 0, got {base_ramp_steps}")
        self.base_ramp_steps = int(base_ramp_steps)
        self.task = task
        self.base_gain = base_gain
        self.yaw_gain = yaw_gain
        self.base_speed = base_speed
        self.yaw_speed = yaw_speed
        self.ik_iters = ik_iters
        # Half-ranges (reach m, lateral m, yaw rad) of a per-episode offset of the pick / place
        # base standoff: demonstrations that reach from where a policy's base may stop.
        self.standoff_noise = tuple(float(x) for x in standoff_noise)
        if len(self.standoff_noise) != 3 or min(self.standoff_noise) < 0:
            raise ValueError(f"standoff_noise must be 3 half-ranges >= 0, got {standoff_noise}")
        self.kin = FetchArmKinematics()
        self._plans: dict[int, _Plan] = {}
        self._ready: dict[str, np.ndarray] = {}
        self._index: dict[str, Any] | None = None

    # ------------------------------------------------------------------ protocol
    def reset(self, env: Any, obs: dict[str, Any], env_ids: np.ndarray) -> None:
        """Start the phase machine over for `env_ids` (just reset)."""
        u = env.unwrapped
        if self.task is None:
            self.task = str(getattr(u, "subtask", ""))
            if self.task not in ("pick", "place", "open", "close"):
                raise ValueError(f"env {type(u).__name__} has no built-in subtask")
        if self._index is None:
            names = [j.name for j in u.agent.robot.get_active_joints()]

            def idx(joint: str) -> int:
                return next(i for i, n in enumerate(names) if n.endswith(joint))

            self._index = {
                "arm": np.array([idx(n) for n in fetch.ARM_JOINTS]),
                "body": np.array([idx(n) for n in fetch.BODY_JOINTS]),
            }
        if self.phases == "state" and self.task != "pick":
            raise ValueError(f"phases 'state' is written for pick only, not '{self.task}'")
        for i in np.asarray(env_ids).reshape(-1).tolist():
            self._plans[int(i)] = _Plan()

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        """(num_envs, 13) float32 actions for the current state."""
        u = env.unwrapped
        states = self._read_states(u, obs)
        out = np.zeros((len(states), 13), dtype=np.float32)
        step = {
            "pick": self._pick,
            "place": self._place,
            "open": self._drawer,
            "close": self._drawer,
        }[self.task]
        for i, s in enumerate(states):
            plan = self._plans.setdefault(i, _Plan())
            cmd = step(plan, s)
            out[i] = self._execute(plan, s, cmd)
            plan.t += 1
        return out

    def describe(self) -> dict[str, Any]:
        """JSON-serializable description for episode metadata."""
        return {
            "type": "scripted",
            "name": self.name,
            "task": self.task,
            "base_gain": self.base_gain,
            "yaw_gain": self.yaw_gain,
            "base_speed": self.base_speed,
            "yaw_speed": self.yaw_speed,
            "ik_iters": self.ik_iters,
            "ik": "numpy DLS on fetch_torso_up.urdf (torso_lift_link -> gripper_link)",
            # Only when not the default, so stores collected before the option still resume.
            **(
                {}
                if self.base_controller == "heading"
                else {"base_controller": self.base_controller}
            ),
            **({} if self.grasp_yaw == "cube_face" else {"grasp_yaw": self.grasp_yaw}),
            **({} if self.phases == "sequence" else {"phases": self.phases}),
            **(
                {}
                if self.base_after_approach == "track"
                else {"base_after_approach": self.base_after_approach}
            ),
            **(
                {}
                if self.approach_tolerance == APPROACH_TOLERANCE
                else {"approach_tolerance": list(self.approach_tolerance)}
            ),
            **(
                {}
                if self.head_pan_range_rad == HEAD_PAN_RANGE
                else {"head_pan_range_rad": list(self.head_pan_range_rad)}
            ),
            **({} if self.base_ramp_steps == 0 else {"base_ramp_steps": self.base_ramp_steps}),
        }

    # ------------------------------------------------------------------ state
    def _read_states(self, u: Any, obs: Any) -> list[_State]:
        agent = u.agent
        assert self._index is not None, "reset() first"
        qpos = to_numpy(agent.robot.get_qpos(), np.float64)
        torso = to_numpy(agent.torso_lift_link.pose.raw_pose, np.float64)
        gripper = to_numpy(agent.tcp.pose.raw_pose, np.float64)
        obj = to_numpy(u.task_object_pose().raw_pose, np.float64)
        goal = to_numpy(u.task_goal_pos(), np.float64)
        grasped = None
        if isinstance(obs, dict) and "is_grasped" in obs.get("extra", {}):
            grasped = to_numpy(obs["extra"]["is_grasped"], np.float64).reshape(-1) > 0.5
        else:
            grasped = (
                to_numpy(agent.is_grasping(u.grasp_target(), max_angle=30), np.float64).reshape(-1)
                > 0.5
            )
        n = qpos.shape[0]
        extra: list[dict[str, Any]] = [{} for _ in range(n)]
        if self.task in ("open", "close"):
            cab = to_numpy(u.cabinet.pose.raw_pose, np.float64)
            opening = to_numpy(u.drawer_qpos(), np.float64).reshape(-1)
            for i in range(n):
                r = quat_to_matrix(cab[i, 3:])
                extra[i] = {
                    "cab_yaw": float(np.arctan2(r[1, 0], r[0, 0])),
                    "opening": float(opening[i]),
                    "travel": float(u.cabinet.get_qlimits()[i, 0, 1]),
                }
        return [
            _State(
                qpos=qpos[i],
                arm_q=qpos[i, self._index["arm"]],
                torso=pose_to_matrix(torso[i]),
                gripper=gripper[i],
                obj=obj[i],
                goal=goal[i],
                grasped=bool(grasped[i]),
                extra=extra[i],
            )
            for i in range(n)
        ]

    # ------------------------------------------------------------------ helpers
    def _ready_q(self, key: str, rot_base: np.ndarray, pos_base: np.ndarray) -> np.ndarray:
        """A "ready" arm posture holding the gripper at `pos_base` with orientation `rot_base`
        (base frame, torso at rest height), solved once per expert. Of the IK solutions from a
        few seeds (the rest keyframe itself is a poor seed: the wrist flips) it keeps the one
        nearest the rest keyframe, which is elbow-out to the right and so also keeps the
        forearm out of the head camera's view of the work area."""
        if key not in self._ready:
            torso_in_base = np.eye(4)
            torso_in_base[:3, 3] = [-0.086875, 0.0, 0.37743 + fetch.REST_QPOS[3]]
            target = np.eye(4)
            target[:3, :3] = rot_base
            target[:3, 3] = pos_base
            target = np.linalg.inv(torso_in_base) @ target
            rest = fetch.REST_QPOS[[5, 7, 8, 9, 10, 11, 12]]
            best, best_cost = None, np.inf
            for seed in READY_SEEDS:
                q, ep, er = self.kin.ik(target, np.array(seed, float), iters=300)
                cost = float(np.abs(q - rest).max()) + 100.0 * (ep > 1e-3 or er > 1e-2)
                if cost < best_cost:
                    best, best_cost = q, cost
            self._ready[key] = best
        return self._ready[key]

    def _base_err(self, s: _State, target: tuple[float, float, float]) -> tuple[float, float]:
        d = float(np.hypot(target[0] - s.base[0], target[1] - s.base[1]))
        return d, float(abs(wrap_angle(target[2] - s.base[2])))

    def _gripper_err(self, plan: _Plan, s: _State, target: np.ndarray) -> float:
        return float(np.linalg.norm(s.gripper[:3] - target))

    def _episode_standoff(
        self, plan: _Plan, s: _State, point: np.ndarray, reach: float
    ) -> tuple[float, float, float]:
        """The standoff facing +x with `point` `reach` ahead, moved by this episode's offset
        (drawn once per episode from the object's start position, so a seed gives one episode)."""
        if "standoff_offset" not in plan.data:
            offset = np.zeros(3)
            if any(self.standoff_noise):
                key = np.round(np.asarray(s.obj[:3], dtype=np.float64) * 1e4).astype(np.int64)
                rng = np.random.default_rng([int(k) & 0xFFFFFFFF for k in key])
                offset = rng.uniform(-1.0, 1.0, 3) * np.array(self.standoff_noise)
            plan.data["standoff_offset"] = offset
        d_reach, d_lateral, d_yaw = plan.data["standoff_offset"]
        target = np.asarray(point, dtype=np.float64) + np.array(
            [-d_lateral * np.sin(d_yaw), d_lateral * np.cos(d_yaw), 0.0]
        )
        return self._standoff(target, float(d_yaw), reach + float(d_reach))

    @staticmethod
    def _standoff(point: np.ndarray, yaw: float, reach: float) -> tuple[float, float, float]:
        """Base pose facing `yaw` with `point` `reach` metres straight ahead."""
        return (
            float(point[0] - reach * np.cos(yaw)),
            float(point[1] - reach * np.sin(yaw)),
            float(yaw),
        )

    # ------------------------------------------------------------------ pick
    def _pick(self, plan: _Plan, s: _State) -> _Command:
        cube = s.obj[:3]
        standoff = self._episode_standoff(plan, s, cube, REACH_TOP_DOWN)
        rot = top_down_rotation(self._closing_yaw(s))
        ready = self._ready_q(
            "top_down", top_down_rotation(np.pi / 2), np.array([REACH_TOP_DOWN, 0.0, 0.88])
        )
        look = cube
        above = cube + np.array([0.0, 0.0, PREGRASP_HEIGHT])
        reach_base = self._reach_base(standoff)
        if self.phases == "state" and plan.phase in ("approach", "pregrasp", "descend"):
            self._pick_phase_from_state(plan, s, standoff, rot)
        if plan.phase == "approach":
            if self._approached(s, standoff, ready):
                plan.goto("pregrasp")
            return _Command(base=standoff, arm_joint=ready, gripper=1.0, look_at=look)
        if plan.phase == "pregrasp":
            if self._gripper_err(plan, s, above) < 0.015 or plan.t > 40:
                plan.goto("descend")
                plan.data["grasp_rot"] = rot
            return _Command(base=reach_base, arm_pos=above, arm_rot=rot, look_at=look)
        if plan.phase == "descend":
            grasp = cube + np.array([0.0, 0.0, GRASP_DZ])
            if self._gripper_err(plan, s, grasp) < 0.006 or plan.t > 25:
                plan.goto("close")
                plan.data["grasp_pos"] = grasp
            return _Command(
                base=reach_base, arm_pos=grasp, arm_rot=plan.data["grasp_rot"], arm_speed=0.015,
                look_at=look,
            )  # fmt: skip
        if plan.phase == "close":
            if plan.t >= 6:
                plan.goto("lift")
            return _Command(
                base=reach_base, arm_pos=plan.data["grasp_pos"], arm_rot=plan.data["grasp_rot"],
                gripper=-1.0, look_at=look,
            )  # fmt: skip
        if plan.phase == "lift":
            lift = plan.data["grasp_pos"] + np.array([0.0, 0.0, 0.12])
            if plan.t >= 4 and not s.grasped:
                return self._retry(plan, "pregrasp", s)
            if self._gripper_err(plan, s, lift) < 0.02 or plan.t > 20:
                plan.goto("rest")
            return _Command(
                base=None, arm_pos=lift, arm_rot=plan.data["grasp_rot"], arm_speed=0.02,
                gripper=-1.0, look_at=look,
            )  # fmt: skip
        # rest: fold the arm back with the cube, head to rest, base still
        if plan.t >= 4 and not s.grasped and plan.retries < 2:
            return self._retry(plan, "pregrasp", s)
        return _Command(arm_joint=fetch.REST_QPOS[[5, 7, 8, 9, 10, 11, 12]], gripper=-1.0)

    def _pick_phase_from_state(
        self, plan: _Plan, s: _State, standoff: tuple[float, float, float], rot: np.ndarray
    ) -> None:
        """phases "state": move a reaching phase to the one the state is in (see __init__)."""
        cube, g = s.obj[:3], s.gripper[:3]
        near = float(np.linalg.norm(g[:2] - cube[:2])) < STATE_NEAR_M
        dz = float(g[2] - cube[2])
        fingers = float(s.qpos[fetch.R_FINGER] + s.qpos[fetch.L_FINGER])
        d, dyaw = self._base_err(s, standoff)
        if s.grasped:
            phase = "lift"
        elif near and dz < GRASP_DZ + 0.01 and fingers > STATE_FINGERS_OPEN_M:
            phase = "close"
        elif near and dz < PREGRASP_HEIGHT + 0.03:
            phase = "descend"
        elif d < STATE_REACH_M and dyaw < STATE_REACH_YAW:
            phase = "pregrasp"
        else:
            phase = "approach"
        if phase == plan.phase:
            return
        plan.goto(phase)
        if phase == "lift":  # grasped its own way: lift from where the gripper is
            plan.data["grasp_pos"] = g.copy()
            plan.data["grasp_rot"] = quat_to_matrix(s.gripper[3:7])
        elif phase in ("close", "descend"):
            plan.data["grasp_pos"] = cube + np.array([0.0, 0.0, GRASP_DZ])
            plan.data["grasp_rot"] = rot

    def _closing_yaw(self, s: _State) -> float:
        """Finger closing direction for the cube: one of its face normals (yaw + k * 90 deg),
        the one nearest the base's left axis so the wrist turns least; with grasp_yaw "base"
        the base's left axis itself."""
        ref = s.base[2] + np.pi / 2
        if self.grasp_yaw == "base":
            return float(ref)
        cube_yaw = float(quat_yaw(s.obj[3:7]))
        k = np.round(wrap_angle(ref - cube_yaw) / (np.pi / 2))
        return float(cube_yaw + k * np.pi / 2)

    def _approached(
        self, s: _State, standoff: tuple[float, float, float], ready: np.ndarray
    ) -> bool:
        """The approach is over: the base within `approach_tolerance` of `standoff`, the arm
        within 0.2 rad of its `ready` posture."""
        d, dyaw = self._base_err(s, standoff)
        d_max, yaw_max = self.approach_tolerance
        return d < d_max and dyaw < yaw_max and np.abs(s.arm_q - ready).max() < 0.2

    def _reach_base(
        self, standoff: tuple[float, float, float]
    ) -> tuple[float, float, float] | None:
        """The base command while the arm reaches: the standoff ("track") or stop ("hold")."""
        return None if self.base_after_approach == "hold" else standoff

    def _retry(self, plan: _Plan, phase: str, s: _State) -> _Command:
        plan.retries += 1
        plan.goto(phase)
        return _Command(base=None, arm_pos=s.gripper[:3] + [0, 0, 0.03], gripper=1.0)

    # ------------------------------------------------------------------ place
    def _place(self, plan: _Plan, s: _State) -> _Command:
        goal = s.goal
        standoff = self._standoff(goal, 0.0, REACH_TOP_DOWN)
        rot = top_down_rotation(s.base[2] + np.pi / 2)
        ready = self._ready_q(
            "top_down", top_down_rotation(np.pi / 2), np.array([REACH_TOP_DOWN, 0.0, 0.88])
        )
        # Where the gripper must be for the cube (held off-centre, maybe) to be at `p`.
        offset = s.obj[:3] - s.gripper[:3]
        reach_base = self._reach_base(standoff)
        if plan.phase == "approach":
            if self._approached(s, standoff, ready):
                plan.goto("pre")
            return _Command(base=standoff, arm_joint=ready, gripper=-1.0, look_at=goal)
        if plan.phase == "pre":
            above = goal + np.array([0.0, 0.0, 0.08]) - offset
            if self._gripper_err(plan, s, above) < 0.015 or plan.t > 40:
                plan.goto("lower")
                plan.data["offset"] = offset
            return _Command(base=reach_base, arm_pos=above, arm_rot=rot, gripper=-1.0, look_at=goal)
        if plan.phase == "lower":
            target = goal + np.array([0.0, 0.0, 0.005]) - plan.data["offset"]
            # Never drive the fingertips (0.031 m past the gripper origin) into the table.
            target[2] = max(target[2], goal[2] + GRASP_DZ)
            if self._gripper_err(plan, s, target) < 0.006 or plan.t > 25:
                plan.goto("release")
                plan.data["release_pos"] = target
            return _Command(
                base=reach_base, arm_pos=target, arm_rot=rot, arm_speed=0.015, gripper=-1.0,
                look_at=goal,
            )  # fmt: skip
        if plan.phase == "release":
            if plan.t >= 5:
                plan.goto("retreat")
            return _Command(
                base=reach_base, arm_pos=plan.data["release_pos"], arm_rot=rot, gripper=1.0,
                look_at=goal,
            )  # fmt: skip
        if plan.phase == "retreat":
            up = plan.data["release_pos"] + np.array([0.0, 0.0, 0.10])
            if self._gripper_err(plan, s, up) < 0.02 or plan.t > 15:
                plan.goto("rest")
            return _Command(base=None, arm_pos=up, arm_rot=rot, arm_speed=0.02, look_at=goal)
        return _Command(arm_joint=fetch.REST_QPOS[[5, 7, 8, 9, 10, 11, 12]], gripper=1.0)

    # ------------------------------------------------------------------ open / close
    def _drawer(self, plan: _Plan, s: _State) -> _Command:
        """Open or close: grasp the horizontal handle bar from above with the fingers closing
        along the drawer axis, pull / push it with the whole body, release, lift, rest."""
        yaw = s.extra["cab_yaw"]
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])  # base forward = into the cabinet
        handle = s.obj[:3]
        rot = top_down_rotation(yaw)
        ready = self._ready_q(
            "drawer", top_down_rotation(0.0), np.array([REACH_DRAWER, 0.0, 0.74 + PREGRASP_HEIGHT])
        )
        opening = s.extra["opening"]
        if "standoff" not in plan.data or plan.phase in ("approach", "pregrasp", "reach"):
            plan.data["standoff"] = self._standoff(handle, yaw, REACH_DRAWER)
        standoff = plan.data["standoff"]
        above = handle + np.array([0.0, 0.0, PREGRASP_HEIGHT])
        reach_base = self._reach_base(standoff)
        if plan.phase == "approach":
            if self._approached(s, standoff, ready):
                plan.goto("pregrasp")
            return _Command(base=standoff, arm_joint=ready, gripper=HANDLE_OPEN, look_at=handle)
        if plan.phase == "pregrasp":
            if self._gripper_err(plan, s, above) < 0.015 or plan.t > 40:
                plan.goto("reach")
            return _Command(
                base=reach_base, arm_pos=above, arm_rot=rot, gripper=HANDLE_OPEN, look_at=handle
            )
        if plan.phase == "reach":
            if self._gripper_err(plan, s, handle) < 0.006 or plan.t > 25:
                plan.goto("grasp")
                plan.data["grasp_pos"] = handle.copy()
            return _Command(
                base=reach_base, arm_pos=handle, arm_rot=rot, arm_speed=0.015,
                gripper=HANDLE_OPEN, look_at=handle,
            )  # fmt: skip
        if plan.phase == "grasp":
            if plan.t >= 5:
                plan.goto("pull")
                plan.data.update(s=0.0, opening0=opening, done_t=0)
                if reach_base is None:  # held: pull / push from where the base stands
                    plan.data["standoff"] = (float(s.base[0]), float(s.base[1]), standoff[2])
            return _Command(
                base=reach_base, arm_pos=plan.data["grasp_pos"], arm_rot=rot, gripper=-1.0,
                look_at=handle,
            )  # fmt: skip
        if plan.phase == "pull":
            # Pull (open) or push (close) the handle along the drawer axis at PULL_SPEED; the
            # base follows so the arm keeps its posture, the arm takes up the base's lag.
            if self.task == "open":
                goal_s = -(s.extra["travel"] - plan.data["opening0"] + DRAWER_OVERSHOOT)
                done = opening >= s.extra["travel"] - 0.004
            else:
                goal_s = plan.data["opening0"] + DRAWER_OVERSHOOT
                done = opening <= 0.001
            step = float(np.clip(goal_s - plan.data["s"], -PULL_SPEED, PULL_SPEED))
            plan.data["s"] += step
            sv = plan.data["s"]
            # While pulling (pushing) only the finger behind (in front of) the bar presses, so
            # the two-finger grasp test may fail: the handle is lost when it is out of the hand.
            lost = np.linalg.norm(s.gripper[:3] - handle) > LOST_HANDLE_DIST
            if plan.t >= 2 and lost and not done and plan.retries < 2:
                return self._retry(plan, "pregrasp", s)
            if done:
                plan.data["done_t"] += 1
            if plan.data["done_t"] >= 1 or plan.t > 60:
                plan.goto("release")
            p_sd = np.array(standoff[:2]) + sv * fwd[:2]
            return _Command(
                base=(float(p_sd[0]), float(p_sd[1]), yaw), base_track=True,
                arm_pos=plan.data["grasp_pos"] + sv * fwd, arm_rot=rot, arm_speed=0.03,
                gripper=-1.0, look_at=handle,
            )  # fmt: skip
        if plan.phase == "release":
            # Centre the opening fingers on the bar (the push / pull left the hand pressed
            # against one side of it), so lifting away does not drag the drawer.
            if plan.t >= 4:
                plan.goto("retreat")
                plan.data["release_pos"] = handle.copy()
            return _Command(arm_pos=handle, arm_rot=rot, arm_speed=0.01, gripper=HANDLE_OPEN)
        if plan.phase == "retreat":
            up = plan.data["release_pos"] + np.array([0.0, 0.0, PREGRASP_HEIGHT])
            if self._gripper_err(plan, s, up) < 0.02 or plan.t > 15:
                plan.goto("rest")
            return _Command(arm_pos=up, arm_rot=rot, arm_speed=0.025, gripper=HANDLE_OPEN)
        return _Command(arm_joint=fetch.REST_QPOS[[5, 7, 8, 9, 10, 11, 12]], gripper=HANDLE_OPEN)

    # ------------------------------------------------------------------ executor
    def _execute(self, plan: _Plan, s: _State, cmd: _Command) -> np.ndarray:
        a = np.zeros(13)
        a[0:7] = self._arm_action(plan, s, cmd)
        a[7] = cmd.gripper
        a[8:11] = self._body_action(s, cmd.look_at)
        a[11:13] = self._base_action(s, cmd.base, cmd.base_track)
        if plan.phase == "approach" and plan.t < self.base_ramp_steps:
            a[11:13] *= (plan.t + 1) / self.base_ramp_steps
        return np.clip(a, -1.0, 1.0)

    def _arm_action(self, plan: _Plan, s: _State, cmd: _Command) -> np.ndarray:
        if cmd.arm_joint is not None:
            plan.q_des = None
            d = np.asarray(cmd.arm_joint) - s.arm_q
            # A straight line in joint space: every joint arrives at the same time.
            m = np.abs(d).max()
            scale = min(1.0, fetch.ARM_DELTA / m) if m > 0 else 1.0
            return d * scale / fetch.ARM_DELTA
        if cmd.arm_pos is None:
            # Hold: the IK target of last step, else where the arm is.
            q_hold = plan.q_des if plan.q_des is not None else s.arm_q
            return (q_hold - s.arm_q) / fetch.ARM_DELTA
        if plan.waypoint is None:
            plan.waypoint = s.gripper[:3].copy()
        step = np.asarray(cmd.arm_pos) - plan.waypoint
        n = np.linalg.norm(step)
        if n > cmd.arm_speed:
            step *= cmd.arm_speed / n
        plan.waypoint = plan.waypoint + step
        rot = cmd.arm_rot if cmd.arm_rot is not None else quat_to_matrix(s.gripper[3:7])
        target = np.eye(4)
        target[:3, :3] = rot
        target[:3, 3] = plan.waypoint
        target_torso = np.linalg.inv(s.torso) @ target
        seed = plan.q_des if plan.q_des is not None else s.arm_q
        q, _, _ = self.kin.ik(target_torso, seed, iters=self.ik_iters)
        plan.q_des = q
        return (q - s.arm_q) / fetch.ARM_DELTA

    def _body_action(self, s: _State, look_at: np.ndarray | None) -> np.ndarray:
        assert self._index is not None
        body_q = s.qpos[self._index["body"]]  # head_pan, head_tilt, torso
        target = fetch.REST_QPOS[[4, 6, 3]].copy()
        if look_at is not None:
            p = (np.linalg.inv(s.torso) @ np.append(look_at, 1.0))[:3] - fetch.HEAD_PAN_IN_TORSO
            pan = float(np.clip(np.arctan2(p[1], p[0]), *self.head_pan_range_rad))
            horiz = np.hypot(p[0], p[1]) - fetch.HEAD_TILT_IN_PAN[0]
            tilt = np.arctan2(-(p[2] - fetch.HEAD_TILT_IN_PAN[2]), max(horiz, 1e-3))
            target[0], target[1] = pan, float(np.clip(tilt, *fetch.HEAD_TILT_LIMITS))
        return np.clip((target - body_q) / fetch.BODY_DELTA, -1.0, 1.0)

    def _base_action(
        self, s: _State, target: tuple[float, float, float] | None, track: bool = False
    ) -> np.ndarray:
        if target is None:
            return np.zeros(2)
        x, y, yaw = s.base
        dx, dy = target[0] - x, target[1] - y
        d = float(np.hypot(dx, dy))
        if self.base_controller == "polar" and not track and d > SETTLE_RADIUS_M:
            v, w = self._polar_base(d, float(np.arctan2(dy, dx)), float(yaw), float(target[2]))
        elif d > 0.04 and not track and self.base_controller == "heading":
            # Heading first: turn towards the target (or away from it, reversing, when it lies
            # behind), drive only while roughly facing it.
            heading = np.arctan2(dy, dx)
            sign = 1.0
            if np.cos(heading - yaw) < 0 and d < 0.5:
                heading, sign = heading + np.pi, -1.0
            e = float(wrap_angle(heading - yaw))
            v = sign * self.base_gain * d * max(np.cos(e), 0.0) ** 4 if abs(e) < 0.6 else 0.0
            w = self.yaw_gain * e
        else:
            # At the standoff: turn to the final yaw, hold the distance along the heading.
            along = dx * np.cos(yaw) + dy * np.sin(yaw)
            v = self.base_gain * along
            w = self.yaw_gain * float(wrap_angle(target[2] - yaw))
        v = float(np.clip(v, -self.base_speed, self.base_speed))
        w = float(np.clip(w, -self.yaw_speed, self.yaw_speed))
        return np.array([v / fetch.BASE_V_MAX, w / fetch.BASE_W_MAX])

    @staticmethod
    def _polar_base(rho: float, heading: float, yaw: float, goal_yaw: float) -> tuple[float, float]:
        """(v m/s, w rad/s) of the polar pose controller: alpha = bearing of the target from
        the base's heading, beta = goal yaw minus the bearing; v = K_RHO rho cos(alpha),
        w = K_ALPHA alpha + K_BETA beta (K_RHO > 0, K_BETA < 0, K_ALPHA > K_RHO: converges to
        the pose along a smooth path). A target behind is reached reversing, with alpha
        measured from the base's back and no beta term."""
        alpha = float(wrap_angle(heading - yaw))
        if abs(alpha) <= np.pi / 2:
            beta = float(wrap_angle(goal_yaw - heading))
            return POLAR_K_RHO * rho * np.cos(alpha), POLAR_K_ALPHA * alpha + POLAR_K_BETA * beta
        alpha = float(wrap_angle(alpha + np.pi))
        return -POLAR_K_RHO * rho * np.cos(alpha), POLAR_K_ALPHA * alpha


def _floats(values: Any) -> tuple[float, ...]:
    return tuple(float(x) for x in values)


# Expert spec key -> how its value becomes the constructor argument (None: passed as is).
_SPEC_ARGS: dict[str, Any] = {
    "base_gain": None,
    "yaw_gain": None,
    "base_speed": None,
    "yaw_speed": None,
    "ik_iters": int,
    "standoff_noise": _floats,
    "base_controller": str,
    "grasp_yaw": str,
    "phases": str,
    "base_after_approach": str,
    "approach_tolerance": _floats,
    "head_pan_range_rad": _floats,
    "base_ramp_steps": int,
}


def make_scripted_expert(spec: dict[str, Any]) -> ScriptedExpert:
    """Factory for `experts.make_expert({"type": "scripted", "task": ..., ...})`."""
    kwargs = {
        key: spec[key] if convert is None else convert(spec[key])
        for key, convert in _SPEC_ARGS.items()
        if key in spec
    }
    return ScriptedExpert(task=spec.get("task"), **kwargs)
