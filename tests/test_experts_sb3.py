"""SB3 experts: train tiny PPO / SAC models on a built-in Fetch task with state observations,
load them through the expert factory, and check that the expert feeds the policy exactly the
vector it saw in training (also from a rendered rgbd observation), plus the loading errors.

The models are trained for a few hundred steps only: they are not good, just real.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from geohat_data.sim.experts import make_expert
from geohat_data.sim.experts.base import Expert
from geohat_data.sim.experts.sb3 import (
    SB3CheckpointError,
    SB3CheckpointNotFoundError,
    SB3Expert,
    SB3ObsError,
    SB3ObsShapeError,
    algo_from_zip_data,
    file_sha256,
    flatten_state_obs,
    load_sb3_expert,
)
from geohat_data.sim.train_expert import (
    evaluate,
    evaluate_success_rate,
    state_env_kwargs,
    train_expert,
)

torch.set_num_threads(1)

ENV_ID = "GeoHAT-PickCube-v0"
ENV_KWARGS: dict[str, Any] = {}
# agent/qpos 12 + agent/qvel 12 + tcp 7 + obj 7 + goal 3 + is_grasped 1
STATE_DIM = 42
SMALL_NET = {"net_arch": [32, 32]}


def _state_env(**kwargs: Any) -> Any:
    import gymnasium as gym

    import geohat_data.sim.envs  # noqa: F401  (registers the GeoHAT envs)

    return gym.make(ENV_ID, **state_env_kwargs({**ENV_KWARGS, **kwargs}))


@pytest.fixture(scope="module")
def ppo_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sb3") / "ppo_pick"
    return train_expert(
        ENV_ID,
        out,
        algo="ppo",
        total_steps=256,
        seed=3,
        env_kwargs=ENV_KWARGS,
        policy_kwargs=SMALL_NET,
        algo_kwargs={"n_steps": 128, "batch_size": 64, "n_epochs": 2},
        eval_episodes=1,
        progress=False,
    )


@pytest.fixture(scope="module")
def sac_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sb3") / "sac_pick.zip"
    return train_expert(
        ENV_ID,
        out,
        algo="sac",
        total_steps=128,
        seed=4,
        env_kwargs=ENV_KWARGS,
        policy_kwargs=SMALL_NET,
        algo_kwargs={"buffer_size": 500, "learning_starts": 64, "batch_size": 32},
        eval_episodes=1,
        progress=False,
    )


def _predict(expert: SB3Expert, flat: Any) -> np.ndarray:
    action, _ = expert.model.predict(np.asarray(flat, dtype=np.float32), deterministic=True)
    return np.asarray(action, dtype=np.float32)


# ------------------------------------------------------------------------- training
def test_train_writes_zip_and_sidecar(ppo_zip: Path) -> None:
    assert ppo_zip.name == "ppo_pick.zip" and ppo_zip.is_file()
    meta = json.loads(ppo_zip.with_suffix(".json").read_text())
    assert meta["algo"] == "ppo" and meta["env_id"] == ENV_ID
    args = meta["arguments"]
    assert args["total_steps"] == 256 and args["seed"] == 3 and args["algo"] == "ppo"
    assert args["algo_kwargs"] == {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
    assert meta["env_kwargs_used"]["obs_mode"] == "state"
    assert meta["env_kwargs_used"]["control_mode"] == "pd_joint_delta_pos"
    assert meta["hyperparameters"]["n_steps"] == 128
    assert meta["num_timesteps"] >= 256 and meta["train_wall_s"] > 0
    assert meta["obs_dim"] == STATE_DIM and meta["action_dim"] == 13
    assert meta["eval"]["episodes"] == 1 and 0.0 <= meta["success_rate"] <= 1.0
    assert meta["versions"]["stable-baselines3"] and meta["versions"]["mani-skill"]
    assert isinstance(meta["command"], str) and meta["created"]
    assert meta["zip_sha256"] == file_sha256(ppo_zip)


def test_state_env_kwargs_force_state_obs() -> None:
    kwargs = state_env_kwargs(
        {"obs_mode": "rgbd", "render_mode": "rgb_array", "num_envs": 4, "robot_uids": "fetch"}
    )
    assert kwargs == {
        "obs_mode": "state",
        "control_mode": "pd_joint_delta_pos",
        "robot_uids": "fetch",
    }
    assert state_env_kwargs({"control_mode": "pd_ee_delta_pose"})["control_mode"] == (
        "pd_ee_delta_pose"
    )


# --------------------------------------------------------------------------- PPO expert
def test_ppo_expert_acts_like_predict_on_state(ppo_zip: Path) -> None:
    expert = make_expert({"type": "sb3_ppo", "checkpoint_path": str(ppo_zip)})
    assert isinstance(expert, SB3Expert) and isinstance(expert, Expert)
    assert expert.algo == "ppo" and expert.name == "sb3_ppo" and expert.obs_dim == STATE_DIM
    env = _state_env()
    try:
        obs, _ = env.reset(seed=11)
        expert.reset(env, obs, np.array([0]))
        for _ in range(3):
            as_dict = env.unwrapped.get_obs(unflattened=True)  # {"agent": ..., "extra": ...}
            assert torch.equal(flatten_state_obs(as_dict), obs)
            want = _predict(expert, obs.numpy())
            from_tensor = expert.act(env, obs)
            from_dict = expert.act(env, as_dict)
            assert from_tensor.shape == (1, 13) and from_tensor.dtype == np.float32
            np.testing.assert_array_equal(from_tensor, want)
            np.testing.assert_array_equal(from_dict, want)
            obs, *_ = env.step(from_tensor[0])
    finally:
        env.close()


def test_describe(ppo_zip: Path) -> None:
    expert = load_sb3_expert(ppo_zip)
    desc = expert.describe()
    json.dumps(desc)
    assert desc["algo"] == "ppo" and desc["type"] == "sb3_ppo"
    assert desc["checkpoint"] == str(ppo_zip.resolve())
    assert desc["checkpoint_sha256"] == file_sha256(ppo_zip)[:16]
    assert desc["obs_dim"] == STATE_DIM and desc["action_dim"] == 13
    assert desc["training"]["arguments"]["total_steps"] == 256
    assert desc["training_metadata"].endswith("ppo_pick.json")


def test_evaluate_model_and_expert_agree(ppo_zip: Path) -> None:
    expert = load_sb3_expert(ppo_zip)
    by_model = evaluate(expert.model, ENV_ID, ENV_KWARGS, episodes=1, seed=5, max_steps=40)
    by_expert = evaluate(expert, ENV_ID, ENV_KWARGS, episodes=1, seed=5, max_steps=40)
    assert by_model.lengths == by_expert.lengths == [40]
    assert by_model.success == by_expert.success
    rate = evaluate_success_rate(expert, ENV_ID, ENV_KWARGS, 1, 5, max_steps=10)
    assert 0.0 <= rate <= 1.0


@pytest.mark.render
@pytest.mark.slow
def test_rgbd_obs_flattens_to_the_training_state(ppo_zip: Path) -> None:
    """The rendered (collector) observation gives the policy the same vector as obs_mode
    'state' at the same seed and actions, and so the same action."""
    import gymnasium as gym

    expert = make_expert({"type": "sb3_ppo", "checkpoint_path": str(ppo_zip)})
    state_env = _state_env()
    rgbd_env = gym.make(ENV_ID, obs_mode="rgbd", control_mode="pd_joint_delta_pos", **ENV_KWARGS)
    try:
        s_obs, _ = state_env.reset(seed=21)
        r_obs, _ = rgbd_env.reset(seed=21)
        assert {"agent", "extra", "sensor_data", "sensor_param"} <= set(r_obs)
        rng = np.random.default_rng(0)
        for _ in range(4):
            flat = flatten_state_obs(r_obs)
            assert flat.shape == s_obs.shape == (1, STATE_DIM)
            torch.testing.assert_close(flat, s_obs, rtol=0, atol=0)
            np.testing.assert_array_equal(expert.act(rgbd_env, r_obs), _predict(expert, s_obs))
            action = rng.uniform(-1, 1, 13).astype(np.float32)
            s_obs, *_ = state_env.step(action)
            r_obs, *_ = rgbd_env.step(action)
    finally:
        state_env.close()
        rgbd_env.close()


# --------------------------------------------------------------------------- SAC expert
def test_sac_expert_loads_and_acts(sac_zip: Path, tmp_path: Path) -> None:
    expert = make_expert({"type": "sb3_sac", "checkpoint_path": str(sac_zip)})
    assert isinstance(expert, SB3Expert) and expert.algo == "sac"
    meta = json.loads(sac_zip.with_suffix(".json").read_text())
    assert meta["algo"] == "sac" and meta["hyperparameters"]["learning_starts"] == 64
    env = _state_env()
    try:
        obs, _ = env.reset(seed=2)
        action = expert.act(env, env.unwrapped.get_obs(unflattened=True))
        np.testing.assert_array_equal(action, _predict(expert, obs.numpy()))
        assert np.all(np.abs(action) <= 1.0)
    finally:
        env.close()
    # Without the sidecar and without a type, the algorithm comes from the .zip itself.
    bare = tmp_path / "renamed.zip"
    shutil.copy(sac_zip, bare)
    loaded = load_sb3_expert(bare)
    assert loaded.algo == "sac" and loaded.training == {} and loaded.training_path is None


def test_algo_from_zip_data(ppo_zip: Path, sac_zip: Path) -> None:
    import zipfile

    for path, algo in ((ppo_zip, "ppo"), (sac_zip, "sac")):
        with zipfile.ZipFile(path) as zf:
            assert algo_from_zip_data(json.loads(zf.read("data"))) == algo


# ------------------------------------------------------------------------------ errors
def test_type_contradicting_the_zip(ppo_zip: Path) -> None:
    with pytest.raises(SB3CheckpointError, match=r"saved by PPO.*sb3_ppo") as err:
        make_expert({"type": "sb3_sac", "checkpoint_path": str(ppo_zip)})
    assert str(ppo_zip.resolve()) in str(err.value)


def test_wrong_obs_shape_is_a_clear_error(ppo_zip: Path) -> None:
    expert = load_sb3_expert(ppo_zip)
    env = _state_env()
    try:
        env.reset(seed=0)
        obs = env.unwrapped.get_obs(unflattened=True)
    finally:
        env.close()
    # What an env that adds its privileged terms only under obs_mode "state" gives in rgbd.
    del obs["extra"]["obj_pose_wrt_base"]
    with pytest.raises(SB3ObsShapeError) as err:
        expert.act(None, obs)
    msg = str(err.value)
    assert str(ppo_zip.resolve()) in msg
    assert f"({STATE_DIM},)" in msg and f"({STATE_DIM - 7},)" in msg
    assert "extra/goal_pos_wrt_base:3" in msg
    with pytest.raises(SB3ObsShapeError, match=r"\(5,\)"):
        expert.act(None, torch.zeros(2, 5))
    with pytest.raises(SB3ObsError, match="neither"):
        expert.act(None, {"sensor_data": {}})


def test_missing_file_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nope.zip"
    with pytest.raises(SB3CheckpointNotFoundError, match="nope.zip") as err:
        make_expert({"type": "sb3_ppo", "checkpoint_path": str(missing)})
    assert isinstance(err.value, FileNotFoundError)
    assert str(missing) in str(err.value)
    with pytest.raises(SB3CheckpointError, match="checkpoint_path"):
        make_expert({"type": "sb3_ppo"})


def test_not_an_sb3_zip(tmp_path: Path) -> None:
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip")
    with pytest.raises(SB3CheckpointError, match="junk.zip: not a zip"):
        load_sb3_expert(junk)


def test_path_without_zip_suffix(ppo_zip: Path) -> None:
    assert load_sb3_expert(ppo_zip.with_suffix("")).checkpoint_path == str(ppo_zip.resolve())
