"""`collect`, `evaluate` and `convert` on a real multi-node Ray cluster inside the test process
(`ray.cluster_utils.Cluster`: a head without CPUs and two 1-CPU nodes): the same seeds give the
same episodes as the local path, a node removed mid-run loses and duplicates nothing, and a
killed driver leaves a store the same command resumes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store

ray = pytest.importorskip(
    "ray", reason="the [ray] extra is not installed: pip install 'geohat-data[ray]'"
)

REPO = Path(__file__).resolve().parent.parent
TASK = "builtin_pick_cube"


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    from geohat_data.cluster import RayOptions, init_ray

    os.environ.setdefault("PYTHONPATH", str(REPO))
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    nodes = [c.add_node(num_cpus=1), c.add_node(num_cpus=1)]
    c.wait_for_nodes()
    opts = RayOptions(address=c.address)
    init_ray(opts)
    yield c, nodes, opts
    ray.shutdown()
    c.shutdown()


@pytest.fixture(scope="module")
def spec():
    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.tasks import load_catalog

    return rollout_spec_for_task(load_catalog().tasks[TASK])


@pytest.fixture(scope="module")
def local_store(tmp_path_factory: pytest.TempPathFactory, spec) -> Path:
    """Seeds 0-5 collected in this process: what every Ray run must reproduce."""
    from geohat_data.sim.collector import collect

    out = tmp_path_factory.mktemp("local") / "local.zarr"
    collect(spec, out, episodes=6, workers=0, progress=False)
    return out


def _by_seed(path: Path) -> dict[int, object]:
    store = open_store(path)
    return {
        int(store.episode_meta(i)["seed"]): store.load_episode(i) for i in range(store.num_episodes)
    }


def _assert_episode_equal(ep, ref, what: str) -> None:
    """Actions, state, and each camera's RGB and PointMaps identical."""
    np.testing.assert_array_equal(ep.action, ref.action, err_msg=what)
    np.testing.assert_array_equal(ep.state, ref.state, err_msg=what)
    for cam in ref.cameras:
        np.testing.assert_array_equal(
            ep.cameras[cam].rgb, ref.cameras[cam].rgb, err_msg=f"{what} {cam}"
        )
        np.testing.assert_array_equal(
            ep.cameras[cam].pointmap, ref.cameras[cam].pointmap, err_msg=f"{what} {cam}"
        )


def _assert_same_episodes(got_path: Path, want_path: Path) -> None:
    got, want = _by_seed(got_path), _by_seed(want_path)
    assert set(got) <= set(want), (sorted(got), sorted(want))
    for seed, ep in got.items():
        _assert_episode_equal(ep, want[seed], f"seed {seed}")


def test_collect_on_ray_equals_the_local_run(
    cluster, spec, local_store: Path, tmp_path: Path
) -> None:
    from geohat_data.sim.collector import collect

    _, _, opts = cluster
    out = tmp_path / "ray.zarr"
    report = collect(spec, out, episodes=3, progress=False, ray=opts)
    assert report.layout == "2 Ray actor(s) with 1 env(s) each (cpu sim)"
    assert sum(report.workers_alive.values()) == 2
    assert validate_store(out).ok
    seeds = sorted(_by_seed(out))
    assert seeds == [0, 1, 2]
    _assert_same_episodes(out, local_store)


def test_driver_killed_leaves_a_store_the_same_command_resumes(
    cluster, local_store: Path, tmp_path: Path
) -> None:
    c, _, _ = cluster
    out = tmp_path / "killed.zarr"
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "collect", "--task", TASK, "--episodes", "3",
        "-o", str(out), "--ray-address", c.address, "--no-progress",
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if (out / "zarr.json").exists() and open_store(out).num_episodes >= 1:
            break
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert validate_store(out).ok
    assert 1 <= open_store(out).num_episodes <= 3
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stderr[-3000:]
    assert validate_store(out).ok
    assert sorted(_by_seed(out)) == [0, 1, 2]
    _assert_same_episodes(out, local_store)


def test_missing_extra_says_how_to_install(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['ray'] = None; from geohat_data.cli import main; "
        "sys.argv = ['geohat-data'] + sys.argv[1:]; main()"
    )
    run = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "collect",
            "--task",
            TASK,
            "--ray",
            "-o",
            str(tmp_path / "x.zarr"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert run.returncode == 2
    assert "pip install 'geohat-data[ray]'" in run.stderr
    assert not (tmp_path / "x.zarr").exists()


def _assert_same_stores(got: Path, want: Path) -> None:
    """Same episodes in the same order, array by array, and the same episode metadata."""
    a, b = open_store(got), open_store(want)
    assert a.num_episodes == b.num_episodes > 0
    for i in range(b.num_episodes):
        _assert_episode_equal(a.load_episode(i), b.load_episode(i), f"episode {i}")
        assert a.episode_meta(i) == b.episode_meta(i)


def test_a_result_lost_with_its_node_counts_as_a_death_and_a_raising_job_does_not() -> None:
    """A finished job's result held on a node that is then removed cannot be fetched (Ray raises
    ObjectReconstructionFailedError for actor results): that job must run again elsewhere, like
    a dead actor's, not end the collection."""
    from geohat_data.cluster import _is_death

    ref = "ab" * 20
    deaths = [
        ray.exceptions.ObjectReconstructionFailedError(ref),
        ray.exceptions.OwnerDiedError(ref, None, ""),
        ray.exceptions.ActorDiedError(),
        ray.exceptions.NodeDiedError("node gone"),
    ]
    assert all(_is_death(exc, ray) for exc in deaths)
    raised = ray.exceptions.RayTaskError("run", "traceback", ValueError("bad job"))
    for exc in (raised.as_instanceof_cause(), ValueError("bad job"), ray.exceptions.ObjectFreedError(ref, None, "")):
        assert not _is_death(exc, ray), exc


def test_convert_bags_on_ray_equals_the_local_run(cluster, tmp_path: Path) -> None:
    from geohat_data.sources.bags import convert_bags
    from tests.helpers.bags import write_bag

    _, _, opts = cluster
    small = {"width": 160, "height": 120, "fx": 96.5, "fy": 96.2, "cx": 80.3, "cy": 59.6}
    bags = tmp_path / "bags"
    bags.mkdir()
    write_bag(bags / "ep_a.bag", duration_s=1.2, **small)
    write_bag(bags / "ep_b", fmt="mcap", duration_s=1.2, seed=4, start_s=1_700_000_050.0, **small)
    write_bag(bags / "ep_c.bag", duration_s=1.2, seed=7, start_s=1_700_000_090.0, **small)
    local = convert_bags(bags, tmp_path / "local.zarr", workers=1, progress=False)
    on_ray = convert_bags(bags, tmp_path / "ray.zarr", progress=False, ray=opts)
    assert on_ray.converted == local.converted == 3
    assert validate_store(tmp_path / "ray.zarr").ok
    _assert_same_stores(tmp_path / "ray.zarr", tmp_path / "local.zarr")
    again = convert_bags(bags, tmp_path / "ray.zarr", progress=False, ray=opts)
    assert again.converted == 0 and again.skipped_existing == 3  # the same content-hash resume


@pytest.mark.render
def test_convert_h5_on_ray_equals_the_local_run(
    cluster, maniskill_recording: Path, tmp_path: Path
) -> None:
    from geohat_data.sources.maniskill_h5 import convert_h5

    _, _, opts = cluster
    kw = {"progress": False, "keep_failed": True, "truncate_at_success": False}
    local = convert_h5(maniskill_recording, tmp_path / "local.zarr", **kw)
    on_ray = convert_h5(
        maniskill_recording, tmp_path / "ray.zarr", ray=opts, block_trajectories=1, **kw
    )
    assert on_ray.converted == local.converted == 3
    assert on_ray.steps == local.steps
    assert validate_store(tmp_path / "ray.zarr").ok
    _assert_same_stores(tmp_path / "ray.zarr", tmp_path / "local.zarr")
    again = convert_h5(maniskill_recording, tmp_path / "ray.zarr", ray=opts, **kw)
    assert again.converted == 0 and again.skipped_existing == 3


@pytest.mark.render
def test_evaluate_on_ray_spreads_seeds_and_equals_the_local_run(
    cluster, local_store: Path, tmp_path: Path
) -> None:
    from geohat_data.training import evaluate, train

    _, _, opts = cluster
    run = train(
        local_store,
        "geohat_cpu_tiny",
        tmp_path / "run",
        max_steps=2,
        batch_size=8,
        num_workers=0,
        progress=False,
        limit_val_batches=1,
        overrides={"training.val_every_steps": 2, "training.checkpoint_every_steps": 2},
    )
    kw = {"episodes": 3, "runs": 1, "max_steps": 8, "progress": False}
    here = evaluate(run.checkpoint, TASK, workers=0, **kw)
    on_ray = evaluate(run.checkpoint, TASK, ray=opts, **kw)
    key = sorted((r.seed, r.steps, r.success) for r in here.results)
    assert sorted((r.seed, r.steps, r.success) for r in on_ray.results) == key
    assert len({r.seed for r in on_ray.results}) == 3


def test_a_pool_runs_its_tasks_at_once_one_store_each(cluster, tmp_path: Path) -> None:
    c, _, _ = cluster
    out = tmp_path / "pool"
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "collect", "--task", "builtin_drawer",
        "--episodes", "1", "-o", str(out), "--ray-address", c.address,
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "2 tasks at once on Ray" in run.stdout
    for task in ("builtin_open_drawer", "builtin_close_drawer"):
        store = out / f"{task}.zarr"
        assert validate_store(store).ok
        assert open_store(store).num_episodes == 1
        assert open_store(store).episode_meta(0)["task"] == task
        assert f"{store}: 1/1 episodes" in run.stdout
    # One display: a line per task, and the actors per node on it.
    assert "builtin_open_drawer" in run.stderr and "builtin_close_drawer" in run.stderr
    assert "actors=" in run.stderr


def test_node_removed_mid_run_loses_and_duplicates_nothing(
    cluster, spec, local_store: Path, tmp_path: Path
) -> None:
    """Runs last of the cluster tests: it takes a node away (and adds a fresh one back)."""
    from geohat_data.sim.collector import collect

    c, nodes, opts = cluster
    out = tmp_path / "fault.zarr"
    box: dict[str, object] = {}

    def run() -> None:
        try:
            # Six episodes on two actors: after the first commit both still have seeds to run,
            # so the removed node takes an episode in flight with it.
            box["report"] = collect(spec, out, episodes=6, progress=False, ray=opts)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test thread
            box["error"] = exc

    thread = threading.Thread(target=run)
    thread.start()
    deadline = time.time() + 600
    while time.time() < deadline and thread.is_alive():
        if (out / "zarr.json").exists() and open_store(out).num_episodes >= 1:
            break
        time.sleep(0.2)
    c.remove_node(nodes[1])
    thread.join(timeout=900)
    c.add_node(num_cpus=1)
    assert "error" not in box, box.get("error")
    report = box["report"]
    assert any("died" in w for w in report.warnings), report.warnings
    assert validate_store(out).ok
    metas = open_store(out).all_episode_meta()
    seeds = [int(m["seed"]) for m in metas]
    assert sorted(seeds) == [0, 1, 2, 3, 4, 5]  # every episode, exactly once
    _assert_same_episodes(out, local_store)
