"""Evaluation: a live env observation converted for the policy equals what GeoHATDataset serves
for the same recorded frame; depth corruptions; `evaluate` end to end on a built-in task.

Two episodes of `builtin_pick_cube` are collected once (real env, scripted expert, real store);
a tiny GeoHAT is trained a few steps on one of them, validated on the other.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

pytestmark = [pytest.mark.render, pytest.mark.slow]

TASK = "builtin_pick_cube"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from geohat_data.sim.collector import collect, rollout_spec_for_task
    from geohat_data.sim.tasks import get_task

    path = tmp_path_factory.mktemp("data") / "pick.zarr"
    report = collect(
        rollout_spec_for_task(get_task(TASK)), path, episodes=2, workers=0, progress=False
    )
    assert report.committed == 2, report.summary()
    return path


@pytest.fixture(scope="module")
def run(store: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    from geohat_data.training import train

    out = tmp_path_factory.mktemp("run")
    return train(
        store,
        "geohat_cpu_tiny",
        out,
        max_steps=4,
        batch_size=8,
        num_workers=0,
        progress=False,
        limit_val_batches=2,
        overrides={"training.val_every_steps": 2, "training.checkpoint_every_steps": 2},
    )


def test_training_validates_with_ema_and_keeps_the_best(run: Any) -> None:
    assert run.val_loss is not None and np.isfinite(run.val_loss)
    assert run.val_action_mse is not None and np.isfinite(run.val_action_mse)
    ckpt_dir = Path(run.checkpoint).parent
    assert (ckpt_dir / "best.ckpt").is_file() and (ckpt_dir / "last.ckpt").is_file()
    metrics = (ckpt_dir.parent / "logs" / "version_0" / "metrics.csv").read_text()
    assert "val/loss" in metrics.splitlines()[0]


def test_a_checkpoints_validation_dataset_is_its_held_out_split(store: Path, run: Any) -> None:
    """`validation_dataset()` rebuilds the episodes the run validated on (what the open-loop
    diagnostics in bench/ read): the val split of its store, not its training episodes."""
    from geohat_data.dataset import GeoHATDataset
    from geohat_data.training import load_policy

    policy = load_policy(run.checkpoint, device="cpu")
    val = policy.validation_dataset()
    train_set = GeoHATDataset(store, split="train", horizon=16)
    assert val.num_episodes == 1 and train_set.num_episodes == 1
    assert set(val.episode_ids) == set(np.flatnonzero(train_set.episode_is_val))
    assert not val.random_crop and val.crop_size == 126 and val.horizon == 16
    # split="train": the episodes it trained on, seen as validation sees them (centre crop)
    seen = policy.validation_dataset(split="train")
    assert set(seen.episode_ids) == set(train_set.episode_ids)
    assert not set(seen.episode_ids) & set(val.episode_ids)
    assert not seen.random_crop and seen.crop_size == 126 and seen.horizon == 16
    with pytest.raises(ValueError, match="split must be"):
        policy.validation_dataset(split="all")


def test_env_observation_converts_to_the_dataset_frame(store: Path, run: Any) -> None:
    """Replay episode 0 from its seed with its recorded actions: at every compared step the live
    observation, converted for the policy, equals the dataset's centre-cropped, normalized
    frame exactly (RGB, PointMap, validity, state)."""
    from geohat_data.dataset import GeoHATDataset
    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.runtime import make_env
    from geohat_data.sim.tasks import get_task
    from geohat_data.store.reader import open_store
    from geohat_data.training import load_policy

    spec = rollout_spec_for_task(get_task(TASK))
    ds = GeoHATDataset(store, split="all", random_crop=False)
    reader = open_store(store)
    seed = reader.episode_meta(0)["seed"]
    actions = reader.read("action", 0, reader.episode_lengths[0])
    policy = load_policy(run.checkpoint, device="cpu")
    converter = policy.make_converter(spec.cameras)
    env = make_env(spec)
    try:
        obs, _ = env.reset(seed=seed)
        compare = {0, 1, 5}
        for t in range(max(compare) + 1):
            if t in compare:
                live = converter(obs)
                want = ds.get_batch([t])  # episode 0 starts at sample 0
                for key in ("rgb", "pointmap", "pointmap_valid"):
                    for cam in ("head", "wrist"):
                        assert torch.equal(live[key][cam], want[key][cam]), (t, key, cam)
                assert torch.equal(live["state"], want["state"]), t
                # The policy's own entry point gives the same input from either form.
                via_raw = policy.policy_input(obs)
                via_ds = policy.policy_input(want)
                assert torch.equal(via_raw["pointmap"]["head"], via_ds["pointmap"]["head"])
                assert torch.equal(via_raw["state"], via_ds["state"])
            obs, *_ = env.step(actions[t])
        raw = obs
    finally:
        env.close()

    # Test-time corruptions of the raw depth: reproducible from the generator, noise moves the
    # valid points, dropout removes at least the asked fraction of all pixels.
    clean = converter(raw)
    noisy_conv = policy.make_converter(spec.cameras, depth_noise_mm=100.0)
    a = noisy_conv(raw, rngs=[np.random.default_rng(1)])
    b = noisy_conv(raw, rngs=[np.random.default_rng(1)])
    assert torch.equal(a["pointmap"]["head"], b["pointmap"]["head"])
    both = clean["pointmap_valid"]["head"] & a["pointmap_valid"]["head"]
    dz_m = (a["pointmap"]["head"][..., 2] - clean["pointmap"]["head"][..., 2])[both] / 0.2
    assert 0.07 < float(dz_m.std()) < 0.13  # ~100 mm, a few clipped at the valid range
    drop_conv = policy.make_converter(spec.cameras, depth_dropout=0.5)
    d = drop_conv(raw, rngs=[np.random.default_rng(2)])
    assert torch.equal(d["rgb"]["head"], clean["rgb"]["head"])
    lost = (clean["pointmap_valid"]["wrist"] & ~d["pointmap_valid"]["wrist"]).float().mean()
    kept_extra = (~clean["pointmap_valid"]["wrist"] & d["pointmap_valid"]["wrist"]).any()
    assert not kept_extra and float(d["pointmap_valid"]["wrist"].float().mean()) <= 0.5 + 0.03
    assert float(lost) >= 0.4 * float(clean["pointmap_valid"]["wrist"].float().mean())
    with pytest.raises(ValueError, match="Generator"):
        drop_conv(raw)


def test_evaluate_in_worker_processes_gives_the_same_episodes(run: Any) -> None:
    """workers > 0: spawned processes, one env each, report through runtime.worker_messages."""
    from geohat_data.training import evaluate

    kw = {"episodes": 2, "runs": 1, "max_steps": 10, "progress": False}
    here = evaluate(run.checkpoint, TASK, workers=0, **kw)
    spawned = evaluate(run.checkpoint, TASK, workers=1, **kw)
    key = [(r.seed, r.steps, r.success) for r in here.results]
    assert sorted((r.seed, r.steps, r.success) for r in spawned.results) == sorted(key)
    assert spawned.predict_ms is not None  # timings came back from the worker


def test_fewer_executed_steps_replan_more_often(run: Any) -> None:
    """n_action_steps overrides the checkpoint's 8 executed actions per chunk: 12 steps are
    2 chunks at 8, 3 at 4 and 12 at 1; outside 1..horizon it is refused."""
    from click.testing import CliRunner

    from geohat_data.training import evaluate
    from geohat_data.training.cli import evaluate_cmd

    kw = {"episodes": 1, "runs": 1, "max_steps": 12, "workers": 0, "progress": False}
    reports = {n: evaluate(run.checkpoint, TASK, n_action_steps=n, **kw) for n in (None, 4, 1)}
    for n, report in reports.items():
        assert report.results[0].steps == 12  # no success in 12 steps: every chunk is counted
        assert report.policy["n_action_steps"] == (n or 8)
    assert {n: r.predictions for n, r in reports.items()} == {None: 2, 4: 3, 1: 12}
    with pytest.raises(ValueError, match="execute 1..16"):
        evaluate(run.checkpoint, TASK, n_action_steps=17, **kw)
    # The starting-noise scale is recorded in the report (and runs through a worker process).
    assert reports[None].policy["noise_scale"] == 1.0
    cold = evaluate(run.checkpoint, TASK, noise_scale=0.0, **(kw | {"workers": 1}))
    assert cold.policy["noise_scale"] == 0.0 and cold.predictions == 2
    with pytest.raises(ValueError, match="noise_scale"):
        evaluate(run.checkpoint, TASK, noise_scale=-1.0, **kw)
    def cli_refusal(*option: str) -> str:
        out = CliRunner().invoke(
            evaluate_cmd,
            ["--checkpoint", run.checkpoint, "--task", TASK, *option,
             "--episodes", "1", "--runs", "1", "--workers", "0", "--no-progress"],
        )  # fmt: skip
        assert out.exit_code == 2, out.output
        return out.output

    assert "execute 1..16" in cli_refusal("--n-action-steps", "0")
    # A base re-plan every 3 steps adds predictions inside each chunk of 8: steps 0, 3, 6, 8
    # and 11 of 12 (here and through a worker process); the setting is in the report.
    for workers in (0, 1):
        replan = evaluate(run.checkpoint, TASK, base_replan_steps=3, **(kw | {"workers": workers}))
        assert replan.predictions == 5 and replan.results[0].steps == 12
        assert replan.policy["base_replan_steps"] == 3
    assert reports[None].policy["base_replan_steps"] is None
    assert "re-plan the base every 1..7" in cli_refusal("--base-replan-steps", "8")


def test_evaluate_end_to_end_on_a_builtin_task(run: Any, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from geohat_data.training import EVAL_SEED_OFFSET, evaluate
    from geohat_data.training.cli import evaluate_cmd

    report = evaluate(
        run.checkpoint,
        TASK,
        episodes=1,
        runs=2,
        max_steps=12,
        workers=0,
        save_videos=1,
        video_dir=tmp_path / "videos",
        progress=False,
        depth_dropout=0.1,
        json_out=tmp_path / "report.json",
    )
    assert [r.seed for r in report.results] == [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + 100_000]
    assert all(r.steps <= 12 for r in report.results)
    assert report.env_steps == sum(r.steps for r in report.results)
    assert len(report.per_run) == 2 and 0.0 <= report.mean <= 1.0
    assert report.std == pytest.approx(np.std(report.per_run))
    assert report.predict_ms is not None  # the policy predicted (every 8 steps)
    assert len(report.videos) == 1 and Path(report.videos[0]).stat().st_size > 1000
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["task"] == TASK and len(saved["results"]) == 2
    assert "success" in report.summary() and "±" in report.summary()

    # Seeds of training episodes are refused (collection started at seed 0).
    with pytest.raises(ValueError, match="training episodes"):
        evaluate(run.checkpoint, TASK, episodes=2, runs=1, seed_offset=0, workers=0, progress=False)
    # The command: a policy for a 31-dim state does not run on the 41-dim place task.
    out = CliRunner().invoke(
        evaluate_cmd,
        ["--checkpoint", run.checkpoint, "--task", "builtin_place_cube", "--no-progress"],
    )
    assert out.exit_code == 2 and "41-dim state" in out.output
    out = CliRunner().invoke(evaluate_cmd, ["--checkpoint", run.checkpoint, "--task", "nope"])
    assert out.exit_code == 2 and "no task named 'nope'" in out.output
    # An MS-HAB task without MS-HAB installed stops before building anything, saying what is
    # missing and how to get it.
    assets = tmp_path / "assets"
    out = CliRunner().invoke(
        evaluate_cmd,
        ["--checkpoint", run.checkpoint, "--task", "open_fridge", "--asset-dir", str(assets)],
    )
    assert out.exit_code == 2 and "download_asset ReplicaCAD" in out.output
    assert not assets.exists()


def test_a_privileged_state_checkpoint_is_evaluated_with_its_extras() -> None:
    """A checkpoint trained with the object pose added to the state (the perception ablation)
    is evaluated on its task with that extra in the state; other mismatches stay refused."""
    from types import SimpleNamespace

    from geohat_data.sim.evaluate import _check_task_fits, task_for_policy
    from geohat_data.sim.tasks import get_task

    task = get_task(TASK)
    assert task.privileged_extras == ()
    names = (*task.state_names, *(f"obj_pose_wrt_base_{i}" for i in range(7)))
    policy = SimpleNamespace(state_names=names)
    fitted = task_for_policy(task, policy)
    assert fitted.privileged_extras == ("obj_pose_wrt_base",)
    assert fitted.state_names == names
    assert task_for_policy(task, SimpleNamespace(state_names=task.state_names)) is task

    # A state built from other terms is not patched: the fit check names both sizes.
    other = SimpleNamespace(state_names=task.state_names[:12], embodiment=None)
    assert task_for_policy(task, other) is task
    with pytest.raises(ValueError, match="31-dim state.*12 dims"):
        _check_task_fits(task, other)


def test_a_runs_checkpoints_are_evaluated_and_plotted_against_training_time(
    store: Path, tmp_path: Path
) -> None:
    """Every kept checkpoint records the training seconds at its save (summed over starts: a
    resumed run goes on counting); `evaluate --run` evaluates each on the same seeds, tables
    them and plots success against training minutes."""
    from click.testing import CliRunner

    from geohat_data.sim.evaluate_run import run_checkpoints
    from geohat_data.training import train
    from geohat_data.training.cli import evaluate_cmd

    out = tmp_path / "run"
    kw = dict(
        batch_size=8, num_workers=0, progress=False, limit_val_batches=1, keep_checkpoints=True,
        overrides={"training.val_every_steps": 2, "training.checkpoint_every_steps": 2},
    )  # fmt: skip
    train(store, "geohat_cpu_tiny", out, max_steps=4, **kw)
    first = run_checkpoints(out)
    assert [c.global_step for c in first] == [2, 4]
    assert 0 < first[0].train_elapsed_s < first[1].train_elapsed_s
    train(store, "geohat_cpu_tiny", out, max_steps=6, **kw)  # resumes at step 4
    ckpts = run_checkpoints(out)
    assert [c.global_step for c in ckpts] == [2, 4, 6]
    assert ckpts[2].train_elapsed_s > ckpts[1].train_elapsed_s == first[1].train_elapsed_s

    report = tmp_path / "several.json"
    res = CliRunner().invoke(
        evaluate_cmd,
        ["--run", str(out), "--task", TASK, "--episodes", "1", "--runs", "1", "--max-steps", "4",
         "--workers", "0", "--no-progress", "--json-out", str(report)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    saved = json.loads(report.read_text())["checkpoints"]
    assert [c["global_step"] for c in saved] == [2, 4, 6]
    assert len({tuple(r["seed"] for r in c["report"]["results"]) for c in saved}) == 1
    assert (out / "success_vs_time.png").stat().st_size > 1000
    assert "train min" in res.output and len(res.output.split("success")) > 3
    # Neither a checkpoint nor a run: a usage error that says what to give.
    res = CliRunner().invoke(evaluate_cmd, ["--task", TASK])
    assert res.exit_code == 2 and "--checkpoint FILE" in res.output


def test_every_minutes_keeps_the_first_checkpoint_past_each_mark_and_the_last() -> None:
    from geohat_data.sim.evaluate_run import RunCheckpoint, every_minutes

    ckpts = [RunCheckpoint(Path(f"s{i}"), 500 * i, 60.0 * m) for i, m in
             enumerate([4, 8, 12, 16, 20.5, 23], start=1)]  # fmt: skip
    assert [c.global_step for c in every_minutes(ckpts, 10)] == [1500, 2500, 3000]
    assert every_minutes(ckpts, 100) == [ckpts[-1]]
    # Older checkpoints without their training time: all of them.
    old = [RunCheckpoint(Path("a"), 500, None), RunCheckpoint(Path("b"), 1000, None)]
    assert every_minutes(old, 10) == old
    with pytest.raises(ValueError, match="minutes must be > 0"):
        every_minutes(ckpts, 0)
