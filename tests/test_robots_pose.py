"""The Fetch facts (geohat_data/robots/fetch.py) against ManiSkill's own Fetch, the pose helpers
(geohat_data/pose.py) against ManiSkill's Pose, and the state vocabulary (embodiment.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geohat_data import pose
from geohat_data.embodiment import (
    PRIVILEGED_EXTRA_DIMS,
    Embodiment,
    state_composition,
    state_names,
)
from geohat_data.robots import fetch


def _random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.normal(size=(n, 3)), q], axis=1)


def test_pose_helpers_match_maniskill_pose() -> None:
    from mani_skill.utils.structs.pose import Pose

    def same(ours: np.ndarray, theirs: Pose) -> None:
        # ManiSkill's Pose is float32 and may flip a quaternion's sign (the same rotation).
        want = theirs.raw_pose.numpy().astype(np.float64)
        np.testing.assert_allclose(ours[:, :3], want[:, :3], atol=2e-5)
        np.testing.assert_allclose(
            pose.quat_canonical(ours[:, 3:]), pose.quat_canonical(want[:, 3:]), atol=2e-5
        )

    a, b = _random_poses(16, 0), _random_poses(16, 1)
    pa = Pose.create_from_pq(p=torch.tensor(a[:, :3]), q=torch.tensor(a[:, 3:]))
    pb = Pose.create_from_pq(p=torch.tensor(b[:, :3]), q=torch.tensor(b[:, 3:]))
    same(pose.pose_mul(a, b), pa * pb)
    same(pose.pose_inv(a), pa.inv())
    pts = np.random.default_rng(2).normal(size=(16, 3))
    moved = (pa * Pose.create_from_pq(p=torch.tensor(pts))).p.numpy()
    np.testing.assert_allclose(pose.transform_points(a, pts), moved, atol=2e-5)
    # Matrices agree with the quaternion maths, for any leading shape.
    m = pose.pose_to_matrix(a.reshape(4, 4, 7))
    assert m.shape == (4, 4, 4, 4)
    np.testing.assert_allclose(
        (m.reshape(16, 4, 4) @ np.append(pts, np.ones((16, 1)), 1)[..., None])[:, :3, 0],
        pose.transform_points(a, pts),
        atol=1e-9,
    )
    r = pose.quat_to_matrix(a[0, 3:])
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(pose.quat_axis(a[:, 3:], 2), m.reshape(16, 4, 4)[:, :3, 2])
    angle = 0.7
    axis = np.array([0.0, 0.6, 0.8])
    rot = pose.quat_to_matrix(np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)]))
    np.testing.assert_allclose(pose.rotation_log(rot), angle * axis, atol=1e-9)
    assert pose.wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    flipped = pose.quat_canonical(-a[:, 3:])
    assert (flipped[:, 0] >= 0).all()


def test_fetch_facts_are_maniskills() -> None:
    import gymnasium as gym

    import geohat_data.sim.envs  # noqa: F401  (registers the built-in envs)

    env = gym.make("GeoHAT-PickCube-v0", obs_mode="state", robot_uids="fetch")
    try:
        agent = env.unwrapped.agent
        assert [j.name for j in agent.robot.get_active_joints()] == list(fetch.JOINT_NAMES)
        np.testing.assert_array_equal(agent.keyframes["rest"].qpos, fetch.REST_QPOS)
        assert tuple(agent.arm_joint_names) == fetch.ARM_JOINTS
        assert tuple(agent.body_joint_names) == fetch.BODY_JOINTS
        assert {c.uid for c in agent._sensor_configs} == set(fetch.CAMERAS)
        assert env.unwrapped.control_mode == fetch.CONTROL_MODE
        assert env.action_space.shape[-1] == fetch.ACTION_DIM
        assert 1.0 / env.unwrapped.control_freq == pytest.approx(fetch.CONTROL_DT)
    finally:
        env.close()


def test_state_vocabulary_round_trips() -> None:
    emb = Embodiment.load("fetch_mshab")
    terms = ["qpos", "qvel", "tcp_pose_wrt_base"]
    names = state_names(emb, terms, ["obj_pose_wrt_base", "goal_pos_wrt_base"])
    assert len(names) == 31 + 10 and names[31:34] == [f"obj_pose_wrt_base_{i}" for i in range(3)]
    assert state_composition(names) == (terms, ["obj_pose_wrt_base", "goal_pos_wrt_base"])
    assert state_composition(state_names(emb, ["qvel"])) == (["qvel"], [])
    assert emb.with_state_terms(terms).state_names == emb.state_names
    assert len(emb.term_names("qpos")) == len(fetch.RECORDED_JOINT_NAMES)
    for extra, width in PRIVILEGED_EXTRA_DIMS.items():
        assert len(state_names(emb, [], [extra])) == width
    with pytest.raises(ValueError, match="unknown state term"):
        state_names(emb, ["joint_torque"])
    with pytest.raises(ValueError, match="unknown privileged extra"):
        state_names(emb, ["qpos"], ["door_angle"])
    with pytest.raises(ValueError, match="after a privileged extra"):
        state_composition(["is_grasped_0", "qpos_torso_lift"])
    with pytest.raises(ValueError, match="appears twice"):
        state_composition(["qpos_a", "qvel_a", "qpos_b"])


def test_derived_extras_are_the_object_position_and_its_four_fold_yaw() -> None:
    from geohat_data.sim.recorder import state_from_obs

    poses = _random_poses(64, seed=3)
    yaw = np.random.default_rng(4).uniform(-np.pi, np.pi, size=64)
    # Poses turned about z only: quat_yaw recovers the turn.
    poses[:, 3:] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    np.testing.assert_allclose(pose.quat_yaw(poses[:, 3:]), yaw, atol=1e-9)
    obs = {"extra": {"obj_pose_wrt_base": torch.as_tensor(poses, dtype=torch.float32)}}
    state = state_from_obs(obs, [], ["obj_pos_wrt_base", "obj_yaw4_wrt_base"])
    assert state.shape == (64, 5)
    np.testing.assert_allclose(state[:, :3], poses[:, :3], atol=1e-6)
    np.testing.assert_allclose(
        state[:, 3:], np.stack([np.cos(4 * yaw), np.sin(4 * yaw)], 1), atol=1e-5
    )
    # A cube turned by a quarter turn looks the same, and so is its yaw4; the quaternion is not.
    quarter = pose.quat_mul(poses[:, 3:], np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    turned = {"extra": {"obj_pose_wrt_base": np.concatenate([poses[:, :3], quarter], axis=1)}}
    np.testing.assert_allclose(
        state_from_obs(turned, [], ["obj_yaw4_wrt_base"]), state[:, 3:], atol=1e-5
    )
    assert np.abs(quarter - poses[:, 3:]).max() > 0.5
    # An extra the env gives itself wins over the derivation; a missing source is named.
    given = {"extra": {"obj_pos_wrt_base": np.zeros((2, 3)), "obj_pose_wrt_base": poses[:2]}}
    assert not state_from_obs(given, [], ["obj_pos_wrt_base"]).any()
    with pytest.raises(KeyError, match="no extra/obj_pose_wrt_base"):
        state_from_obs({"extra": {"tcp_pose_wrt_base": poses}}, [], ["obj_yaw4_wrt_base"])
    emb = Embodiment.load("fetch_mshab")
    names = state_names(emb, ["qpos"], ["obj_pos_wrt_base", "obj_yaw4_wrt_base"])
    assert state_composition(names) == (["qpos"], ["obj_pos_wrt_base", "obj_yaw4_wrt_base"])
