"""ROS bags -> dataset, end to end, on real bags written with rosbags' writers.

The folder holds one recording per format: ROS1 (lz4 chunks), ROS1 split into two parts,
ROS2 sqlite3 (per-message zstd) and ROS2 mcap (zstd chunks), with 30 Hz cameras with jitter,
dropped frames, a capture-phase offset and (mcap) a foreign wrist clock; 150 Hz joint states in a
shuffled name order; leader commands as JointState or Float64MultiArray; a Float64 gripper
topic; bursty Twists; odometry. The episodes are checked against what the helper wrote: which
frame each grid step took, PointMaps on the synthetic plane, intrinsics, state and actions by the
documented as-of / held rules.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geohat_data.sources.bags import (
    convert_bags,
)
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store
from tests.helpers.bags import (
    PLANE_TILT,
    BagTruth,
    plane_z0,
    write_bag,
)

NS = 1_000_000_000
MS = 1_000_000
PERIOD = 100 * MS
HALF_FRAME = NS // 60


def _write_folder(root: Path) -> dict[str, BagTruth]:
    root.mkdir(parents=True, exist_ok=True)
    truths = {
        "pick_ros1": write_bag(
            root / "pick_ros1.bag",
            fmt="ros1",
            compression="lz4",
            duration_s=2.5,
            zero_stamps={"joints": (30, 31, 32)},
            backwards_stamps={"joints": (100, 101)},
        ),
        "split": write_bag(
            root / "split.bag",
            fmt="ros1",
            split_parts=2,
            duration_s=2.5,
            start_s=1_700_000_100.0,
            seed=3,
        ),
        "pick_sqlite": write_bag(
            root / "pick_sqlite",
            fmt="sqlite3",
            compression="message",
            duration_s=2.5,
            start_s=1_700_000_200.0,
            seed=1,
            color_encoding="bgr8",
            row_padding=8,
            depth_encoding="32FC1",
            depth_bigendian=True,
            command_type="Float64MultiArray",
        ),
        "pick_mcap": write_bag(
            root / "pick_mcap",
            fmt="mcap",
            compression="storage",
            duration_s=2.5,
            start_s=1_700_000_300.0,
            seed=2,
            color_encoding="jpeg",
            depth_encoding="compressedDepth",
            wrist_clock_offset_s=2.5,
        ),
    }
    return truths


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("real_bags") / "real_bags"
    truths = _write_folder(root)
    out = root.parent / "real.zarr"
    report = convert_bags(root, out, workers=1, progress=False)
    return {"root": root, "truths": truths, "out": out, "report": report}


def _episodes_by_recording(out: Path) -> dict[str, tuple[int, dict[str, Any]]]:
    store = open_store(out)
    # split parts are one recording named after rosbag's <prefix>_<timestamp>
    return {
        m["recording"].split("_2023")[0]: (i, m) for i, m in enumerate(store.all_episode_meta())
    }


def _read_episode(out: Path, index: int) -> dict[str, np.ndarray]:
    store = open_store(out)
    a, b = (
        int(store.episode_starts[index]),
        int(store.episode_starts[index] + store.episode_lengths[index]),
    )
    return {key: np.asarray(arr[a:b]) for key, arr in store.arrays.items()}


# ----------------------------------------------------------------------- expected by the rules
def _asof(times: np.ndarray, t: int, max_age: int) -> int:
    ok = np.flatnonzero((times <= t) & (t - times <= max_age))
    return int(ok[np.argmax(times[ok])]) if ok.size else -1


def _times(truth: BagTruth, role: str, headered: bool) -> np.ndarray:
    """Times the rules give a stream: usable header stamps, else bag time."""
    stamps, bags = truth.stamps_ns[role], truth.bag_ns[role]
    if not headered:
        return bags
    ok = stamps > 0
    lat = np.percentile((bags - stamps)[ok][:200], 5)
    bad = ~ok | (np.abs(bags - stamps - lat) > NS)
    return np.where(bad, bags - int(lat), stamps)


# ---------------------------------------------------------------------------------- the folder
def test_folder_gives_a_valid_dataset_that_loads_with_9_dim_actions(bags: dict[str, Any]) -> None:
    from geohat_data.dataset import GeoHATDataset

    report = bags["report"]
    assert report.recordings == 4 and report.converted == 4 and report.failed == 0
    assert report.episodes == 4 and report.store_created
    result = validate_store(bags["out"])
    assert result.ok, result.errors
    ds = GeoHATDataset(bags["out"], split="all", horizon=16, progress=False)
    sample = ds[0]
    assert tuple(sample["action_arm"].shape) == (16, 7) and tuple(sample["action_base"].shape) == (
        16,
        2,
    )
    assert tuple(sample["state"].shape) == (15,)
    assert set(sample["rgb"]) == {"head", "wrist"} and tuple(sample["rgb"]["head"].shape) == (
        3,
        126,
        126,
    )
    assert ds.embodiment.name == "airbot_woosh" and ds.embodiment.action_dim == 9
    store = open_store(bags["out"])
    assert store.attrs["control_hz"] == 10 and store.attrs["source"] == "ros_bag"
    assert store.attrs["task"] == "real_bags"  # the folder's name
    # the sync report of every episode is in its metadata, and summarized on screen
    for m in store.all_episode_meta():
        sync = m["sync"]
        assert sync["kept_steps"] + sum(sync["dropped_steps"].values()) == sync["grid_steps"]
        assert m["length"] == sync["segment_steps"] == len(m["step_time_ns"])
    assert "4 of 4 recordings converted" in report.summary()
    assert "head-wrist skew" in report.summary()


@pytest.mark.parametrize("name", ["pick_ros1", "split", "pick_sqlite", "pick_mcap"])
def test_each_grid_step_takes_the_right_frames_and_geometry(
    bags: dict[str, Any], name: str
) -> None:
    truth: BagTruth = bags["truths"][name]
    index, meta = _episodes_by_recording(bags["out"])[name]
    data = _read_episode(bags["out"], index)
    grid = np.asarray(meta["step_time_ns"], dtype=np.int64)
    assert np.all(grid % PERIOD == 0) and np.all(np.diff(grid) >= PERIOD)
    for cam in ("head", "wrist"):
        rgb = data[f"{cam}/rgb"]
        # green = camera id and blue = a left-to-right ramp: right camera, channel order kept
        assert np.all(np.abs(rgb[..., 1].astype(int) - (20 + 100 * (cam == "wrist"))) <= 2)
        assert rgb[:, 64, 10, 2].mean() + 100 < rgb[:, 64, 117, 2].mean()
        red = np.rint(np.median(rgb[..., 0].reshape(len(grid), -1), axis=1)).astype(int)
        idx = truth.frame_index[cam]
        stamps = truth.stamps_ns[f"{cam}_color"]
        true_t = truth.true_ns[cam]
        for step, t in enumerate(grid):
            pos = np.flatnonzero(idx % 256 == red[step])
            assert pos.size == 1, (cam, step)
            p = int(pos[0])
            # on the recorder clock the chosen frame is within half a frame of the grid time
            slack = 3 * MS if not (cam == "wrist" and truth.spec.wrist_clock_offset_s) else 12 * MS
            assert abs(int(true_t[p]) - int(t)) <= HALF_FRAME + slack, (cam, step)
            if cam == "head" or not truth.spec.wrist_clock_offset_s:
                d = np.abs(stamps - t)
                best = int(np.argmin(d))
                if d[best] < HALF_FRAME - MS:  # unambiguous: exactly the nearest stamp
                    assert p == best, (cam, step)
        # intrinsics: centre crop 480x480 at x=80, scaled by 128/480
        k = data[f"{cam}/intrinsic_cv"][0]
        s = 128 / 480
        assert np.allclose(
            k,
            [
                [truth.spec.fx * s, 0, (truth.spec.cx - 80) * s],
                [0, truth.spec.fy * s, truth.spec.cy * s],
                [0, 0, 1],
            ],
            atol=1e-4,
        )
        # PointMap: points on the plane a*Y + Z = z0 at the chosen frame's capture time
        pm, valid = data[f"{cam}/pointmap"], data[f"{cam}/pointmap_valid"]
        assert np.all(pm[~valid] == 0)
        for step in range(len(grid)):
            p = int(np.flatnonzero(idx % 256 == red[step])[0])
            pts = pm[step][valid[step]] / 0.2
            assert pts[:, 2].max() <= 3.0 + 1e-3 and pts[:, 2].min() > 0
            z0 = plane_z0(cam, (int(true_t[p]) - truth.start_ns) / NS)
            resid = PLANE_TILT * pts[:, 1] + pts[:, 2] - z0
            # error budget: 1 mm depth steps and int16 storage, half a source pixel of
            # sampling; the plane moves up to 16 mm between two frames
            assert np.abs(np.median(resid)) < 2.5e-3, (cam, step, np.median(resid))
            assert np.percentile(np.abs(resid), 99) < 6e-3
        # the hole is invalid; the head camera's plane passes 3 m at the top of the image
        assert valid.mean() > 0.5 and not valid[:, 78, 64].any()  # hole: rows 0.55-0.65
        if cam == "head":
            assert valid[:, 0].mean() < 0.5 and valid[:, -1].all()


@pytest.mark.parametrize("name", ["pick_ros1", "pick_sqlite", "pick_mcap"])
def test_state_and_actions_follow_the_as_of_and_hold_rules(bags: dict[str, Any], name: str) -> None:
    truth: BagTruth = bags["truths"][name]
    index, meta = _episodes_by_recording(bags["out"])[name]
    data = _read_episode(bags["out"], index)
    grid = np.asarray(meta["step_time_ns"], dtype=np.int64)
    state, action = data["state"], data["action"]
    js_t = _times(truth, "joints", True)
    cmd_headered = truth.spec.command_type == "JointState"
    cmd_t = _times(truth, "arm_command", cmd_headered)
    odom_t = _times(truth, "odom", True)
    for step, t in enumerate(grid):
        i = _asof(js_t, int(t), 50 * MS)
        assert i >= 0
        assert np.allclose(state[step, :6], truth.values["joints"][i], atol=1e-6)
        j = _asof(truth.bag_ns["gripper"], int(t), 200 * MS)
        assert np.isclose(state[step, 6], truth.values["gripper"][j, 0], atol=1e-6)
        o = _asof(odom_t, int(t), 200 * MS)
        assert np.allclose(state[step, 13:], truth.values["odom"][o], atol=1e-6)
        c = _asof(cmd_t, int(t), 200 * MS)
        assert np.allclose(action[step, :6], truth.values["arm_command"][c], atol=1e-6)
        g = _asof(truth.bag_ns["gripper_command"], int(t), 200 * MS)
        assert np.isclose(action[step, 6], truth.values["gripper_command"][g, 0], atol=1e-6)
        b = _asof(truth.bag_ns["cmd_vel"], int(t), 500 * MS)
        want = (
            np.clip(truth.values["cmd_vel"][b], [-0.2, -0.3], [0.2, 0.3]) if b >= 0 else np.zeros(2)
        )
        assert np.allclose(action[step, 7:], want, atol=1e-6), (step, action[step, 7:], want)
    # joint velocities were recorded (not differentiated)
    assert meta["sync"]["joint_velocity"] == "recorded"
    # the base command is bursty: some steps hold it, some have timed out to zero, and the
    # 0.35 m/s burst was clipped to the 0.2 m/s limit
    base = action[:, 7]
    assert np.any(base == 0) and np.any(np.isclose(base, 0.2)) and np.any(np.isclose(base, 0.15))
    assert meta["sync"]["actions"]["base"]["clipped_values"] > 0
    # the leader is 0.1 s (one grid step) ahead of the follower
    next_step = np.diff(grid) == PERIOD
    assert np.abs(action[:-1, :6] - state[1:, :6])[next_step].max() < 0.02


def test_sync_report_counts_drops_clocks_and_stamp_fallbacks(bags: dict[str, Any]) -> None:
    eps = _episodes_by_recording(bags["out"])
    sync = eps["pick_ros1"][1]["sync"]
    assert sync["streams"]["head.color"]["dropped_frames"] == 2
    assert sync["streams"]["wrist.color"]["dropped_frames"] == 1
    # head frames 10 and 11 (about 0.35 s) are missing: the grid step there is dropped
    assert sync["dropped_steps"] == {"no head.color frame within tolerance": 1}
    js = sync["streams"]["arm.state"]["time_sources"]
    assert js["zero_stamp"] == 3 and js["jump"] == 2  # 3 s backwards: bag time
    assert sync["camera_skew_ms"]["max_abs"] <= 33.4
    # image streams decode only the frames the grid needs (~1 in 3 at 30 FPS -> 10 Hz)
    head = sync["streams"]["head.color"]
    assert head["decoded"] <= head["messages"] // 2
    mcap = eps["pick_mcap"][1]["sync"]
    wrist = mcap["streams"]["wrist.color"]["clock"]
    assert wrist["foreign_clock"] and abs(wrist["correction_s"] + 2.5) < 0.01
    assert not mcap["streams"]["head.color"]["clock"]["foreign_clock"]
    assert mcap["camera_skew_ms"]["max_abs"] < 40
    sql = eps["pick_sqlite"][1]["sync"]
    assert sql["streams"]["arm.command"]["clock"]["time_source"] == "bag"  # Float64MultiArray


def test_rerun_converts_nothing_and_a_renamed_copy_is_recognized(
    bags: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "copy.zarr"
    shutil.copytree(bags["out"], out)
    again = convert_bags(bags["root"], out, workers=1, progress=False)
    assert again.converted == 0 and again.skipped_existing == 4 and again.episodes == 0
    # a renamed recording has the same content: skipped
    other = tmp_path / "renamed"
    other.mkdir()
    shutil.copy(bags["truths"]["pick_ros1"].path, other / "something_else.bag")
    renamed = convert_bags(other, out, workers=1, progress=False)  # task: the dataset's
    assert renamed.skipped_existing == 1 and renamed.converted == 0
    assert open_store(out).num_episodes == 4


def test_parallel_conversion_writes_the_same_dataset(bags: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "parallel.zarr"
    report = convert_bags(bags["root"], out, workers=2, progress=False)
    assert report.converted == 4 and report.failed == 0
    a, b = open_store(bags["out"]), open_store(out)
    assert a.num_steps == b.num_steps and a.num_episodes == b.num_episodes
    for key in ("state", "action", "head/rgb", "wrist/pointmap", "wrist/pointmap_valid"):
        assert np.array_equal(np.asarray(a.arrays[key][:]), np.asarray(b.arrays[key][:])), key
    assert [m["recording"] for m in a.all_episode_meta()] == [
        m["recording"] for m in b.all_episode_meta()
    ]


def test_worker_plan_follows_the_usable_cpus(monkeypatch: pytest.MonkeyPatch) -> None:
    """The default pool: from MIN_POOL_RECORDINGS recordings on, a worker per CPU this process
    may run on (its affinity, not the machine's core count) but the writer's; --workers N
    asks for N, 1 for this process alone."""
    from geohat_data.sim import runtime
    from geohat_data.sources.bags import convert as bag_convert
    from geohat_data.sources.bags.convert import MIN_POOL_RECORDINGS, plan_workers

    many = MIN_POOL_RECORDINGS + 5
    monkeypatch.setattr(runtime.os, "cpu_count", lambda: 64)
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: {2, 5}, raising=False)
    assert runtime.usable_cpus() == 2
    assert plan_workers(many) == 1
    assert plan_workers(MIN_POOL_RECORDINGS) == 1
    assert plan_workers(MIN_POOL_RECORDINGS - 1) == 0
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: {3}, raising=False)
    assert plan_workers(many) == 0  # one usable CPU: one process
    monkeypatch.setattr(bag_convert, "usable_cpus", lambda: 8)
    assert plan_workers(many) == 7 and plan_workers(MIN_POOL_RECORDINGS) == min(
        7, MIN_POOL_RECORDINGS
    )
    assert plan_workers(many, workers=1) == 0
    assert plan_workers(many, workers=3) == 3 and plan_workers(2, workers=3) == 2
    assert plan_workers(1, workers=4) == 0


def test_the_policy_trains_and_predicts_on_the_real_robot_dataset(bags: dict[str, Any]) -> None:
    # "the model works on it unchanged": the tiny CPU config, one loss and one prediction.
    import torch

    from geohat_data.dataset import GeoHATDataset
    from geohat_data.policy.geohat import GeoHATPolicy
    from geohat_data.training.config import load_train_config

    ds = GeoHATDataset(bags["out"], split="all", horizon=16, rgb_dtype="float32", progress=False)
    policy = GeoHATPolicy(
        load_train_config("geohat_cpu_tiny")["model"],
        state_dim=ds.embodiment.state_dim,
        arm_dim=len(ds.arm_dims),
        base_dim=len(ds.base_dims),
        camera_names=ds.cameras,
        horizon=16,
    )
    batch = ds.get_batch(np.arange(4))
    loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss["loss"]) and loss["loss_base"] > 0
    loss["loss"].backward()
    with torch.no_grad():
        pred = policy.predict_action(batch)
    assert tuple(pred["action_arm"].shape) == (4, 16, 7)
    assert tuple(pred["action_base"].shape) == (4, 16, 2)
