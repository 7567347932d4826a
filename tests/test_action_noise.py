"""DART action noise of the collector (`RolloutSpec.action_noise`): which dims, how it evolves,
determinism per episode seed; the end-to-end check is in test_collect.py."""

from __future__ import annotations

import numpy as np
import pytest

from geohat_data.sim.collector import ActionNoise, RolloutSpec, parse_action_noise

SPEC = RolloutSpec(task="t", env_id="GeoHAT-PickCube-v0", env_kwargs={}, expert={})


def test_parse_action_noise() -> None:
    assert parse_action_noise(None) is None and parse_action_noise("") is None
    assert parse_action_noise("arm=0.1,base=0.2") == {
        "arm": 0.1, "base": 0.2, "corr_steps": 1.0, "burst_prob": 0.0,
    }  # fmt: skip
    with pytest.raises(ValueError, match="expected arm"):
        parse_action_noise("gripper=0.1")
    with pytest.raises(ValueError, match="corr_steps >= 1"):
        parse_action_noise("arm=0.1,corr_steps=0")
    with pytest.raises(ValueError, match="probability"):
        parse_action_noise("base=0.1,burst_prob=2")


def test_noise_dims_follow_the_embodiment() -> None:
    noise = ActionNoise({"arm": 0.1, "base": 0.3, "corr_steps": 1.0}, SPEC, 1)
    # Fetch: arm joints 0-6 and body 8-10 are deltas, 7 the absolute gripper, 11-12 the base.
    assert noise.sigma[7] == 0.0
    assert np.all(noise.sigma[[0, 1, 2, 3, 4, 5, 6, 8, 9, 10]] == 0.1)
    assert np.all(noise.sigma[[11, 12]] == 0.3)
    head_zeroed = ActionNoise(
        {"arm": 0.1}, RolloutSpec(**{**SPEC.__dict__, "zero_head_actions": True}), 1
    )
    assert np.all(head_zeroed.sigma[[8, 9]] == 0.0)


def _run(cfg: dict[str, float], seed: int, steps: int) -> np.ndarray:
    noise = ActionNoise(cfg, SPEC, 2)
    noise.reset(0, seed)
    zero = np.zeros((2, 13), np.float32)
    return np.stack([noise(zero, [0])[0] for _ in range(steps)])


def test_continuous_noise_is_seeded_correlated_and_clipped() -> None:
    cfg = {"arm": 0.2, "base": 0.2, "corr_steps": 10.0, "burst_prob": 0.0}
    a, b = _run(cfg, 7, 4000), _run(cfg, 7, 4000)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, _run(cfg, 8, 4000))
    assert np.all(a[:, 7] == 0.0) and np.abs(a).max() <= 1.0
    std = a[:, [0, 11]].std(axis=0)
    assert np.all((std > 0.15) & (std < 0.25)), std
    lag1 = np.corrcoef(a[1:, 0], a[:-1, 0])[0, 1]
    assert lag1 == pytest.approx(np.exp(-0.1), abs=0.05)


def test_bursts_hold_one_offset_then_go_quiet() -> None:
    cfg = {"arm": 0.3, "base": 0.3, "corr_steps": 6.0, "burst_prob": 0.05}
    a = _run(cfg, 3, 3000)
    active = np.any(a != 0.0, axis=1)
    assert 0.1 < active.mean() < 0.5  # quiet most of the time
    # Within a run of non-zero steps the offset is one constant vector, of 6 steps.
    starts = np.flatnonzero(active & ~np.r_[False, active[:-1]])
    for s in starts[:20]:
        run = a[s : s + 6]
        assert np.all(run == run[0]) and (s + 6 >= len(a) or not np.any(a[s + 6]))
