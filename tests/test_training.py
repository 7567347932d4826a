"""Training: the tiny config overfits demonstrations collected in a built-in scene, checkpoints
round-trip into a runnable policy, reruns resume, and the `train` command drives it all.

One episode of `builtin_pick_cube` is collected once for the module (real env, scripted expert,
real store); every run trains the real tiny GeoHAT on it.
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
CONFIG = "geohat_cpu_tiny"
# The tiny config's schedule is the paper's (lr 1e-4, 500 warmup steps, 30k steps); a short CPU
# test takes a larger step and a short warmup so 200 steps are enough to overfit.
FAST = {"training.optimizer.lr": 3e-3, "training.lr_scheduler.warmup_steps": 10}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from geohat_data.sim.collector import collect, rollout_spec_for_task
    from geohat_data.sim.tasks import get_task

    path = tmp_path_factory.mktemp("data") / "pick.zarr"
    report = collect(
        rollout_spec_for_task(get_task(TASK)), path, episodes=1, workers=0, progress=False
    )
    assert report.committed == 1, report.summary()
    return path


def _capture() -> Any:
    """A callback keeping the LightningModule after training (to compare with the checkpoint)."""
    import lightning.pytorch as pl

    class Capture(pl.Callback):
        module: Any = None

        def on_train_end(self, trainer: Any, pl_module: Any) -> None:
            self.module = pl_module

    return Capture()


@pytest.fixture(scope="module")
def overfit_run(store: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from geohat_data.training import train

    capture = _capture()
    out = tmp_path_factory.mktemp("overfit")
    result = train(
        store,
        CONFIG,
        out,
        max_steps=200,
        batch_size=16,
        num_workers=0,
        progress=False,
        overrides={**FAST, "training.val_fraction": 0.0},
        callbacks=[capture],
    )
    return {"result": result, "module": capture.module, "out": out}


def test_training_with_workers_leaves_no_worker_behind(store: Path, tmp_path: Path) -> None:
    # The persistent loader workers are stopped when fit ends (the datamodule's teardown), not
    # left to the garbage collector or to exit, where they once kept the process waiting.
    import multiprocessing as mp

    from geohat_data.training import train

    before = set(mp.active_children())
    result = train(
        store,
        CONFIG,
        tmp_path,
        max_steps=2,
        batch_size=8,
        num_workers=1,
        progress=False,
        overrides=FAST,
        final_validation=False,
    )
    assert result.global_step == 2
    left = [p for p in mp.active_children() if p not in before]
    assert not left, f"loader workers still running after train(): {left}"


@pytest.mark.parametrize("num_workers", [0, 1])
def test_the_same_command_twice_trains_the_same_weights(
    store: Path, tmp_path: Path, num_workers: int
) -> None:
    """Seeded init, data order, crops and diffusion noise (a loader worker included): two runs
    of one command give the same loss at every step and the same final weights, bit for bit,
    on CPU with a fixed thread count."""
    from geohat_data.training import read_checkpoint, train

    runs = [
        train(
            store,
            CONFIG,
            tmp_path / f"run{i}",
            max_steps=5,
            batch_size=8,
            num_workers=num_workers,
            progress=False,
            overrides=FAST,
            final_validation=False,
        )  # fmt: skip
        for i in range(2)
    ]
    assert len(runs[0].loss_history) == 5
    assert runs[0].loss_history == runs[1].loss_history
    a, b = (read_checkpoint(r.checkpoint).state_dict for r in runs)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # A different seed is a different run (the comparison above can fail).
    other = train(
        store, CONFIG, tmp_path / "seed1", max_steps=5, batch_size=8, num_workers=num_workers,
        progress=False, overrides={**FAST, "training.seed": 1}, final_validation=False,
    )  # fmt: skip
    assert other.loss_history != runs[0].loss_history


def test_tiny_config_overfits_collected_demos(overfit_run: dict[str, Any]) -> None:
    result = overfit_run["result"]
    losses = np.array([loss for _, loss in result.loss_history])
    assert len(losses) == 200 and result.global_step == 200
    first, last = losses[:5].mean(), losses[-20:].mean()
    assert first / last >= 10.0, f"training loss fell only {first / last:.1f}x ({first} -> {last})"
    assert np.isfinite(losses).all()


def test_checkpoint_round_trips_into_a_runnable_policy(
    overfit_run: dict[str, Any], store: Path
) -> None:
    from geohat_data.dataset import GeoHATDataset
    from geohat_data.training import load_policy
    from geohat_data.training.config import load_train_config

    ckpt = Path(overfit_run["result"].checkpoint)
    assert ckpt.name == "last.ckpt" and ckpt.is_file()
    module = overfit_run["module"]
    ds = GeoHATDataset(store, split="all", random_crop=False)
    batch = ds.get_batch(np.arange(0, len(ds), 7))

    def predict(policy: Any) -> dict[str, torch.Tensor]:
        return policy.predict_action(batch, generator=torch.Generator().manual_seed(3))

    module.eval()
    raw_expected = predict(module.policy)
    module.swap_in_ema()
    ema_expected = predict(module.policy)
    module.swap_out_ema()
    # EMA and raw weights really differ after 200 steps (else the test below proves nothing).
    assert not torch.allclose(raw_expected["action_arm"], ema_expected["action_arm"])

    for use_ema, expected in ((True, ema_expected), (False, raw_expected)):
        runnable = load_policy(ckpt, device="cpu", use_ema=use_ema)
        got = runnable.predict_normalized(batch, generator=torch.Generator().manual_seed(3))
        for key in ("action_arm", "action_base"):
            torch.testing.assert_close(got[key], expected[key], rtol=0, atol=1e-6)

    runnable = load_policy(ckpt, device="cpu")
    assert runnable.global_step == 200
    norms = ds.normalizers_dict()
    assert runnable.state_normalizer.to_dict() == norms["state"]
    assert runnable.action_normalization.action.to_dict() == norms["action"]
    assert runnable.embodiment.to_attrs() == norms["embodiment"]
    assert runnable.meta["model_config"] == load_train_config(CONFIG)["model"]
    assert runnable.meta["training_config"]["optimizer"]["lr"] == FAST["training.optimizer.lr"]
    assert runnable.camera_names == ["head", "wrist"] and runnable.horizon == 16
    seeds = runnable.training_seeds()[TASK]
    assert len(seeds) == 1

    # Unnormalized actions: the stored action normalizer inverted, arm and base put back at
    # their dims of the 13-dim Fetch action.
    chunk = runnable.predict_chunk(batch, generator=torch.Generator().manual_seed(3))
    assert chunk.shape == (len(batch["state"]), 16, 13)
    expected_raw = ds.unnormalize_action(
        ema_expected["action_arm"].numpy(), ema_expected["action_base"].numpy()
    )
    np.testing.assert_allclose(chunk, np.clip(expected_raw, -1, 1), atol=1e-6)


def test_auxiliary_targets_train_a_head_and_stay_out_of_the_policys_state(
    tmp_path: Path,
) -> None:
    """A store recording the object pose trains, with training.aux_state, a policy whose state
    leaves the pose out: the auxiliary loss is logged and falls, the checkpoint rebuilds the
    head (fed to the decoder), and the plain task evaluates it in a real env."""
    from geohat_data.sim.collector import collect, rollout_spec_for_task
    from geohat_data.sim.evaluate import evaluate
    from geohat_data.sim.tasks import get_task
    from geohat_data.training import load_policy, train
    from geohat_data.training.train import read_metrics

    task = get_task(TASK)
    recorded = task.replace(state={"privileged_extras": ["obj_pose_wrt_base"]})
    store = tmp_path / "pose.zarr"
    report = collect(rollout_spec_for_task(recorded), store, episodes=1, workers=0, progress=False)
    assert report.committed == 1, report.summary()
    pose = [f"obj_pose_wrt_base_{i}" for i in range(3)]
    result = train(
        store,
        CONFIG,
        tmp_path / "run",
        max_steps=60,
        batch_size=16,
        num_workers=0,
        progress=False,
        overrides={
            **FAST,
            "training.val_fraction": 0.0,
            "training.log_every_steps": 5,
            "training.aux_state": pose,
            "model.auxiliary.feed_decoder": True,
        },
    )
    aux = [v for _, v in read_metrics(tmp_path / "run")["train/loss_aux"]]
    assert len(aux) >= 10 and np.mean(aux[-3:]) < np.mean(aux[:3]) / 2, aux

    runnable = load_policy(result.checkpoint, device="cpu")
    assert list(runnable.state_names) == list(task.state_names)
    assert runnable.policy.aux_dim == 3 and runnable.policy.feeds_aux
    assert runnable.meta["normalizers"]["aux"]["names"] == pose
    assert runnable.describe()["aux_targets"] == pose and runnable.describe()["aux_fed_to_decoder"]
    # A prediction records the head's output the decoder was conditioned on, in meters.
    from geohat_data.dataset import GeoHATDataset

    ds = GeoHATDataset(store, split="all", random_crop=False, aux_state=tuple(pose))
    batch = ds.get_batch(np.arange(8) * 2)
    runnable.predict_chunk(batch, generator=torch.Generator().manual_seed(0), rows=[4, 1, 7])
    with torch.no_grad():
        head = runnable.policy.predict_aux(runnable.policy_input(batch)).numpy()
    head = runnable.aux_normalizer.unnormalize(head.astype(np.float64))
    assert sorted(runnable.last_aux) == [1, 4, 7]
    for row in (1, 4, 7):
        np.testing.assert_allclose(runnable.last_aux[row], head[row], atol=1e-5)
    poses = np.random.default_rng(0).normal(size=(2, 7))
    truth = runnable.aux_truth({"sensor_data": {}, "extra": {"obj_pose_wrt_base": poses}})
    np.testing.assert_allclose(truth, poses[:, :3], atol=1e-6)

    ev = evaluate(
        result.checkpoint, TASK, episodes=1, runs=1, workers=0, max_steps=20, progress=False
    )
    assert len(ev.results) == 1 and ev.predictions >= 2
    # The head's error in the policy's own rollout, per target, in meters.
    assert ev.results[0].aux_predictions == ev.predictions
    assert ev.aux_rmse is not None and list(ev.aux_rmse["all"]) == pose
    assert list(ev.aux_rmse["first"]) == pose  # one episode: its first prediction
    np.testing.assert_allclose(
        [ev.aux_rmse["first"][n] ** 2 for n in pose], ev.results[0].aux_first_sq_err
    )
    assert all(0 < v < 5 for v in ev.aux_rmse["all"].values()), ev.aux_rmse
    assert "auxiliary head RMSE" in ev.summary()


def test_receding_horizon_predicts_every_n_action_steps(
    overfit_run: dict[str, Any], store: Path
) -> None:
    from geohat_data.dataset import GeoHATDataset
    from geohat_data.training import load_policy

    runnable = load_policy(Path(overfit_run["result"].checkpoint), device="cpu")
    ds = GeoHATDataset(store, split="all", random_crop=False)
    obs = ds.get_batch([0, 1])
    calls: list[int] = []
    original = runnable.predict_chunk

    def counting(*args: Any, **kwargs: Any) -> np.ndarray:
        out = original(*args, **kwargs)
        calls.append(out.shape[0])
        return out

    runnable.predict_chunk = counting  # type: ignore[method-assign]
    gen = torch.Generator().manual_seed(0)
    executed = np.stack([runnable.act(obs, generator=gen) for _ in range(17)])
    assert calls == [2, 2, 2]  # steps 0, 8 and 16, for both envs at once
    expected = original(obs, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(executed[:8].transpose(1, 0, 2), expected[:, :8], atol=1e-6)
    # One env reset: only that env predicts at the next step.
    runnable.reset(env_ids=[1])
    runnable.act(obs, generator=gen)
    assert calls[-1] == 1


def test_a_base_replan_replaces_only_the_queued_base_actions(
    overfit_run: dict[str, Any], store: Path
) -> None:
    """base_replan_steps = 3 with 8 executed per chunk: full chunks at steps 0, 8 and 16, base
    re-plans at 3, 6, 11 and 14. The arm executes its chunk as predicted; the base takes the
    latest re-plan's actions for the steps still queued."""
    from geohat_data.dataset import GeoHATDataset
    from geohat_data.sim.evaluate import configure_sampling
    from geohat_data.training import load_policy

    runnable = load_policy(Path(overfit_run["result"].checkpoint), device="cpu")
    configure_sampling(runnable, base_replan_steps=3)
    ds = GeoHATDataset(store, split="all", random_crop=False)
    obs = ds.get_batch([0, 1])
    chunks: list[np.ndarray] = []
    original = runnable.predict_chunk

    def recording(*args: Any, **kwargs: Any) -> np.ndarray:
        out = original(*args, **kwargs)
        chunks.append(out.copy())  # act() edits the queued actions in place
        return out

    runnable.predict_chunk = recording  # type: ignore[method-assign]
    gen = torch.Generator().manual_seed(0)
    runnable.reset(num_envs=2)
    due = []
    executed = []
    for _ in range(17):
        due.append((runnable.needs_prediction(), runnable.needs_base_replan()))
        executed.append(runnable.act(obs, generator=gen))
    executed_steps = np.stack(executed, axis=1)  # (env, step, A)
    assert len(chunks) == 7
    assert [t for t, (full, base) in enumerate(due) if full] == [0, 8, 16]
    assert [t for t, (full, base) in enumerate(due) if base] == [3, 6, 11, 14]
    assert all(d in ([], [0, 1]) for pair in due for d in pair)  # both envs at once
    arm = runnable.action_normalization.arm_dims
    base = runnable.action_normalization.base_dims
    first, at3, at6 = chunks[0], chunks[1], chunks[2]
    np.testing.assert_allclose(executed_steps[:, :8, arm], first[:, :8, arm], atol=1e-6)
    np.testing.assert_allclose(executed_steps[:, :3, base], first[:, :3, base], atol=1e-6)
    np.testing.assert_allclose(executed_steps[:, 3:6, base], at3[:, :3, base], atol=1e-6)
    np.testing.assert_allclose(executed_steps[:, 6:8, base], at6[:, :2, base], atol=1e-6)
    # A re-plan is a new sample, so the check above tells the two plans apart.
    assert not np.allclose(at3[:, :3, base], first[:, 3:6, base], atol=1e-6)
    np.testing.assert_allclose(executed_steps[:, 8:11, arm], chunks[3][:, :3, arm], atol=1e-6)
    # After an env's reset its counter starts again: only the full prediction is due.
    runnable.reset(env_ids=[1])
    assert runnable.needs_prediction() == [1] and runnable.needs_base_replan() == []
    with pytest.raises(ValueError, match="re-plan the base every 1..7"):
        configure_sampling(runnable, base_replan_steps=8)


def test_rerun_resumes_the_step_count_and_ema(store: Path, tmp_path: Path) -> None:
    from geohat_data.config import ConfigError
    from geohat_data.training import read_checkpoint, train

    sets = {**FAST, "training.checkpoint_every_steps": 2, "training.log_every_steps": 1}
    common = {"batch_size": 8, "num_workers": 0, "progress": False, "overrides": sets}
    first = train(store, CONFIG, tmp_path, max_steps=6, **common)
    assert first.global_step == 6 and first.start_step == 0
    assert read_checkpoint(first.checkpoint).meta["ema"]["state"]["optimization_step"] == 6

    second = train(store, CONFIG, tmp_path, max_steps=10, keep_checkpoints=True, **common)
    assert second.start_step == 6 and second.global_step == 10 and second.steps_this_run == 4
    assert [s for s, _ in second.loss_history] == [7, 8, 9, 10]
    # keep_checkpoints kept the step checkpoints of the second start (8 and 10); both starts'
    # metrics are read back and plotted into curves.png.
    kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("step*.ckpt"))
    assert kept == ["step0000008.ckpt", "step0000010.ckpt"], kept
    from geohat_data.training.train import read_metrics

    assert "train/loss" in read_metrics(tmp_path)
    assert (tmp_path / "curves.png").stat().st_size > 0
    meta = read_checkpoint(second.checkpoint).meta
    assert meta["global_step"] == 10 and meta["ema"]["state"]["optimization_step"] == 10
    assert json.loads((tmp_path / "train_summary.json").read_text())["global_step"] == 10

    # Another model in the same folder is refused, naming the key.
    with pytest.raises(ConfigError, match="model_config/fusion"):
        train(
            store,
            CONFIG,
            tmp_path,
            max_steps=12,
            batch_size=8,
            num_workers=0,
            progress=False,
            overrides={**FAST, "model.fusion": "addition"},
        )
    with pytest.raises(FileExistsError):
        train(store, CONFIG, tmp_path, max_steps=12, resume=False, **common)


def test_last_checkpoint_holds_the_final_step(store: Path, tmp_path: Path) -> None:
    """max_steps need not be a checkpoint step: last.ckpt still holds the end of training."""
    from geohat_data.training import read_checkpoint, train

    result = train(
        store,
        CONFIG,
        tmp_path,
        max_steps=6,
        batch_size=8,
        num_workers=0,
        progress=False,
        final_validation=False,
        overrides={**FAST, "training.checkpoint_every_steps": 4},
    )
    loaded = read_checkpoint(result.checkpoint)
    assert loaded.global_step == 6
    assert loaded.meta["ema"]["state"]["optimization_step"] == 6


def test_resume_refuses_stores_whose_statistics_changed(store: Path, tmp_path: Path) -> None:
    import shutil

    from geohat_data.config import ConfigError
    from geohat_data.store.reader import open_store
    from geohat_data.store.writer import EpisodeWriter
    from geohat_data.synthetic import synthetic_episode
    from geohat_data.training import train

    copy = tmp_path / "copy.zarr"
    shutil.copytree(store, copy)
    common = {"batch_size": 8, "num_workers": 0, "progress": False, "overrides": FAST}
    train(copy, CONFIG, tmp_path / "run", max_steps=2, **common)
    embodiment = open_store(copy).embodiment
    extra = synthetic_episode(embodiment, 20, seed=7)
    if open_store(copy).has_camera_poses:  # a collected store records the camera poses
        for frames in extra.cameras.values():
            frames.cam_pose_wrt_base = np.repeat(np.eye(4, dtype=np.float32)[None], 20, axis=0)
    with EpisodeWriter(copy) as writer:  # an episode appended: the normalization moves
        writer.append(extra)
    with pytest.raises(ConfigError, match="normalizers: the stores' statistics differ"):
        train(copy, CONFIG, tmp_path / "run", max_steps=4, **common)


def test_rank_batch_sampler_splits_batches_between_ranks() -> None:
    from geohat_data.training.datamodule import RankBatchSampler

    per_rank = []
    for rank in range(3):
        sampler = RankBatchSampler(100, 8, rank=rank, world_size=3, shuffle=True, seed=5)
        sampler.set_epoch(2)
        batches = [idx for _, idx in sampler]
        assert len(batches) == len(sampler) == 13 // 3
        per_rank.append(np.concatenate(batches))
    everything = np.concatenate(per_rank)
    assert len(np.unique(everything)) == len(everything)  # no sample on two ranks
    # The same order as the unsharded sampler of the same epoch, interleaved by rank.
    from geohat_data.dataset import IndexBatchSampler

    whole = IndexBatchSampler(100, 8, shuffle=True, seed=5, epoch=2)
    first_batches = [idx for _, idx in whole][:3]
    for rank in range(3):
        np.testing.assert_array_equal(per_rank[rank][:8], first_batches[rank])


def test_train_command(store: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from geohat_data.training.cli import train_cmd

    out = tmp_path / "run"
    args = [
        "--dataset",
        str(store),
        "--config",
        CONFIG,
        "--out",
        str(out),
        "--max-steps",
        "3",
        "--batch-size",
        "8",
        "--num-workers",
        "0",
        "--no-progress",
        "--set",
        "training.optimizer.lr=0.003",
        "--set",
        "model.geometry.input=none",
    ]
    result = CliRunner().invoke(train_cmd, args)
    assert result.exit_code == 0, result.output
    assert "step 3" in result.output and (out / "checkpoints" / "last.ckpt").is_file()
    from geohat_data.training import read_checkpoint

    meta = read_checkpoint(out / "checkpoints" / "last.ckpt").meta
    assert meta["model_config"]["geometry"]["input"] == "none"  # the ablation switch arrived

    # --max-minutes stops a run long before its steps (the schedule still spans them).
    timed = [*args[:5], str(tmp_path / "timed"), "--max-steps", "100000", *args[8:]]
    result = CliRunner().invoke(train_cmd, [*timed, "--max-minutes", "0.002"])
    assert result.exit_code == 0, result.output
    stopped = read_checkpoint(tmp_path / "timed" / "checkpoints" / "last.ckpt").meta
    assert 0 < stopped["global_step"] < 100, stopped["global_step"]

    bad = CliRunner().invoke(
        train_cmd,
        ["--dataset", str(store), "--config", "no_such_config", "--out", str(tmp_path / "x")],
    )
    assert bad.exit_code == 2 and "no_such_config" in bad.output


def test_num_nodes_is_lightnings_multi_node_training(store: Path, tmp_path: Path) -> None:
    """`--num-nodes 2`: two processes standing in for two machines (NODE_RANK, MASTER_ADDR and
    MASTER_PORT, as torchrun or SLURM set them) train one run together with DDP on CPU."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "train", "--dataset", str(store),
        "--config", CONFIG, "--out", str(out), "--max-steps", "2", "--batch-size", "4",
        "--num-workers", "0", "--no-progress", "--accelerator", "cpu", "--devices", "1",
        "--strategy", "ddp", "--num-nodes", "2",
    ]  # fmt: skip
    repo = str(Path(__file__).resolve().parent.parent)
    procs = [
        subprocess.Popen(
            cmd,
            env=dict(
                os.environ,
                PYTHONPATH=repo,
                NODE_RANK=str(rank),
                MASTER_ADDR="127.0.0.1",
                MASTER_PORT=str(port),
                OMP_NUM_THREADS="1",
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for rank in (0, 1)
    ]
    outputs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs[0][-2000:] + outputs[1][-2000:]
    assert "2 device(s)" in outputs[0], outputs[0][-2000:]
    assert (out / "checkpoints" / "last.ckpt").is_file()


def test_a_time_budget_replans_the_cosine_to_end_at_the_deadline_when_the_cpu_slows(
    store: Path, tmp_path: Path
) -> None:
    """lr_schedule_spans='time': halfway through, each step gets slower (as when other work
    starts on a shared CPU); the run still ends inside its budget with the schedule at its end,
    because it re-plans its last step from the speed it measures, where a step count fixed from
    the first part's speed would have run past the deadline."""
    import time

    import lightning.pytorch as pl

    from geohat_data.training import train

    budget_s = 20.0

    class SlowsDown(pl.Callback):
        def __init__(self) -> None:
            self.t0 = time.perf_counter()
            self.lrs: list[float] = []
            self.t_end = 0.0
            self.budget: Any = None
            self.t_half: float | None = None
            self.t_first: float | None = None
            self.steps_at_half = 0
            self.step_s = 0.0

        def on_train_batch_end(self, trainer: Any, *args: Any) -> None:
            self.lrs.append(float(trainer.optimizers[0].param_groups[0]["lr"]))
            now = time.perf_counter()
            self.t_end = now
            self.t_first = self.t_first or now
            if now - self.t0 > budget_s / 2:
                if self.t_half is None:
                    self.t_half, self.steps_at_half = now, int(trainer.global_step)
                    # From here on each step takes twice as long as it did.
                    self.step_s = (now - self.t_first) / max(1, self.steps_at_half - 1)
                time.sleep(self.step_s)

        def on_train_end(self, trainer: Any, pl_module: Any) -> None:
            self.budget = next(cb for cb in trainer.callbacks if hasattr(cb, "plans"))

    probe = SlowsDown()
    budgeted = {
        "max_time_s": budget_s,
        "lr_schedule_spans": "time",
        "batch_size": 8,
        "num_workers": 0,
        "progress": False,
        "final_validation": False,
        "overrides": {**FAST, "training.val_fraction": 0.0},
    }
    result = train(store, CONFIG, tmp_path, callbacks=[probe], **budgeted)
    plans = probe.budget.plans
    assert probe.t_half is not None and len(plans) >= 3, plans
    # The run ended at its last plan, inside the budget (counted from the call), with the
    # cosine at its end.
    assert result.global_step == plans[-1][1]
    assert probe.t_end - probe.t0 <= budget_s, probe.t_end - probe.t0
    peak = max(probe.lrs)
    assert probe.lrs[-1] < 0.05 * peak, (probe.lrs[-1], peak)
    # The plan made at full speed, just before the slowdown, was for more steps than were run:
    # kept, it would have ended past the deadline.
    before = [total for step, total in plans if step <= probe.steps_at_half]
    assert before and before[-1] > result.global_step * 1.2, (before[-1], result.global_step)

    # The budget counts across resumes: the same call again finds it spent and trains nothing.
    again = train(store, CONFIG, tmp_path, **budgeted)
    assert again.start_step == result.global_step and again.steps_this_run == 0, again
    # The budget needs a time to span.
    with pytest.raises(ValueError, match="max-minutes"):
        train(store, CONFIG, tmp_path / "b", lr_schedule_spans="time", progress=False)


def test_the_time_budgets_cosine_is_diffusers_cosine_at_a_fixed_end() -> None:
    from diffusers.optimization import get_scheduler

    from geohat_data.training.budget import WarmupCosineToTotal, planned_total_steps

    params = [torch.nn.Parameter(torch.zeros(1))]
    reference = get_scheduler(
        "cosine",
        torch.optim.SGD(params, lr=1.0),
        num_warmup_steps=10,
        num_training_steps=100,
    ).lr_lambdas[0]
    ours = WarmupCosineToTotal(10, 100)
    for step in (0, 5, 10, 37, 99, 100):
        assert ours(step) == pytest.approx(reference(step), abs=1e-12), step
    assert ours(150) == 0.0
    ours.total_steps = 200  # re-planned later: the same step is earlier in the cosine
    assert ours(99) > reference(99)
    # 50 steps in 10 s, 30 s left: 150 more; none once the time is spent.
    short = WarmupCosineToTotal(500, 120)  # the budget fits fewer steps than the warmup
    assert short(30) == pytest.approx(1.0) and short(119) < 0.01
    assert planned_total_steps(400, 50, 10.0, 30.0) == 550
    assert planned_total_steps(400, 50, 10.0, -5.0) == 400
