"""`geohat-data collect` on the built-in offline scenes: real envs, real experts, real stores."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from geohat_data.sim.collector import collect, rollout_spec_for_task
from geohat_data.sim.runtime import make_env
from geohat_data.sim.tasks import get_task, load_tasks
from geohat_data.store.merge import merge_stores
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store

REPO = Path(__file__).resolve().parent.parent
BUILTIN = [name for name, t in load_tasks().items() if t.kind == "builtin"]

pytestmark = [pytest.mark.render, pytest.mark.slow]


def _cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    env = dict(os.environ, LP_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        **kwargs,
    )


def _replay_first_success(task_name: str, seed: int, actions: np.ndarray) -> list[bool]:
    """Success flags from replaying the stored actions on a fresh env with the same seed."""
    spec = dataclasses.replace(
        rollout_spec_for_task(get_task(task_name)),
        env_kwargs={**get_task(task_name).env_kwargs, "obs_mode": "state_dict"},
    )
    env = make_env(spec)
    try:
        env.reset(seed=seed)
        flags = []
        for a in actions:
            _, _, _, _, info = env.step(a)
            flags.append(bool(np.asarray(info["success"]).reshape(-1)[0]))
        return flags
    finally:
        env.close()


@pytest.mark.parametrize("task_name", BUILTIN)
def test_collect_builtin_task_truncates_at_first_success(task_name: str, tmp_path: Path) -> None:
    out = tmp_path / f"{task_name}.zarr"
    result = _cli(
        "collect",
        "--task",
        task_name,
        "--episodes",
        "2",
        "-o",
        str(out),
        "--workers",
        "2",
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert validate_store(out).ok
    store = open_store(out)
    assert store.num_episodes == 2
    assert store.attrs["task"] == task_name
    seeds = [m["seed"] for m in store.all_episode_meta()]
    assert len(set(seeds)) == 2
    meta = store.episode_meta(0)
    assert meta["success_step"] == meta["length"] - 1 and meta["truncated_at_success"]
    assert meta["expert"]["type"] == "scripted"
    ep = store.load_episode(0)
    task = get_task(task_name)
    assert ep.state.shape[1] == task.state_dim
    assert np.all(np.abs(ep.action) <= 1.0)
    # A camera whose field of view the task overrides (sensor_configs) is stored with the
    # intrinsics it rendered with: fx = (width / 2) / tan(fov / 2).
    overrides = task.env_kwargs.get("sensor_configs", {})
    for uid, name in task.cameras.items():
        if "fov" in overrides.get(uid, {}):
            fx = float(ep.cameras[name].per_step_intrinsics()[0, 0, 0])
            width = ep.cameras[name].rgb.shape[2]
            assert fx == pytest.approx(width / 2 / np.tan(overrides[uid]["fov"] / 2), rel=1e-4)
    # The cut is exactly at the first success: replaying the stored actions succeeds at the
    # last stored step and not before it.
    flags = _replay_first_success(task_name, meta["seed"], ep.action)
    assert flags[-1] and not any(flags[:-1]), flags
    _assert_poses_put_the_floor_at_zero(store)


def _assert_poses_put_the_floor_at_zero(store) -> None:
    """Each camera's recorded pose takes its valid PointMap points into the base frame, where
    the floor (world z = 0, base_link at floor level) is at z = 0: most of the lowest points of
    every camera lie within 1 cm of it, and no point is far below it. A pose in the wrong axes
    or frame scatters them."""
    assert store.has_camera_poses and store.attrs["geohat_format"]["version"] == 2
    scale = store.attrs["pointmap"]["scale"]
    ep = store.load_episode(0)
    for cam, frames in ep.cameras.items():
        pose = frames.cam_pose_wrt_base
        assert pose.shape == (ep.length, 4, 4)
        z_all = []
        for t in range(0, ep.length, 10):
            pts = frames.pointmap[t][frames.pointmap_valid[t]].astype(np.float64) / scale
            z_all.append((pts @ pose[t, :3, :3].T + pose[t, :3, 3])[:, 2])
        z = np.concatenate(z_all)
        assert z.min() > -0.02, (cam, z.min())
        lowest = np.sort(z)[: max(50, z.size // 50)]
        assert np.mean(np.abs(lowest) < 0.01) > 0.9, (cam, np.quantile(z, [0, 0.02, 0.1]))


def test_kill_and_resume_loses_and_repeats_nothing(tmp_path: Path) -> None:
    out = tmp_path / "pick.zarr"
    args = [
        "collect",
        "--task",
        "builtin_pick_cube",
        "--episodes",
        "4",
        "-o",
        str(out),
        "--workers",
        "2",
        "--no-progress",
    ]
    env = dict(os.environ, LP_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "geohat_data.cli", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.time() + 400
    try:
        while time.time() < deadline:
            time.sleep(1.0)
            if (out / "zarr.json").exists() and open_store(out).num_episodes >= 1:
                break
            assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        else:
            pytest.fail("no episode committed in time")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the collector and its workers, mid-episode
        proc.wait()
    killed_at = open_store(out).num_episodes
    assert 1 <= killed_at < 4 and validate_store(out).ok
    result = _cli(*args)
    assert result.returncode == 0, result.stderr[-3000:]
    store = open_store(out)
    seeds = [m["seed"] for m in store.all_episode_meta()]
    assert store.num_episodes == 4 and len(set(seeds)) == 4, seeds
    failed = set(store.attrs["collection"]["failed_seeds"])
    assert not failed & set(seeds)
    assert validate_store(out).ok


def test_shards_merged_equal_one_run(tmp_path: Path) -> None:
    task = get_task("builtin_pick_cube")
    spec = rollout_spec_for_task(task)
    one = collect(spec, tmp_path / "one.zarr", episodes=2, workers=2, progress=False)
    assert one.committed == 2
    for shard in (0, 1):
        collect(
            spec,
            tmp_path / f"s{shard}.zarr",
            episodes=1,
            workers=1,
            shard=shard,
            num_shards=2,
            progress=False,
        )
    s0, s1 = (open_store(tmp_path / f"s{i}.zarr") for i in (0, 1))
    assert {m["seed"] for m in s0.all_episode_meta()} <= {0, 2, 4, 6, 8}
    assert {m["seed"] for m in s1.all_episode_meta()} <= {1, 3, 5, 7, 9}
    merge_stores(
        [tmp_path / "s0.zarr", tmp_path / "s1.zarr"], tmp_path / "merged.zarr", progress=False
    )
    merged, single = open_store(tmp_path / "merged.zarr"), open_store(tmp_path / "one.zarr")
    by_seed = {m["seed"]: i for i, m in enumerate(single.all_episode_meta())}
    assert merged.num_episodes == 2
    compared = 0
    for i, m in enumerate(merged.all_episode_meta()):
        if m["seed"] in by_seed:
            a, b = merged.load_episode(i), single.load_episode(by_seed[m["seed"]])
            np.testing.assert_array_equal(a.action, b.action)
            np.testing.assert_array_equal(a.cameras["wrist"].rgb, b.cameras["wrist"].rgb)
            compared += 1
    # The expert succeeds on seeds 0 and 1, so both runs hold exactly those two.
    assert compared == 2
    assert validate_store(tmp_path / "merged.zarr").ok


def test_mshab_task_without_assets_fails_fast(tmp_path: Path) -> None:
    result = _cli(
        "collect",
        "--task",
        "open_fridge",
        "--episodes",
        "1",
        "-o",
        str(tmp_path / "f.zarr"),
        "--asset-dir",
        str(tmp_path / "assets"),
    )
    assert result.returncode == 2
    assert "mshab" in result.stderr and "download_asset ReplicaCAD" in result.stderr
    assert "mshab_checkpoints" in result.stderr
    assert not (tmp_path / "f.zarr").exists() and not (tmp_path / "assets").exists()


def test_truncate_at_success_false_keeps_whole_episodes(tmp_path: Path) -> None:
    """A task that does not truncate (and keeps every episode) records all max_steps steps."""
    from geohat_data.store.reader import open_store

    task = get_task("builtin_pick_cube").replace(
        truncate_at_success=False, max_steps=15, episode_filter={"type": "none"}
    )
    report = collect(
        rollout_spec_for_task(task), tmp_path / "w.zarr", episodes=1, workers=0, progress=False
    )
    assert report.committed == 1
    store = open_store(tmp_path / "w.zarr")
    assert store.episode_lengths.tolist() == [15]
    meta = store.episode_meta(0)
    assert meta["attempt_steps"] == 15 and meta["truncated_at_success"] is False


def test_action_noise_executes_perturbed_and_records_the_experts_actions(tmp_path: Path) -> None:
    """DART: the env executes expert + noise, the store holds the expert's own actions."""
    from geohat_data.sim.collector import CollectionMismatchError

    task = get_task("builtin_pick_cube").replace(
        truncate_at_success=False, max_steps=30, episode_filter={"type": "none"}
    )
    clean_spec = rollout_spec_for_task(task)
    # A push from the very first step: burst_prob 1, 3 steps, then again.
    noise = {"arm": 0.5, "base": 0.5, "corr_steps": 3.0, "burst_prob": 1.0}
    noisy_spec = dataclasses.replace(clean_spec, action_noise=noise)
    for name, spec in (("clean", clean_spec), ("noisy", noisy_spec)):
        collect(spec, tmp_path / f"{name}.zarr", episodes=1, workers=0, progress=False)
    clean = open_store(tmp_path / "clean.zarr").load_episode(0)
    noisy_store = open_store(tmp_path / "noisy.zarr")
    noisy = noisy_store.load_episode(0)
    assert noisy_store.episode_meta(0)["action_noise"] == noise
    assert noisy_store.attrs["collection"]["action_noise"] == noise
    # Same seed, same first observation: the first recorded action is the expert's, without the
    # push the env executed; from then on the pushed robot's states and the corrections differ.
    np.testing.assert_array_equal(noisy.state[0], clean.state[0])
    np.testing.assert_array_equal(noisy.action[0], clean.action[0])
    assert not np.allclose(noisy.state[5], clean.state[5])
    assert np.all(np.abs(noisy.action) <= 1.0)
    with pytest.raises(CollectionMismatchError, match="action_noise"):
        collect(clean_spec, tmp_path / "noisy.zarr", episodes=2, workers=0, progress=False)


def test_env_batching_is_one_rule_for_collect_and_evaluate(tmp_path: Path) -> None:
    from geohat_data.sim.runtime import plan_env_batching

    mshab, builtin = get_task("open_fridge"), get_task("builtin_pick_cube")
    # The GPU sim (MS-HAB's default) and --num-envs > 1 mean one in-process batch.
    plan = plan_env_batching(mshab, "gpu", None, 64)
    assert (plan.workers, plan.num_envs, plan.in_process) == (0, 64, True)
    assert plan_env_batching(mshab, "gpu", None, None).num_envs == 252
    # The CPU sim: one env per worker process, at most the usable CPUs.
    plan = plan_env_batching(builtin, None, None, None)
    assert plan.num_envs == 1 and 1 <= plan.workers <= 2
    assert plan_env_batching(builtin, "cpu", 0, None).in_process
    for backend, workers in (("cpu", None), ("cpu", 0), ("physx_cpu", 0), ("gpu", 2)):
        with pytest.raises(ValueError, match="num_envs=4 .* needs the GPU sim"):
            plan_env_batching(builtin, backend, workers, 4)
    spec = rollout_spec_for_task(builtin, sim_backend="cpu")
    with pytest.raises(ValueError, match="num_envs=2 .*CPU sim holds one env per process"):
        collect(spec, tmp_path / "p.zarr", episodes=1, workers=0, num_envs=2, progress=False)
    assert not (tmp_path / "p.zarr").exists()
    result = _cli(
        "collect",
        "--task",
        "builtin_pick_cube",
        "--episodes",
        "1",
        "--num-envs",
        "2",
        "-o",
        str(tmp_path / "c.zarr"),
    )
    assert result.returncode == 2 and "--sim-backend gpu" in result.stderr
    assert not (tmp_path / "c.zarr").exists()


def test_sb3_expert_failures_are_dropped_and_counted(tmp_path: Path) -> None:
    from geohat_data.sim.train_expert import train_expert

    task = get_task("builtin_pick_cube")
    model = train_expert(
        task.env_id,
        tmp_path / "tiny_ppo",
        algo="ppo",
        total_steps=256,
        env_kwargs=task.env_kwargs,
        eval_episodes=1,
        progress=False,
    )
    result = _cli(
        "collect",
        "--task",
        "builtin_pick_cube",
        "--episodes",
        "2",
        "-o",
        str(tmp_path / "sb3.zarr"),
        "--workers",
        "0",
        "--expert-checkpoint",
        str(model),
        "--expert-type",
        "sb3_ppo",
        "--max-attempts",
        "2",
        "--no-progress",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    store = open_store(tmp_path / "sb3.zarr")
    record = store.attrs["collection"]
    # An untrained policy never succeeds: nothing is stored, every attempt is counted.
    assert store.num_episodes == 0 and record["attempts"] == 2 and record["failures"] == 2
    assert sorted(record["failed_seeds"]) == [0, 1]
    assert record["expert_description"]["algo"] == "ppo"
    assert "expert success rate 0.0 %" in result.stdout
    assert json.loads(model.with_suffix(".json").read_text())["algo"] == "ppo"


def test_commit_queue_is_bounded_so_episodes_never_pile_up() -> None:
    """A writer slower than the rollouts makes the producer wait at `max_pending` jobs."""
    import threading

    from geohat_data.sim.collector import _CommitThread

    release, committed = threading.Event(), []

    def commit(job: int) -> None:
        release.wait(timeout=30)
        committed.append(job)

    committer = _CommitThread(commit, max_pending=2)
    producer = threading.Thread(target=lambda: [committer.put(i) for i in range(6)])
    producer.start()
    producer.join(timeout=1.0)
    # One job in commit, two waiting: the fourth put blocks.
    assert producer.is_alive() and committed == []
    release.set()
    producer.join(timeout=30)
    committer.close()
    assert committed == list(range(6))
    assert committer.blocked_s >= 0.9  # what collect turns into its "writing was the bottleneck"
