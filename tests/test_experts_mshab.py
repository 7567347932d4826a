"""MS-HAB expert loader: strict loads of the fixture checkpoints, reference actions, the Expert
protocol on raw observations (frame stacks, partial resets) and clear loading errors.

The fixtures (`shared/fixtures/mshab/`, beside the repository; or $GEOHAT_MSHAB_FIXTURES) hold
synthetic checkpoints in MS-HAB's layout with outputs computed by MS-HAB's own agent code.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml

from geohat_data.sim.experts.base import Expert
from geohat_data.sim.experts.mshab import (
    MSHABCheckpointError,
    MSHABCheckpointNotFoundError,
    MSHABExpert,
    PPOAgent,
    SACAgent,
    count_parameters,
    file_sha256,
    load_mshab_expert,
)
from geohat_data.sim.experts.mshab_inputs import (
    FrameStack,
    MSHABObsError,
    depth_frames,
    mshab_state,
    split_mshab_state,
)

torch.set_num_threads(1)

ATOL = 1e-5
PPO_PARAMS = 5_676_635
SAC_PARAMS = 6_202_880


def _fixture_dir() -> Path:
    env = os.environ.get("GEOHAT_MSHAB_FIXTURES")
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "mshab"


FIXTURES = _fixture_dir()
PPO_DIR = FIXTURES / "rl" / "set_table" / "open" / "fridge"
SAC_DIR = FIXTURES / "rl" / "set_table" / "pick" / "013_apple"

pytestmark = pytest.mark.skipif(
    not (FIXTURES / "reference_actions.npz").is_file(),
    reason=f"MS-HAB fixtures not found at {FIXTURES} (set GEOHAT_MSHAB_FIXTURES to the folder "
    "holding reference_actions.npz and rl/)",
)


@pytest.fixture(scope="module")
def ref() -> dict[str, np.ndarray]:
    with np.load(FIXTURES / "reference_actions.npz") as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def ppo() -> MSHABExpert:
    return load_mshab_expert(PPO_DIR)


@pytest.fixture(scope="module")
def sac() -> MSHABExpert:
    return load_mshab_expert(SAC_DIR / "policy.pt")


def _pixels(ref: dict[str, np.ndarray], algo: str) -> dict[str, np.ndarray]:
    return {
        "fetch_head_depth": ref[f"{algo}_head_depth"],
        "fetch_hand_depth": ref[f"{algo}_hand_depth"],
    }


def _raw_obs(
    ref: dict[str, np.ndarray], algo: str, frame: int, *, full_qpos: bool = False
) -> dict[str, Any]:
    """A raw env observation (torch, as a batched ManiSkill env gives it) whose depth is frame
    `frame` of the fixture stack and whose state terms split the fixture's 42-dim state."""
    terms = split_mshab_state(torch.from_numpy(ref[f"{algo}_state"]))
    agent = dict(terms["agent"])
    if full_qpos:  # Fetch's 15 joints: three virtual base joints first
        junk = torch.full((agent["qpos"].shape[0], 3), 123.0)
        agent = {k: torch.cat([junk, v], dim=1) for k, v in agent.items()}
    extra = dict(terms["extra"])
    extra["is_grasped"] = extra["is_grasped"][:, 0]  # ManiSkill gives (B,)

    def depth(cam: str) -> torch.Tensor:
        mm = ref[f"{algo}_{cam}_depth"][:, frame, 0]  # (B, H, W) whole mm
        return torch.from_numpy(mm.astype(np.int16)).unsqueeze(-1)  # (B, H, W, 1) int16

    return {
        "agent": agent,
        "extra": extra,
        "sensor_data": {
            "fetch_head": {"depth": depth("head"), "rgb": torch.zeros(8, 128, 128, 3)},
            "fetch_hand": {"depth": depth("hand"), "rgb": torch.zeros(8, 128, 128, 3)},
        },
    }


def _max_err(a: Any, b: np.ndarray) -> float:
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())


# ------------------------------------------------------------------- strict loads, sizes
def test_ppo_loads_strictly_with_mshab_sizes(ppo: MSHABExpert) -> None:
    assert ppo.algo == "ppo" and isinstance(ppo.agent, PPOAgent)
    assert ppo.num_parameters == PPO_PARAMS
    assert len(ppo.agent.state_dict()) == 27
    state = torch.load(PPO_DIR / "policy.pt", map_location="cpu", weights_only=True)["agent"]
    fresh = PPOAgent()
    assert count_parameters(fresh) == PPO_PARAMS
    fresh.load_state_dict(state, strict=True)


def test_sac_loads_strictly_with_mshab_sizes(sac: MSHABExpert) -> None:
    assert sac.algo == "sac" and isinstance(sac.agent, SACAgent)
    assert sac.num_parameters == SAC_PARAMS
    assert len(sac.agent.state_dict()) == 148
    # The actor's CNNs are the critic's (one tensor under two names), the target's are not.
    a = sac.agent.actor.encoder.cnns["fetch_hand_depth"].layers[0].weight
    assert a is sac.agent.critic.encoder.cnns["fetch_hand_depth"].layers[0].weight
    assert a is not sac.agent.critic_target.encoder.cnns["fetch_hand_depth"].layers[0].weight
    cfg = yaml.safe_load((SAC_DIR / "config.yml").read_text())["algo"]
    fresh = SACAgent(**{k: cfg[k] for k in sac.agent.algo_cfg})
    assert count_parameters(fresh) == SAC_PARAMS
    state = torch.load(SAC_DIR / "policy.pt", map_location="cpu", weights_only=True)["agent"]
    fresh.load_state_dict(state, strict=True)


def test_loader_uses_weights_only(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict[str, Any]] = []
    real_load = torch.load

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs)
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", spy)
    load_mshab_expert(PPO_DIR)
    assert calls and all(c.get("weights_only") is True for c in calls)
    assert all(c.get("map_location") == "cpu" for c in calls)


# ------------------------------------------------------------------- reference outputs
def test_ppo_reproduces_reference(ppo: MSHABExpert, ref: dict[str, np.ndarray]) -> None:
    action = ppo.forward(_pixels(ref, "ppo"), ref["ppo_state"])
    assert action.shape == (8, 13) and action.dtype == torch.float32
    assert _max_err(action, ref["ppo_action"]) < ATOL
    px = {k: torch.from_numpy(v) for k, v in _pixels(ref, "ppo").items()}
    with torch.no_grad():
        value = ppo.agent.get_value(px, torch.from_numpy(ref["ppo_state"]))
    assert _max_err(value, ref["ppo_value"]) < ATOL
    # The raw mean is returned: no tanh (tanh would change these by more than the tolerance).
    assert _max_err(torch.tanh(action), ref["ppo_action"]) > 1e-4
    # Camera order matters: swapping head and hand is caught.
    swapped = {
        "fetch_head_depth": px["fetch_hand_depth"],
        "fetch_hand_depth": px["fetch_head_depth"],
    }
    assert _max_err(ppo.forward(swapped, ref["ppo_state"]), ref["ppo_action"]) > 1e-3


def test_sac_reproduces_reference(sac: MSHABExpert, ref: dict[str, np.ndarray]) -> None:
    action = sac.forward(_pixels(ref, "sac"), ref["sac_state"])
    assert _max_err(action, ref["sac_action"]) < ATOL
    px = {k: torch.from_numpy(v) for k, v in _pixels(ref, "sac").items()}
    state = torch.from_numpy(ref["sac_state"])
    with torch.no_grad():
        mu, log_std = sac.agent.actor(px, state)
        q1, q2 = sac.agent.critic(px, state, mu)
    assert _max_err(mu, ref["sac_action"]) < ATOL
    assert _max_err(log_std, ref["sac_log_std"]) < ATOL
    assert _max_err(q1, ref["sac_q1"]) < ATOL
    assert _max_err(q2, ref["sac_q2"]) < ATOL
    # Raw mm, not metres, goes into the SAC CNN.
    metres = {k: v / 1000.0 for k, v in px.items()}
    assert _max_err(sac.forward(metres, state), ref["sac_action"]) > 1e-3


# ----------------------------------------------------------------- the Expert protocol
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_act_on_raw_obs_matches_reference(algo: str, ref: dict[str, np.ndarray]) -> None:
    path = PPO_DIR if algo == "ppo" else SAC_DIR
    expert = load_mshab_expert(path)  # own frame stacks
    assert isinstance(expert, Expert)
    obs = [_raw_obs(ref, algo, t, full_qpos=(algo == "sac")) for t in range(3)]
    expert.reset(None, obs[0], np.arange(8))
    first = expert.act(None, obs[0])
    assert first.shape == (8, 13) and first.dtype == np.float32
    # At reset the first frame fills all three slots.
    px0 = {k: np.repeat(v[:, :1], 3, axis=1) for k, v in _pixels(ref, algo).items()}
    np.testing.assert_allclose(first, expert.forward(px0, ref[f"{algo}_state"]).numpy(), atol=0)
    expert.act(None, obs[1])
    last = expert.act(None, obs[2])
    assert _max_err(last, ref[f"{algo}_action"]) < ATOL
    for key, stack in expert.frames.stacked().items():
        cam = key.split("_")[1]
        np.testing.assert_array_equal(stack.numpy(), ref[f"{algo}_{cam}_depth"])


def test_partial_reset_refills_only_given_envs(ref: dict[str, np.ndarray]) -> None:
    expert = load_mshab_expert(PPO_DIR)
    obs = [_raw_obs(ref, "ppo", t) for t in range(3)]
    expert.reset(None, obs[0], np.arange(8))
    for o in obs:
        expert.act(None, o)
    before = expert.frames.stacked()
    # Envs 1 and 5 start a new episode whose first observation is (here) frame 2's row.
    new_first = _raw_obs(ref, "ppo", 2)
    for cam in ("fetch_head", "fetch_hand"):
        new_first["sensor_data"][cam]["depth"] = new_first["sensor_data"][cam]["depth"] + 7
    ids = np.array([1, 5])
    expert.reset(None, new_first, ids)
    after = expert.frames.stacked()
    others = np.setdiff1d(np.arange(8), ids)
    for key in after:
        cam_obs = new_first["sensor_data"][key.removesuffix("_depth")]["depth"]
        expect = cam_obs.permute(0, 3, 1, 2).float()  # (B, 1, H, W)
        for i in ids:
            for slot in range(3):
                torch.testing.assert_close(after[key][i, slot], expect[i], atol=0, rtol=0)
        torch.testing.assert_close(after[key][others], before[key][others], atol=0, rtol=0)
    # Acting on that observation does not push it twice into the reset envs; the others shift.
    expert.act(None, new_first)
    stepped = expert.frames.stacked()
    for key in stepped:
        torch.testing.assert_close(stepped[key][ids], after[key][ids], atol=0, rtol=0)
        cam_obs = new_first["sensor_data"][key.removesuffix("_depth")]["depth"]
        newest = cam_obs.permute(0, 3, 1, 2).float()
        torch.testing.assert_close(stepped[key][others, :2], before[key][others, 1:])
        torch.testing.assert_close(stepped[key][others, 2], newest[others])
    # A bool mask and a subset-only observation work too.
    subset = {
        "sensor_data": {c: {"depth": v["depth"][[3]]} for c, v in new_first["sensor_data"].items()}
    }
    mask = np.zeros(8, dtype=bool)
    mask[3] = True
    expert.reset(None, subset, mask)
    s = expert.frames.stacked()["fetch_head_depth"]
    assert torch.equal(s[3, 0], s[3, 2])


def test_frame_stack_unit() -> None:
    fs = FrameStack(3)
    with pytest.raises(RuntimeError):
        fs.stacked()
    f = {"x": torch.arange(4.0).reshape(4, 1)}
    fs.reset(f)
    assert fs.num_envs == 4
    fs.push(f)  # first act after reset: no double push
    assert torch.equal(fs.stacked()["x"][:, :, 0], f["x"].repeat(1, 3))
    fs.push({"x": f["x"] + 10})
    fs.push({"x": f["x"] + 20})
    out = fs.stacked()["x"][:, :, 0]
    assert torch.equal(out[0], torch.tensor([0.0, 10.0, 20.0]))
    fs.reset({"x": torch.full((4, 1), -1.0)}, np.array([2]))
    out = fs.stacked()["x"][:, :, 0]
    assert torch.equal(out[2], torch.tensor([-1.0, -1.0, -1.0]))
    assert torch.equal(out[1], torch.tensor([1.0, 11.0, 21.0]))
    with pytest.raises(ValueError, match="out of range"):
        fs.reset(f, np.array([9]))
    with pytest.raises(ValueError):
        fs.push({"x": torch.zeros(3, 1)})


def test_state_assembly() -> None:
    state = torch.randn(5, 42)
    terms = split_mshab_state(state)
    obs = {"agent": terms["agent"], "extra": dict(terms["extra"])}
    torch.testing.assert_close(mshab_state(obs), state, atol=0, rtol=0)
    # 15 joints (virtual base first) and a bool is_grasped of shape (B,).
    obs["agent"] = {k: torch.cat([torch.ones(5, 3), v], 1) for k, v in terms["agent"].items()}
    obs["extra"]["is_grasped"] = torch.tensor([True, False, True, False, False])
    got = mshab_state(obs)
    torch.testing.assert_close(got[:, :41], state[:, :41], atol=0, rtol=0)
    assert got[:, 41].tolist() == [1.0, 0.0, 1.0, 0.0, 0.0]
    # numpy inputs
    np_obs = {g: {k: np.asarray(v) for k, v in d.items()} for g, d in obs.items()}
    torch.testing.assert_close(mshab_state(np_obs), got, atol=0, rtol=0)
    del obs["extra"]["goal_pos_wrt_base"]
    with pytest.raises(MSHABObsError, match="goal_pos_wrt_base"):
        mshab_state(obs)
    with pytest.raises(MSHABObsError, match="needs 12"):
        mshab_state({"agent": {"qpos": torch.zeros(5, 9)}})
    with pytest.raises(MSHABObsError, match="fetch_hand"):
        depth_frames({"sensor_data": {"fetch_head": {"depth": torch.zeros(2, 8, 8, 1)}}})


def test_describe(ppo: MSHABExpert, sac: MSHABExpert) -> None:
    for expert, path in ((ppo, PPO_DIR), (sac, SAC_DIR)):
        d = expert.describe()
        json.dumps(d)
        assert d["algo"] == expert.algo
        assert d["checkpoint"] == str((path / "policy.pt").resolve())
        assert d["checkpoint_sha256"] == file_sha256(path / "policy.pt")[:16]
        assert d["config"]["frame_stack"] == 3
        assert expert.name == f"mshab_{expert.algo}"
    assert sac.describe()["config"]["cnn_features"] == [32, 64, 128, 256]


# ---------------------------------------------------------------------------- errors
def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    shutil.copy(src / "config.yml", dst / "config.yml")
    shutil.copy(src / "policy.pt", dst / "policy.pt")
    return dst


def test_missing_tensor_is_named(tmp_path: Path) -> None:
    d = _copy(PPO_DIR, tmp_path / "ckpt")
    ckpt = torch.load(d / "policy.pt", map_location="cpu", weights_only=True)
    del ckpt["agent"]["actor_mean.2.bias"]
    torch.save(ckpt, d / "policy.pt")
    with pytest.raises(MSHABCheckpointError, match=r"missing keys: actor_mean\.2\.bias") as info:
        load_mshab_expert(d)
    assert str(d / "policy.pt") in str(info.value)


def test_wrong_algo_is_clear(tmp_path: Path) -> None:
    d = _copy(PPO_DIR, tmp_path / "ckpt")
    cfg = yaml.safe_load((d / "config.yml").read_text())
    cfg["algo"]["name"] = "sac"
    (d / "config.yml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(MSHABCheckpointError, match="unexpected keys: actor_logstd") as info:
        load_mshab_expert(d)
    assert "missing keys: critic.encoder.cnns" in str(info.value)
    assert "look like MS-HAB's PPO agent" in str(info.value)
    cfg["algo"]["name"] = "dqn"
    (d / "config.yml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(MSHABCheckpointError, match="unknown algo.name 'dqn'") as info:
        load_mshab_expert(d)
    assert str(d / "config.yml") in str(info.value)


def test_missing_files_point_at_the_hub(tmp_path: Path) -> None:
    with pytest.raises(MSHABCheckpointNotFoundError, match="arth-shukla/mshab_checkpoints"):
        load_mshab_expert(tmp_path / "nowhere")
    d = tmp_path / "only_config"
    d.mkdir()
    shutil.copy(PPO_DIR / "config.yml", d / "config.yml")
    with pytest.raises(FileNotFoundError, match=r"policy\.pt: missing"):
        load_mshab_expert(d)
    d2 = tmp_path / "only_policy"
    d2.mkdir()
    shutil.copy(PPO_DIR / "policy.pt", d2 / "policy.pt")
    with pytest.raises(MSHABCheckpointNotFoundError, match=r"config\.yml: missing"):
        load_mshab_expert(d2 / "policy.pt")


class _NotATensor:
    pass


def test_unsafe_pickle_is_refused(tmp_path: Path) -> None:
    d = _copy(PPO_DIR, tmp_path / "ckpt")
    torch.save({"agent": {"x": torch.zeros(1)}, "junk": _NotATensor()}, d / "policy.pt")
    with pytest.raises(MSHABCheckpointError, match="weights_only=True"):
        load_mshab_expert(d)
