"""DAgger: a trained policy drives a collection while the expert labels every state, and a run
fine-tunes that policy on the demonstrations plus the labelled episodes (`train --init-from`).

Real pieces throughout: two episodes of `builtin_pick_cube` collected with the scripted
expert, a tiny GeoHAT trained a few steps on them, then DAgger episodes in the real env with
that policy driving and the real expert labelling, written to a real store.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geohat_data.sim.collector import collect, rollout_spec_for_task
from geohat_data.sim.tasks import get_task
from geohat_data.store.reader import open_store

pytestmark = [pytest.mark.render, pytest.mark.slow]

TASK = "builtin_pick_cube"
DAGGER_STEPS = 24  # short episodes: the tiny policy never succeeds, they all run this long


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "pick.zarr"
    spec = rollout_spec_for_task(get_task(TASK))
    report = collect(spec, path, episodes=2, workers=0, progress=False)
    assert report.committed == 2, report.summary()
    return path


@pytest.fixture(scope="module")
def checkpoint(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from geohat_data.training import train

    run = train(
        demos,
        "geohat_cpu_tiny",
        tmp_path_factory.mktemp("run"),
        max_steps=3,
        batch_size=8,
        num_workers=0,
        progress=False,
        final_validation=False,
        limit_val_batches=1,
    )
    return Path(run.checkpoint)


def _dagger_spec(checkpoint: Path, beta: float = 0.0) -> Any:
    from geohat_data.sim.driver import parse_driver

    spec = rollout_spec_for_task(get_task(TASK).replace(max_steps=DAGGER_STEPS))
    return dataclasses.replace(spec, driver=parse_driver(str(checkpoint), beta))


class _Recording:
    """Passes everything to `inner`; keeps what `method` returned (or was given, for step)."""

    def __init__(self, inner: Any, method: str) -> None:
        self.inner, self.method, self.calls = inner, method, []

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.inner, name)
        if name != self.method:
            return attr

        def wrapped(*args: Any, **kwargs: Any) -> Any:
            out = attr(*args, **kwargs)
            if name == "step":
                self.calls.append(np.array(args[0], dtype=np.float32).reshape(-1))
            else:
                self.calls.append(np.array(out, dtype=np.float32).reshape(-1))
            return out

        return wrapped


def test_the_policy_drives_and_the_expert_labels_every_state(checkpoint: Path) -> None:
    """In a policy-driven episode the env executes the policy's actions, the episode records
    the expert's action at each visited state (its label), and a failed episode is kept."""
    from geohat_data.sim.collector import executed_actions, run_rollouts
    from geohat_data.sim.driver import PolicyDriver
    from geohat_data.sim.experts import make_expert
    from geohat_data.sim.runtime import make_env

    spec = _dagger_spec(checkpoint)
    env = _Recording(make_env(spec), "step")
    expert = _Recording(make_expert(spec.expert), "act")
    driver = PolicyDriver(spec.driver, spec, 1)
    driver_acts = _Recording(driver, "act")
    driver_acts.beta = driver.beta
    results: list[Any] = []
    seeds = [7_000_001]
    try:
        run_rollouts(env, expert, spec, lambda: seeds.pop() if seeds else None, results.append,
                     driver=driver_acts)  # fmt: skip
    finally:
        env.inner.close()
    (result,) = results
    assert result.actor == "policy" and not result.reached_success
    # Kept although it failed: its states are the ones DAgger collects labels for.
    assert result.success and result.episode is not None
    ep = result.episode
    assert ep.meta["actor"] == "policy" and ep.meta["action_is"] == "expert_label"
    assert ep.meta["driver"]["checkpoint"] == str(checkpoint.resolve())
    assert len(ep.action) == DAGGER_STEPS == len(env.calls) == len(expert.calls)
    labels = np.stack([executed_actions(a[None], spec)[0][0] for a in expert.calls])
    executed = np.stack(env.calls)
    policy = np.stack([executed_actions(a[None], spec)[0][0] for a in driver_acts.calls])
    np.testing.assert_allclose(ep.action, labels, atol=1e-6)
    np.testing.assert_allclose(executed, policy, atol=1e-6)
    # A 3-step policy is nowhere near the expert: what ran is not what was recorded.
    assert np.abs(executed - ep.action).max() > 0.1


def test_a_dagger_store_keeps_every_episode_and_refuses_another_driver(
    checkpoint: Path, tmp_path: Path
) -> None:
    from geohat_data.sim.collector import CollectionMismatchError

    out = tmp_path / "dagger.zarr"
    report = collect(
        _dagger_spec(checkpoint), out, episodes=2, workers=0, seed_start=5_000_000, progress=False
    )
    assert report.committed == 2 and report.driven == 2 and report.driven_successes == 0
    assert "the policy drove 2 episode(s)" in report.summary()
    store = open_store(out)
    assert store.episode_lengths.tolist() == [DAGGER_STEPS, DAGGER_STEPS]
    record = store.attrs["collection"]
    assert record["driver"]["beta"] == 0.0 and record["driven"] == 2
    assert [m["seed"] for m in store.all_episode_meta()] == [5_000_000, 5_000_001]
    with pytest.raises(CollectionMismatchError, match="driver"):
        collect(_dagger_spec(checkpoint, beta=1.0), out, episodes=3, workers=0,
                seed_start=5_000_000, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="do not combine"):
        spec = dataclasses.replace(_dagger_spec(checkpoint), action_noise={"arm": 0.1})
        collect(spec, tmp_path / "both.zarr", episodes=1, workers=0, progress=False)


def test_the_expert_drives_a_share_beta_of_the_episodes(checkpoint: Path, tmp_path: Path) -> None:
    from geohat_data.sim.driver import episode_actor, parse_driver

    actors = [episode_actor(s, 0.3) for s in range(2000)]
    assert 0.26 < actors.count("expert") / 2000 < 0.34
    assert actors == [episode_actor(s, 0.3) for s in range(2000)]  # drawn from the seed
    assert {episode_actor(s, 0.0) for s in range(50)} == {"policy"}
    assert {episode_actor(s, 1.0) for s in range(50)} == {"expert"}
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        parse_driver(str(checkpoint), 1.5)
    with pytest.raises(ValueError, match="no such checkpoint"):
        parse_driver(str(tmp_path / "missing.ckpt"))
    # beta 1: the expert drives and labels; its actions are the executed ones.
    report = collect(_dagger_spec(checkpoint, beta=1.0), tmp_path / "e.zarr", episodes=1,
                     workers=0, progress=False)  # fmt: skip
    assert report.driven == 0
    meta = open_store(tmp_path / "e.zarr").episode_meta(0)
    assert meta["actor"] == "expert" and meta["action_is"] == "executed"


def test_collect_cli_refuses_a_bad_beta_before_making_anything(
    checkpoint: Path, tmp_path: Path
) -> None:
    from click.testing import CliRunner

    from geohat_data.cli import main

    out = tmp_path / "d.zarr"
    result = CliRunner().invoke(main, ["collect", "--task", TASK, "--dagger-policy",
                                       str(checkpoint), "--dagger-beta", "2", "-o", str(out)])  # fmt: skip
    assert result.exit_code != 0 and "--dagger-beta 2" in result.output
    assert not out.exists()


def test_fine_tuning_starts_from_the_checkpoint_in_its_units(
    demos: Path, checkpoint: Path, tmp_path: Path
) -> None:
    """`train(init_from=...)` on the demonstrations plus DAgger episodes: the policy starts from
    the checkpoint's EMA weights, normalizes with its statistics (not the new pool's), records
    where it started, and counts the earlier run's seeds as seen."""
    import torch

    from geohat_data.config import ConfigError
    from geohat_data.training import load_policy, train
    from geohat_data.training.checkpoint import policy_from_checkpoint, read_checkpoint
    from geohat_data.training.meta import RunMeta
    from geohat_data.training.module import GeoHATLitModule

    dagger = tmp_path / "dagger.zarr"
    collect(_dagger_spec(checkpoint), dagger, episodes=1, workers=0, seed_start=5_000_000,
            progress=False)  # fmt: skip
    loaded = read_checkpoint(checkpoint)
    module = GeoHATLitModule(RunMeta.from_dict(loaded.meta))
    module.start_from(loaded)
    source = policy_from_checkpoint(loaded)
    for (name, a), b in zip(module.policy.state_dict().items(), source.state_dict().values(),
                            strict=True):  # fmt: skip
        assert torch.equal(a, b), name
    assert all(torch.equal(s, p) for s, p in zip(module.ema.shadow_params, module.trainable,
                                                 strict=True))  # fmt: skip

    run = train([demos, dagger], "geohat_cpu_tiny", tmp_path / "ft", max_steps=2, batch_size=8,
                num_workers=0, progress=False, final_validation=False, limit_val_batches=1,
                init_from=checkpoint)  # fmt: skip
    tuned = read_checkpoint(run.checkpoint)
    assert tuned.meta["normalizers"] == loaded.meta["normalizers"]
    assert tuned.meta["init_from"]["path"] == str(checkpoint.resolve())
    assert tuned.meta["init_from"]["global_step"] == loaded.global_step
    seeds = load_policy(run.checkpoint, device="cpu").training_seeds()[TASK]
    assert 5_000_000 in seeds and {int(m["seed"]) for m in open_store(demos).all_episode_meta()} <= seeds
    # A fresh run on the same pool normalizes with the pool's own (wider) statistics.
    fresh = train([demos, dagger], "geohat_cpu_tiny", tmp_path / "fresh", max_steps=1,
                  batch_size=8, num_workers=0, progress=False, final_validation=False,
                  limit_val_batches=1)  # fmt: skip
    assert read_checkpoint(fresh.checkpoint).meta["normalizers"] != loaded.meta["normalizers"]
    with pytest.raises(ConfigError, match="model/fusion"):
        train([demos], "geohat_cpu_tiny", tmp_path / "bad", max_steps=1, batch_size=8,
              num_workers=0, progress=False, init_from=checkpoint,
              overrides={"model.fusion": "addition"})  # fmt: skip


def test_the_driver_builds_the_policys_own_state_not_the_recorded_one(checkpoint: Path) -> None:
    """A DAgger store may record an extra the policy never sees (an auxiliary target): the
    driver builds its input from the policy's state names."""
    from geohat_data.sim.driver import PolicyDriver
    from geohat_data.sim.runtime import make_env

    task = get_task(TASK)
    task = task.replace(state={"privileged_extras": [*task.privileged_extras, "obj_pos_wrt_base"]})
    spec = dataclasses.replace(rollout_spec_for_task(task), driver=_dagger_spec(checkpoint).driver)
    driver = PolicyDriver(spec.driver, spec, 1)
    env = make_env(spec)
    try:
        obs, _ = env.reset(seed=3)
        driver.start([0], [3])
        action = driver.act(obs, [0])
    finally:
        env.close()
    assert action.shape == (1, 13) and np.isfinite(action).all()
    assert driver.policy.converter.state(obs).shape[-1] == len(driver.policy.state_names)
