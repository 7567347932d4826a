"""The built-in offline scenes (GeoHAT-{PickCube,PlaceCube,OpenDrawer,CloseDrawer}-v0) and their
scripted experts: MS-HAB observation interface, determinism, randomization, success semantics.

One state-obs env per task is shared by the module (creating one costs ~1 s); a single rendering
env checks the camera observations (the first rendering env in a process costs several seconds).
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("LP_NUM_THREADS", "1")

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mani_skill")
torch = pytest.importorskip("torch")

from geohat_data.robots.fetch import ARM_JOINTS  # noqa: E402
from geohat_data.sim.envs import BUILTIN_ENV_IDS  # noqa: E402
from geohat_data.sim.envs.drawer import DRAWER_TRAVEL  # noqa: E402
from geohat_data.sim.experts import make_expert  # noqa: E402
from geohat_data.sim.experts.base import Expert  # noqa: E402
from geohat_data.sim.experts.scripted import (  # noqa: E402
    BASE_AFTER_APPROACH,
    PHASE_RULES,
    REACH_TOP_DOWN,
    FetchArmKinematics,
    ScriptedExpert,
)

TASKS = ("pick", "place", "open", "close")
EXTRA_SHAPES = {
    "tcp_pose_wrt_base": 7,
    "obj_pose_wrt_base": 7,
    "goal_pos_wrt_base": 3,
    "is_grasped": 1,
}
ZERO = np.zeros(13, dtype=np.float32)


@pytest.fixture(scope="module")
def envs() -> Any:
    made: dict[str, Any] = {}

    def get(task: str) -> Any:
        if task not in made:
            made[task] = gym.make(BUILTIN_ENV_IDS[task], obs_mode="state_dict")
        return made[task]

    yield get
    for env in made.values():
        env.close()


def _flat(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for group, sub in obs.items():
        for key, value in sub.items():
            out[f"{group}/{key}"] = value.detach().cpu().numpy()
    return out


def _pick_to_success(
    env: Any, expert: ScriptedExpert, seed: int, at_close: Any, max_steps: int = 200
) -> tuple[Any, np.ndarray]:
    """Run the pick expert from `seed` until success: (at_close(obs) at its first close
    command, (T, 13) its actions). AssertionError if it does not succeed."""
    obs, _ = env.reset(seed=seed)
    expert.reset(env, obs, np.array([0]))
    captured, actions = None, []
    for _ in range(max_steps):
        action = expert.act(env, obs)
        actions.append(action[0].copy())
        if captured is None and action[0, 7] < 0:
            captured = at_close(obs)
        obs, _, _, _, info = env.step(np.clip(action[0], -1, 1))
        if bool(info["success"][0]):
            return captured, np.array(actions)
    raise AssertionError(f"seed {seed}: no success (phase {expert._plans[0].phase})")


def _cube_xy_in_base(obs: dict[str, Any]) -> np.ndarray:
    return obs["extra"]["obj_pose_wrt_base"][0, :2].cpu().numpy().copy()


def _hold_rest(env: Any) -> np.ndarray:
    """An action that keeps the gripper where it is (0 would move the fingers to 0.02 m)."""
    action = ZERO.copy()
    action[7] = (float(env.unwrapped.agent.robot.get_qpos()[0, -1]) - 0.02) / 0.03
    return action


def test_registered() -> None:
    for env_id in BUILTIN_ENV_IDS.values():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == 200


@pytest.mark.parametrize("task", TASKS)
def test_observation_interface(envs: Any, task: str) -> None:
    env = envs(task)
    u = env.unwrapped
    assert u.robot_uids == "fetch" and u.control_mode == "pd_joint_delta_pos"
    assert env.action_space.shape == (13,)
    # Only Fetch's own cameras are observation sensors.
    assert set(u._sensors) == {"fetch_head", "fetch_hand"}
    obs, info = env.reset(seed=3)
    assert set(obs) == {"agent", "extra"}
    assert obs["agent"]["qpos"].shape == (1, 12) and obs["agent"]["qvel"].shape == (1, 12)
    assert obs["agent"]["qpos"].dtype == torch.float32
    assert set(obs["extra"]) == set(EXTRA_SHAPES)
    for key, dim in EXTRA_SHAPES.items():
        assert obs["extra"][key].shape == (1, dim), key
        assert obs["extra"][key].dtype == torch.float32, key
    # qpos drops exactly the three virtual base joints.
    full = u.agent.robot.get_qpos()
    assert torch.equal(obs["agent"]["qpos"], full[:, 3:])
    # tcp pose is gripper_link in the base_link frame, unit quaternion.
    live = (u.agent.base_link.pose.inv() * u.agent.tcp.pose).raw_pose
    np.testing.assert_allclose(obs["extra"]["tcp_pose_wrt_base"][0, :3], live[0, :3], atol=1e-5)
    assert abs(float(torch.linalg.norm(obs["extra"]["tcp_pose_wrt_base"][0, 3:])) - 1) < 1e-5
    obj = (u.agent.base_link.pose.inv() * u.task_object_pose()).raw_pose
    np.testing.assert_allclose(obs["extra"]["obj_pose_wrt_base"][0, :3], obj[0, :3], atol=1e-5)
    for key in ("success", "fail", "is_grasped", "ee_rest", "robot_rest", "is_static"):
        assert info[key].dtype == torch.bool and info[key].shape == (1,), key
    assert not bool(info["success"][0])
    # The start is at rest (arm folded, static) but away from the work: the base must move.
    assert bool(info["ee_rest"][0]) and bool(info["robot_rest"][0])
    # (In place the cube starts in the hand: there the goal is what lies away from the base.)
    work = obs["extra"]["goal_pos_wrt_base" if task == "place" else "obj_pose_wrt_base"]
    assert float(torch.linalg.norm(work[0, :2])) > 0.75
    # Rewards are finite and within [0, 1] (normalized dense).
    _, reward, _, _, _ = env.step(_hold_rest(env))
    assert 0.0 <= float(reward[0]) <= 1.0


@pytest.mark.parametrize("task", TASKS)
def test_deterministic_and_randomized(envs: Any, task: str) -> None:
    env = envs(task)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, size=(5, 13)).astype(np.float32)

    def rollout(seed: int) -> list[dict[str, np.ndarray]]:
        obs, _ = env.reset(seed=seed)
        frames = [_flat(obs)]
        for a in actions:
            obs, *_ = env.step(a)
            frames.append(_flat(obs))
        return frames

    first, again = rollout(11), rollout(11)
    for a, b in zip(first, again, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    starts = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        base = env.unwrapped.agent.robot.get_qpos()[0, :3].numpy()
        work = obs["extra"]["goal_pos_wrt_base" if task == "place" else "obj_pose_wrt_base"]
        starts.append(np.concatenate([base, work[0].numpy()]))
    starts = np.stack(starts)
    # Base x, y, yaw and the object pose differ from seed to seed.
    assert np.all(np.ptp(starts[:, :5], axis=0) > 1e-3)


@pytest.mark.parametrize("task", ["open", "close"])
def test_drawer_success_follows_the_joint(envs: Any, task: str) -> None:
    env = envs(task)
    u = env.unwrapped
    obs, info = env.reset(seed=5)
    frac0 = float(info["open_fraction"][0])
    assert (frac0 == pytest.approx(0.0, abs=1e-6)) if task == "open" else frac0 >= 0.6
    assert not bool(info["success"][0])
    done, undone = (0.95, 0.5) if task == "open" else (0.0, 0.5)
    u.cabinet.set_qpos(torch.tensor([[done * DRAWER_TRAVEL]]))
    _, _, terminated, _, info = env.step(_hold_rest(env))
    assert bool(info["drawer_done"][0]) and bool(info["success"][0]) and bool(terminated[0])
    # Success is re-evaluated each step: undoing the drawer turns it off again.
    u.cabinet.set_qpos(torch.tensor([[undone * DRAWER_TRAVEL]]))
    _, _, _, _, info = env.step(_hold_rest(env))
    assert not bool(info["success"][0])
    # Success also needs the arm at rest: the joint alone is not enough.
    u.cabinet.set_qpos(torch.tensor([[done * DRAWER_TRAVEL]]))
    qpos = u.agent.robot.get_qpos().clone()
    qpos[0, 11] -= 0.5  # wrist_flex
    u.agent.robot.set_qpos(qpos)
    info = u.get_info()
    assert bool(info["drawer_done"][0]) and not bool(info["robot_rest"][0])
    assert not bool(info["success"][0])


def test_place_success_needs_release_at_goal(envs: Any) -> None:
    env = envs("place")
    u = env.unwrapped
    obs, info = env.reset(seed=2)
    # Like MS-HAB's place, the episode starts with the cube grasped, arm at rest.
    assert bool(info["is_grasped"][0]) and float(obs["extra"]["is_grasped"][0, 0]) == 1.0
    assert not bool(info["success"][0])
    goal = u.task_goal_pos()
    # Teleport the cube onto the goal, out of the hand (fingers opening): success.
    u.cube.set_pose(type(u.cube.pose).create_from_pq(p=goal))
    open_hand = ZERO.copy()
    open_hand[7] = 1.0
    for _ in range(3):
        _, _, _, _, info = env.step(open_hand)
    assert not bool(info["is_grasped"][0]) and bool(info["obj_at_goal"][0])
    assert bool(info["success"][0])
    # 0.2 m away from the goal (MS-HAB's radius is 0.15 m): no success.
    u.cube.set_pose(type(u.cube.pose).create_from_pq(p=goal + torch.tensor([[0.0, 0.2, 0.0]])))
    _, _, _, _, info = env.step(open_hand)
    assert not bool(info["obj_at_goal"][0]) and not bool(info["success"][0])


def test_kinematics_match_the_sim(envs: Any) -> None:
    env = envs("pick")
    u = env.unwrapped
    env.reset(seed=0)
    kin = FetchArmKinematics()
    names = [j.name for j in u.agent.robot.get_active_joints()]
    idx = [names.index(n) for n in ARM_JOINTS]
    rng = np.random.default_rng(1)
    for _ in range(3):
        qpos = u.agent.robot.get_qpos().clone()
        qpos[0, idx] = torch.as_tensor(rng.uniform(-1.0, 1.0, 7), dtype=torch.float32)
        u.agent.robot.set_qpos(qpos)
        sim = (u.agent.torso_lift_link.pose.inv() * u.agent.tcp.pose).raw_pose[0].numpy()
        t, _ = kin.fk(qpos[0, idx].numpy().astype(np.float64))
        np.testing.assert_allclose(t[:3, 3], sim[:3], atol=1e-3)
    # IK reaches a pose that FK produced.
    q_goal = np.array([0.2, -0.4, 0.3, 1.2, -0.2, 0.9, 0.1])
    target, _ = kin.fk(q_goal)
    q, pos_err, rot_err = kin.ik(target, q_goal + 0.2, iters=100)
    assert pos_err < 1e-3 and rot_err < 1e-2


def test_expert_protocol() -> None:
    expert = make_expert({"type": "scripted", "task": "pick"})
    assert isinstance(expert, ScriptedExpert) and isinstance(expert, Expert)
    json.dumps(expert.describe())
    with pytest.raises(ValueError):
        ScriptedExpert(task="juggle")


@pytest.mark.parametrize("task", TASKS)
def test_scripted_expert_succeeds(envs: Any, task: str) -> None:
    env = envs(task)
    expert = ScriptedExpert()  # reads the task from the env
    for seed in (100, 101):
        obs, _ = env.reset(seed=seed)
        expert.reset(env, obs, np.array([0]))
        success_step = None
        for t in range(1, 201):
            action = expert.act(env, obs)
            assert action.shape == (1, 13) and action.dtype == np.float32
            obs, _, _, truncated, info = env.step(np.clip(action[0], -1, 1))
            if bool(info["success"][0]):
                success_step = t
                break
            assert not bool(info["fail"][0])
        assert success_step is not None, f"{task} seed {seed}: phase {expert._plans[0].phase}"
    assert expert.task == task


def test_rgbd_observations() -> None:
    env = gym.make(BUILTIN_ENV_IDS["open"], obs_mode="rgbd")
    try:
        obs, _ = env.reset(seed=0)
        assert set(obs["sensor_data"]) == {"fetch_head", "fetch_hand"}
        assert set(obs["sensor_param"]) == {"fetch_head", "fetch_hand"}
        expert = ScriptedExpert()
        expert.reset(env, obs, np.array([0]))
        for _ in range(3):
            obs, *_ = env.step(expert.act(env, obs)[0])
        for cam in ("fetch_head", "fetch_hand"):
            rgb, depth = obs["sensor_data"][cam]["rgb"], obs["sensor_data"][cam]["depth"]
            assert rgb.shape == (1, 128, 128, 3) and rgb.dtype == torch.uint8
            assert depth.shape == (1, 128, 128, 1) and depth.dtype == torch.int16
            valid = depth[depth > 0]
            # mm; the floor runs out to the horizon, but the work area lies within PointMap range.
            assert int((valid <= 3000).sum()) > 1000
            params = obs["sensor_param"][cam]
            assert params["intrinsic_cv"].shape == (1, 3, 3)
            assert params["extrinsic_cv"].shape == (1, 3, 4)
            assert params["cam2world_gl"].shape == (1, 4, 4)
        assert obs["agent"]["qpos"].shape == (1, 12)
        assert set(obs["extra"]) == set(EXTRA_SHAPES)
    finally:
        env.close()


def test_envs_start_quiet_on_a_machine_without_cuda(capfd: pytest.CaptureFixture[str]) -> None:
    """ManiSkill's default render device is sapien_cuda; without CUDA it warns at every env
    start and falls back. The project's env factory asks for the machine's device instead."""
    from types import SimpleNamespace

    from geohat_data.sim.runtime import make_gym_env, with_render_backend

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the GPU renderer is the right default")
    assert with_render_backend({})["render_backend"] == "cpu"
    assert with_render_backend({"render_backend": "none"})["render_backend"] == "none"
    spec = SimpleNamespace(
        env_id=BUILTIN_ENV_IDS["pick"], env_kwargs={"obs_mode": "rgbd"}, setup_modules=()
    )
    capfd.readouterr()
    env = make_gym_env(spec)
    try:
        obs, _ = env.reset(seed=0)
        assert obs["sensor_data"]["fetch_head"]["rgb"].shape == (1, 128, 128, 3)
    finally:
        env.close()
    err = capfd.readouterr().err
    assert "sapien_cuda" not in err and "CUDA device was not found" not in err, err


def test_standoff_noise_varies_where_the_pick_expert_grasps(envs: Any) -> None:
    """With standoff_noise the pick expert stops its base at a per-episode offset and still
    succeeds: the cube at the close, in the base frame, moves off the nominal (0.60, 0) m by up to
    the half-ranges, and the same seed gives the same offset."""
    env = envs("pick")

    def grasp_in_base(expert: ScriptedExpert, seed: int) -> np.ndarray:
        return _pick_to_success(env, expert, seed, _cube_xy_in_base)[0]

    noisy = ScriptedExpert(standoff_noise=(0.08, 0.08, 0.15))
    spots = np.stack([grasp_in_base(noisy, seed) for seed in (200, 201, 202)])
    nominal = grasp_in_base(ScriptedExpert(), 200)
    assert np.abs(nominal - [0.60, 0.0]).max() < 0.03
    assert np.abs(spots - [0.60, 0.0]).max() > 0.03  # moved
    assert np.abs(spots - [0.60, 0.0]).max() < 0.15  # within the half-ranges (+ tracking)
    assert np.ptp(spots, axis=0).max() > 0.02  # differs between seeds
    np.testing.assert_allclose(grasp_in_base(noisy, 201), spots[1], atol=1e-4)
    with pytest.raises(ValueError, match="standoff_noise"):
        ScriptedExpert(standoff_noise=(0.1, -0.1, 0.0))


def test_polar_base_controller_drives_smoothly_and_still_succeeds(envs: Any) -> None:
    """base_controller=polar: the pick expert still succeeds and places the cube as precisely,
    while its base yaw command changes by far less from one step to the next than the heading
    controller's turn-drive-turn switches (what a policy would have to time to the step)."""
    env = envs("pick")

    def run(expert: ScriptedExpert, seed: int) -> tuple[float, np.ndarray]:
        at_close, actions = _pick_to_success(env, expert, seed, _cube_xy_in_base)
        return float(np.abs(np.diff(actions[:, 12])).max()), at_close

    for seed in (0, 1):
        polar_jump, polar_close = run(ScriptedExpert(base_controller="polar"), seed)
        heading_jump, _ = run(ScriptedExpert(), seed)
        assert polar_jump < 0.5 < 0.8 < heading_jump, (seed, polar_jump, heading_jump)
        assert np.abs(polar_close - [0.60, 0.0]).max() < 0.01
    assert ScriptedExpert(base_controller="polar").describe()["base_controller"] == "polar"
    assert "base_controller" not in ScriptedExpert().describe()  # old stores still resume
    with pytest.raises(ValueError, match="base_controller"):
        ScriptedExpert(base_controller="spline")


def test_base_grasp_yaw_closes_along_the_base_axis_whatever_the_cubes_yaw(envs: Any) -> None:
    """grasp_yaw=base: the pick expert closes the fingers along the base's left axis, so the
    gripper's yaw in the base frame at the close no longer follows the cube's (as cube_face's
    does, up to the cube's quarter turns), and the pick still succeeds."""
    from geohat_data.pose import quat_axis, quat_yaw

    env = envs("pick")

    def yaws(obs: dict[str, Any]) -> tuple[float, float]:
        """(finger closing direction, cube yaw) in the base frame; the closing direction is
        the gripper's y axis (its x axis points down)."""
        extra = {k: v[0].cpu().numpy() for k, v in obs["extra"].items()}
        fingers = quat_axis(extra["tcp_pose_wrt_base"][3:], 1)
        return float(np.arctan2(fingers[1], fingers[0])), float(
            quat_yaw(extra["obj_pose_wrt_base"][3:])
        )

    def close_yaws(expert: ScriptedExpert, seed: int) -> tuple[float, float]:
        return _pick_to_success(env, expert, seed, yaws)[0]

    def spread(angles: list[float], fold: int) -> float:
        """Circular spread (rad) of angles taken modulo 2 pi / fold."""
        z = np.exp(1j * fold * np.asarray(angles))
        return float(np.sqrt(-2 * np.log(min(np.abs(z.mean()), 1.0))) / fold)

    seeds = (0, 1, 2, 3)
    base = [close_yaws(ScriptedExpert(base_controller="polar", grasp_yaw="base"), s) for s in seeds]
    face = [close_yaws(ScriptedExpert(base_controller="polar"), s) for s in seeds]
    cube = [c for _, c in face]
    assert spread(cube, 4) > 0.1, cube  # the seeds' cubes are turned differently
    # Two fingers: a gripper yaw is the same grasp modulo pi.
    assert spread([g for g, _ in base], 2) < 0.05, base
    assert spread([g - c for g, c in face], 4) < 0.02, face
    assert spread([g - c for g, c in base], 4) > 0.1, base
    assert ScriptedExpert(grasp_yaw="base").describe()["grasp_yaw"] == "base"
    assert "grasp_yaw" not in ScriptedExpert().describe()  # old stores still resume
    with pytest.raises(ValueError, match="grasp_yaw"):
        ScriptedExpert(grasp_yaw="diagonal")


def test_state_phases_continue_a_reach_the_expert_did_not_make(envs: Any) -> None:
    """phases=state, the DAgger labeller: where another controller brought the gripper over the
    cube with the base off the expert's own standoff (here a standoff-noise expert), a fresh
    sequence expert labels "arm back to the ready pose at full speed" (its approach has not
    ended), the state expert goes on down to the cube; driving itself it still picks."""
    env = envs("pick")
    kw = {"base_controller": "polar", "grasp_yaw": "base"}
    for seed in range(200, 210):
        other = ScriptedExpert(standoff_noise=(0.08, 0.08, 0.15), **kw)
        obs, _ = env.reset(seed=seed)
        other.reset(env, obs, np.array([0]))
        while other._plans[0].phase != "descend":
            obs, *_ = env.step(np.clip(other.act(env, obs)[0], -1, 1))
        labels = {}
        for phases in PHASE_RULES:
            expert = ScriptedExpert(phases=phases, **kw)
            expert.reset(env, obs, np.array([0]))
            labels[phases] = (expert.act(env, obs)[0], expert._plans[0].phase)
        if labels["sequence"][1] == "approach":  # this seed's base stopped off the standoff
            break
    else:
        raise AssertionError("no seed left the base off the sequence expert's standoff")
    (seq_action, _), (state_action, state_phase) = labels["sequence"], labels["state"]
    assert np.abs(seq_action[:7]).max() > 0.99 and seq_action[7] > 0  # to ready, open
    assert state_phase == "descend" and np.abs(state_action[:7]).max() < 0.6
    for seed in (0, 1):
        _pick_to_success(env, ScriptedExpert(phases="state", **kw), seed, _cube_xy_in_base)
    assert ScriptedExpert(phases="state").describe()["phases"] == "state"
    assert "phases" not in ScriptedExpert().describe()  # old stores still resume
    with pytest.raises(ValueError, match="phases"):
        ScriptedExpert(phases="clock")


@pytest.mark.parametrize(("task", "reach_phases"), [
    ("pick", ("pregrasp", "descend", "close")),
    ("open", ("pregrasp", "reach", "grasp")),
])  # fmt: skip
def test_a_held_base_stands_still_while_the_arm_reaches(
    envs: Any, task: str, reach_phases: tuple[str, ...]
) -> None:
    """base_after_approach=hold: from the end of the approach until the lift (pick) or the
    pull (open) the expert's base command is exactly zero, where track's keeps settling onto
    the standoff; both still succeed (open pulls from where the base stood). On pick, track's
    base is at the standoff when the gripper closes (the cube 0.60 m ahead), hold's is where
    the approach ended, so there the arm has made up the difference."""
    env = envs(task)
    # The base controllers the collections use: polar for pick, heading for the drawers.
    controller = "polar" if task == "pick" else "heading"

    def run(expert: ScriptedExpert, seed: int) -> tuple[float, np.ndarray]:
        """(largest base command over the reach phases, the cube's xy in the base frame at
        the first close after the approach) of one successful episode."""
        obs, _ = env.reset(seed=seed)
        expert.reset(env, obs, np.array([0]))
        commands, at_close = [], None
        for _ in range(300):
            phase = expert._plans[0].phase  # the command below is this phase's
            action = expert.act(env, obs)[0]
            if phase in reach_phases:
                commands.append(np.abs(action[11:13]).max())
                if at_close is None and action[7] < 0:
                    at_close = _cube_xy_in_base(obs)
            obs, _, _, _, info = env.step(np.clip(action, -1, 1))
            if bool(info["success"][0]):
                assert len(commands) > 5 and at_close is not None, len(commands)
                return float(max(commands)), at_close
        raise AssertionError(f"{task} seed {seed}: no success ({expert._plans[0].phase})")

    off_standoff = {}
    for mode in BASE_AFTER_APPROACH:
        commands, closes = zip(
            *(
                run(ScriptedExpert(base_controller=controller, base_after_approach=mode), seed)
                for seed in range(4)
            ),
            strict=True,
        )
        off_standoff[mode] = np.abs(np.array(closes) - [REACH_TOP_DOWN, 0.0]).max()
        if mode == "hold":
            assert max(commands) == 0.0, commands
        else:
            assert min(commands) > 1e-3, commands
    if task == "pick":
        assert off_standoff["track"] < 0.01 < 0.015 < off_standoff["hold"] < 0.05, off_standoff
    assert ScriptedExpert(base_after_approach="hold").describe()["base_after_approach"] == "hold"
    assert "base_after_approach" not in ScriptedExpert().describe()  # old stores still resume
    assert "approach_tolerance" not in ScriptedExpert().describe()
    spec = {"type": "scripted", "name": "s", "base_after_approach": "hold"}
    wide = make_expert({**spec, "approach_tolerance": [0.06, 0.1]})
    assert wide.base_after_approach == "hold" and wide.approach_tolerance == (0.06, 0.1)
    assert wide.describe()["approach_tolerance"] == [0.06, 0.1]
    with pytest.raises(ValueError, match="base_after_approach"):
        ScriptedExpert(base_after_approach="drift")
    with pytest.raises(ValueError, match="approach_tolerance"):
        ScriptedExpert(approach_tolerance=(0.03, 0.0))


def test_a_head_pan_range_keeps_the_head_within_it_and_the_pick_still_succeeds(envs: Any) -> None:
    """head_pan_range_rad: the pick expert's head pans no further right than the range allows
    (within one step's overshoot) where the default pans right beyond it on the same seeds,
    and it still succeeds (the base turns the cube into view instead)."""
    env = envs("pick")
    robot = env.unwrapped.agent.robot
    pan_index = [j.name for j in robot.get_active_joints()].index("head_pan_joint")

    def rightmost_pan(expert: ScriptedExpert, seed: int) -> float:
        obs, _ = env.reset(seed=seed)
        expert.reset(env, obs, np.array([0]))
        pans = []
        for _ in range(200):
            obs, _, _, _, info = env.step(np.clip(expert.act(env, obs)[0], -1, 1))
            pans.append(float(robot.get_qpos()[0, pan_index]))
            if bool(info["success"][0]):
                return min(pans)
        raise AssertionError(f"seed {seed}: no success ({expert._plans[0].phase})")

    seeds = range(4)
    free = [rightmost_pan(ScriptedExpert(base_controller="polar"), seed) for seed in seeds]
    left_only = ScriptedExpert(base_controller="polar", head_pan_range_rad=(-0.05, 1.57))
    limited = [rightmost_pan(left_only, seed) for seed in seeds]
    assert min(free) < -0.2 < -0.07 < min(limited), (limited, free)
    assert left_only.describe()["head_pan_range_rad"] == [-0.05, 1.57]
    assert "head_pan_range_rad" not in ScriptedExpert().describe()  # old stores still resume
    spec = {"type": "scripted", "name": "s", "head_pan_range_rad": [0.0, 1.0]}
    assert make_expert(spec).head_pan_range_rad == (0.0, 1.0)
    with pytest.raises(ValueError, match="head_pan_range_rad"):
        ScriptedExpert(head_pan_range_rad=(0.5, 0.0))


def test_a_base_ramp_slows_the_approachs_first_steps_and_the_pick_still_succeeds(
    envs: Any,
) -> None:
    """base_ramp_steps=N: at the reset the base command is 1 / N of the unramped expert's
    from the same state, the base has covered less ground N / 2 steps in, and the episode
    still succeeds."""
    env = envs("pick")
    ramp = 10

    def run(expert: ScriptedExpert, seed: int) -> tuple[np.ndarray, float]:
        """(the first base command, how far the cube moved in the base frame by step N/2)."""
        obs, _ = env.reset(seed=seed)
        expert.reset(env, obs, np.array([0]))
        start, first, moved = _cube_xy_in_base(obs), None, None
        for t in range(200):
            action = expert.act(env, obs)[0]
            first = action[11:13].copy() if first is None else first
            obs, _, _, _, info = env.step(np.clip(action, -1, 1))
            if t + 1 == ramp // 2:
                moved = float(np.linalg.norm(_cube_xy_in_base(obs) - start))
            if bool(info["success"][0]):
                assert first is not None and moved is not None
                return first, moved
        raise AssertionError(f"seed {seed}: no success ({expert._plans[0].phase})")

    for seed in (0, 2):
        free_first, free_moved = run(ScriptedExpert(base_controller="polar"), seed)
        ramp_first, ramp_moved = run(
            ScriptedExpert(base_controller="polar", base_ramp_steps=ramp), seed
        )
        np.testing.assert_allclose(ramp_first, free_first / ramp, atol=1e-6)
        assert np.abs(free_first).max() > 0.3
        assert ramp_moved < 0.6 * free_moved, (seed, ramp_moved, free_moved)
    assert ScriptedExpert(base_ramp_steps=ramp).describe()["base_ramp_steps"] == ramp
    assert "base_ramp_steps" not in ScriptedExpert().describe()  # old stores still resume
    assert make_expert({"type": "scripted", "name": "s", "base_ramp_steps": 5}).base_ramp_steps == 5
    with pytest.raises(ValueError, match="base_ramp_steps"):
        ScriptedExpert(base_ramp_steps=-1)


def test_expert_settings_parse_as_the_bench_scripts_take_them() -> None:
    """'KEY=V[,V...]' items: YAML values, a comma makes a list; an item without '=' is refused."""
    from geohat_data.sim.experts import parse_expert_settings

    settings = parse_expert_settings(["approach_tolerance=0.06,0.1", "base_after_approach=hold"])
    assert settings == {"approach_tolerance": [0.06, 0.1], "base_after_approach": "hold"}
    assert make_expert({"type": "scripted", "name": "s", **settings}).approach_tolerance == (
        0.06,
        0.1,
    )
    with pytest.raises(ValueError, match="grasp_yaw"):
        parse_expert_settings(["grasp_yaw"])
