"""ManiSkill RecordEpisode / MS-HAB h5 -> Episodes, on files RecordEpisode itself wrote.

Every h5 here comes from `record_demo_episodes` (ManiSkill's own wrapper, Fetch in
PickCube-v1). Where a test needs what a random-walk recording cannot give (a success, actions
outside [-1, 1], MS-HAB's key names, a missing key) it edits a *copy* of that recording, and says
so: the converter's logic is then tested on real layout and real data.
"""

from __future__ import annotations

import json
import shutil
import tracemalloc
from collections import deque
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from geohat_data.config import ConfigError
from geohat_data.embodiment import Embodiment
from geohat_data.geometry import pointmap_from_depth
from geohat_data.robots import fetch
from geohat_data.sources.maniskill_h5 import (
    H5ConvertError,
    convert_h5,
    iter_h5_episodes,
    load_options,
    recording_digest,
)
from tests.conftest import MANISKILL_STEPS_PER_EPISODE

pytestmark = [pytest.mark.render, pytest.mark.slow]

N_VIRTUAL = fetch.NUM_VIRTUAL_JOINTS


def _copy(src: Path, dst_dir: Path, stem: str = "copy") -> Path:
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / f"{stem}.h5"
    shutil.copyfile(src, dst)
    shutil.copyfile(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def _traj_keys(h5: Path) -> list[str]:
    with h5py.File(h5, "r") as f:
        return sorted(f, key=lambda k: int(k.split("_")[1]))


def _same_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Align the sign of wxyz quaternions b to a (q and -q are one rotation)."""
    sign = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return b * sign


def test_recording_layout_is_what_the_converter_expects(maniskill_recording: Path) -> None:
    with h5py.File(maniskill_recording, "r") as f:
        assert len(f) == len(MANISKILL_STEPS_PER_EPISODE)
        g = f["traj_0"]
        t = g["actions"].shape[0]
        assert t == MANISKILL_STEPS_PER_EPISODE[0]
        assert g["obs/agent/qpos"].shape == (t + 1, 15)
        assert g["obs/extra/tcp_pose"].shape == (t + 1, 7)
        assert g["obs/sensor_data/fetch_head/depth"].shape == (t + 1, 128, 128, 1)
        assert g["obs/sensor_data/fetch_head/depth"].dtype == np.int16
        assert g["obs/sensor_param/fetch_hand/intrinsic_cv"].shape == (t + 1, 3, 3)
        assert g["env_states/articulations/fetch"].shape == (t + 1, 13 + 2 * 15)
        assert g["success"].shape == (t,)
    sidecar = json.loads(maniskill_recording.with_suffix(".json").read_text())
    assert sidecar["env_info"]["env_id"] == "PickCube-v1"
    assert [e["elapsed_steps"] for e in sidecar["episodes"]] == list(MANISKILL_STEPS_PER_EPISODE)


def test_state_is_joints_without_virtual_base_plus_base_frame_tcp(
    maniskill_recording_live: dict[str, Any],
) -> None:
    h5 = maniskill_recording_live["h5"]
    # The joint order the converter hard-codes is the live robot's.
    assert maniskill_recording_live["joint_names"] == list(fetch.JOINT_NAMES)
    stream = iter_h5_episodes(h5, keep_failed=True)
    assert stream.state_names == Embodiment.load("fetch_mshab").state_names
    episodes = list(stream)
    assert [e.length for e in episodes] == list(MANISKILL_STEPS_PER_EPISODE)
    with h5py.File(h5, "r") as f:
        for i, ep in enumerate(episodes):
            g = f[ep.meta["trajectory"]]
            t = ep.length
            np.testing.assert_array_equal(ep.state[:, :12], g["obs/agent/qpos"][:t, N_VIRTUAL:])
            np.testing.assert_array_equal(ep.state[:, 12:24], g["obs/agent/qvel"][:t, N_VIRTUAL:])
            # The recording stores the TCP in the world frame; the live env's base-frame
            # gripper_link pose at each observation row is the reference.
            live = maniskill_recording_live["tcp_wrt_base"][i][:t]
            np.testing.assert_allclose(ep.state[:, 24:27], live[:, :3], atol=2e-5)
            np.testing.assert_allclose(
                ep.state[:, 27:31], _same_rotation(ep.state[:, 27:31], live[:, 3:]), atol=2e-5
            )
            assert ep.meta["tcp_source"].startswith("obs/extra/tcp_pose (world)")
    # The base moved, so a wrong base frame could not pass by accident.
    with h5py.File(h5, "r") as f:
        base_xy = f["traj_0/obs/agent/qpos"][:, :2]
    assert np.abs(base_xy[-1] - base_xy[0]).max() > 0.01


def test_camera_poses_in_the_base_frame(maniskill_recording_live: dict[str, Any]) -> None:
    """Each camera's per-step pose (from the recorded extrinsic_cv and the base pose of the env
    states) equals the live env's camera-to-base transform taken from its OpenGL model matrix."""
    stream = iter_h5_episodes(maniskill_recording_live["h5"], keep_failed=True)
    assert stream.camera_poses
    episodes = list(stream)
    live = maniskill_recording_live["cam_pose_wrt_base"]
    for i, ep in enumerate(episodes):
        for uid, name in fetch.CAMERAS.items():
            pose = ep.cameras[name].cam_pose_wrt_base
            assert pose is not None and pose.shape == (ep.length, 4, 4)
            np.testing.assert_allclose(pose, live[uid][i][: ep.length], atol=2e-5)
    # The head pans and tilts with the random actions: a constant pose could not pass.
    head = episodes[0].cameras["head"].cam_pose_wrt_base
    assert np.abs(head[-1, :3, :3] - head[0, :3, :3]).max() > 1e-3


def test_actions_are_the_recorded_actions(maniskill_recording: Path) -> None:
    episodes = list(iter_h5_episodes(maniskill_recording, keep_failed=True))
    with h5py.File(maniskill_recording, "r") as f:
        for ep in episodes:
            recorded = f[ep.meta["trajectory"]]["actions"][:]
            assert np.abs(recorded).max() <= 1.0  # the demo's scale 0.3 never needs clipping
            np.testing.assert_array_equal(ep.action, recorded)
            assert ep.meta["actions_clipped"] == 0


def test_actions_outside_bounds_are_clipped_and_counted(
    maniskill_recording: Path, tmp_path: Path
) -> None:
    # Copy with actions scaled x4, as a PPO expert's raw means leave [-1, 1].
    h5 = _copy(maniskill_recording, tmp_path)
    with h5py.File(h5, "r+") as f:
        for key in f:
            f[key]["actions"][...] = f[key]["actions"][:] * 4.0
    stream = iter_h5_episodes(h5, keep_failed=True)
    episodes = list(stream)
    total = 0
    with h5py.File(h5, "r") as f:
        for ep in episodes:
            recorded = f[ep.meta["trajectory"]]["actions"][:]
            np.testing.assert_array_equal(ep.action, np.clip(recorded, -1.0, 1.0))
            n_out = int(np.count_nonzero(np.abs(recorded) > 1.0))
            assert n_out > 0
            assert ep.meta["actions_clipped"] == n_out
            total += n_out
    assert stream.report.actions_clipped == total
    unclipped = list(iter_h5_episodes(h5, keep_failed=True, clip_actions=False))
    assert np.abs(unclipped[0].action).max() > 1.0


def test_zero_head_actions(maniskill_recording: Path) -> None:
    ep = next(iter_h5_episodes(maniskill_recording, keep_failed=True, zero_head_actions=True))
    with h5py.File(maniskill_recording, "r") as f:
        recorded = f["traj_0/actions"][:]
    assert np.all(ep.action[:, [8, 9]] == 0)
    keep = [d for d in range(13) if d not in (8, 9)]
    np.testing.assert_array_equal(ep.action[:, keep], recorded[:, keep])
    assert ep.meta["head_actions_zeroed"] == [8, 9]
    assert (
        next(iter_h5_episodes(maniskill_recording, keep_failed=True)).meta["head_actions_zeroed"]
        == []
    )


def test_pointmaps_use_recorded_depth_and_per_step_intrinsics(maniskill_recording: Path) -> None:
    episodes = list(iter_h5_episodes(maniskill_recording, keep_failed=True))
    with h5py.File(maniskill_recording, "r") as f:
        for ep in episodes:
            g = f[ep.meta["trajectory"]]
            t = ep.length
            assert set(ep.cameras) == {"head", "wrist"}
            for cam_uid, name in (("fetch_head", "head"), ("fetch_hand", "wrist")):
                frames = ep.cameras[name]
                depth = g[f"obs/sensor_data/{cam_uid}/depth"][:t]
                k = g[f"obs/sensor_param/{cam_uid}/intrinsic_cv"][:t]
                pointmap, valid = pointmap_from_depth(depth, k)
                np.testing.assert_array_equal(frames.pointmap, pointmap)
                np.testing.assert_array_equal(frames.pointmap_valid, valid)
                np.testing.assert_array_equal(frames.rgb, g[f"obs/sensor_data/{cam_uid}/rgb"][:t])
                np.testing.assert_array_equal(frames.intrinsic_cv, k)
                assert frames.rgb.dtype == np.uint8
                assert valid.mean() > 0.1  # the cameras see something within 3 m
                # Fetch's cameras: fov 2 rad at 128 px.
                np.testing.assert_allclose(k[0, 0, 0], 64 / np.tan(1.0), rtol=1e-4)


def test_truncation_at_first_success(maniskill_recording: Path, tmp_path: Path) -> None:
    # Random actions never solve PickCube, so success comes from editing a copy: traj_0 succeeds
    # from step 5 on, traj_1 only at step 3 (the flag turns off again, as MS-HAB's re-evaluated
    # success can), traj_2 never. This tests the cut logic on a real file, deterministically.
    h5 = _copy(maniskill_recording, tmp_path)
    with h5py.File(h5, "r+") as f:
        f["traj_0/success"][5:] = True
        f["traj_1/success"][3] = True
    full = {
        e.meta["trajectory"]: e
        for e in iter_h5_episodes(h5, keep_failed=True, truncate_at_success=False)
    }
    stream = iter_h5_episodes(h5)
    episodes = {e.meta["trajectory"]: e for e in stream}
    assert sorted(episodes) == ["traj_0", "traj_1"]
    with h5py.File(h5, "r") as f:
        for key, k in (("traj_0", 5), ("traj_1", 3)):
            ep = episodes[key]
            assert ep.length == k + 1
            np.testing.assert_array_equal(ep.action, f[key]["actions"][: k + 1])
            np.testing.assert_array_equal(ep.state, full[key].state[: k + 1])
            np.testing.assert_array_equal(
                ep.cameras["head"].rgb, full[key].cameras["head"].rgb[: k + 1]
            )
            assert ep.meta["success_step"] == k
            assert ep.meta["truncated_at_success"] is True
            assert ep.meta["original_length"] == f[key]["actions"].shape[0]
    report = stream.report
    assert (report.converted, report.skipped_failed, report.skipped_bad) == (2, 1, 0)
    assert report.skipped == [
        {"trajectory": "traj_2", "kind": "failed", "reason": "never successful"}
    ]
    assert report.steps == 6 + 4
    # Without the cut the successful episodes keep all steps and still record where success was.
    uncut = list(iter_h5_episodes(h5, truncate_at_success=False))
    assert [e.length for e in uncut] == list(MANISKILL_STEPS_PER_EPISODE[:2])
    assert [e.meta["success_step"] for e in uncut] == [5, 3]
    assert not any(e.meta["truncated_at_success"] for e in uncut)


def test_failed_episodes_skipped_and_counted_unless_kept(maniskill_recording: Path) -> None:
    stream = iter_h5_episodes(maniskill_recording)
    assert list(stream) == []
    assert stream.report.skipped_failed == len(MANISKILL_STEPS_PER_EPISODE)
    assert stream.report.converted == 0
    assert "3 never successful" in stream.report.summary()
    kept = iter_h5_episodes(maniskill_recording, keep_failed=True)
    episodes = list(kept)
    assert [e.length for e in episodes] == list(MANISKILL_STEPS_PER_EPISODE)
    assert all(
        e.meta["success_step"] is None and not e.meta["truncated_at_success"] for e in episodes
    )
    assert kept.report.converted == 3 and kept.report.skipped_failed == 0


def test_episode_meta(maniskill_recording: Path) -> None:
    ep = list(iter_h5_episodes(maniskill_recording, keep_failed=True))[1]
    meta = ep.meta
    assert meta["source"] == "maniskill_h5"
    assert meta["task"] == "PickCube-v1"  # the env_id unless a task is given
    assert meta["source_file"] == str(maniskill_recording.resolve())
    assert meta["source_digest"] == recording_digest(maniskill_recording)
    assert meta["trajectory"] == "traj_1" and meta["episode_id"] == 1
    assert meta["episode_seed"] == 1 and meta["reset_kwargs"]["seed"] == 1
    assert meta["control_mode"] == "pd_joint_delta_pos"
    assert meta["env_id"] == "PickCube-v1"
    assert meta["source_type"] == "random"
    assert meta["original_length"] == MANISKILL_STEPS_PER_EPISODE[1]
    assert meta["options"] == {**load_options().to_dict(), "keep_failed": True}
    json.dumps(meta)  # the writer stores it as JSON


def test_privileged_extras_appended_with_names(maniskill_recording: Path) -> None:
    stream = iter_h5_episodes(
        maniskill_recording, keep_failed=True, privileged_extras=["is_grasped", "goal_pos"]
    )
    assert stream.state_names[31:] == ["is_grasped_0", "goal_pos_0", "goal_pos_1", "goal_pos_2"]
    emb = stream.dataset_embodiment()
    assert emb.state_dim == 35 and emb.action_dim == 13
    ep = next(stream)
    with h5py.File(maniskill_recording, "r") as f:
        t = ep.length
        np.testing.assert_array_equal(
            ep.state[:, 31], f["traj_0/obs/extra/is_grasped"][:t].astype(np.float32)
        )
        np.testing.assert_array_equal(ep.state[:, 32:35], f["traj_0/obs/extra/goal_pos"][:t])
    with pytest.raises(
        H5ConvertError, match=r"demo\.h5.*traj_0/obs/extra/obj_pose_wrt_base.*not recorded"
    ):
        iter_h5_episodes(maniskill_recording, privileged_extras=["obj_pose_wrt_base"])


def test_ms_hab_layout_gives_the_same_episode(
    maniskill_recording_live: dict[str, Any], tmp_path: Path
) -> None:
    # A copy rewritten into MS-HAB's key layout: qpos/qvel without the virtual base joints,
    # extra/tcp_pose_wrt_base (the live env's values), no world tcp_pose and no env_states.
    src = maniskill_recording_live["h5"]
    h5 = _copy(src, tmp_path)
    with h5py.File(h5, "r+") as f:
        for i, key in enumerate(_traj_keys(h5)):
            g = f[key]
            for name in ("qpos", "qvel"):
                q = g[f"obs/agent/{name}"][:, N_VIRTUAL:]
                del g[f"obs/agent/{name}"]
                g[f"obs/agent/{name}"] = q
            g["obs/extra/tcp_pose_wrt_base"] = maniskill_recording_live["tcp_wrt_base"][i].astype(
                np.float32
            )
            del g["obs/extra/tcp_pose"]
            del g["env_states"]
    original = list(iter_h5_episodes(src, keep_failed=True))
    mshab = list(iter_h5_episodes(h5, keep_failed=True))
    for a, b in zip(original, mshab, strict=True):
        np.testing.assert_array_equal(a.state[:, :24], b.state[:, :24])
        np.testing.assert_allclose(a.state[:, 24:27], b.state[:, 24:27], atol=2e-5)
        np.testing.assert_allclose(
            a.state[:, 27:], _same_rotation(a.state[:, 27:], b.state[:, 27:]), atol=2e-5
        )
        np.testing.assert_array_equal(a.action, b.action)
        assert b.meta["tcp_source"] == "obs/extra/tcp_pose_wrt_base"


def test_camera_errors_name_file_trajectory_and_key(
    maniskill_recording: Path, tmp_path: Path
) -> None:
    with pytest.raises(
        H5ConvertError, match=r"demo\.h5: traj_0/obs/sensor_data/fetch_wrist/rgb missing"
    ) as err:
        next(
            iter_h5_episodes(
                maniskill_recording,
                keep_failed=True,
                cameras={"fetch_head": "head", "fetch_wrist": "wrist"},
            )
        )
    assert "fetch_hand" in str(err.value)  # lists the recorded cameras
    h5 = _copy(maniskill_recording, tmp_path)
    with h5py.File(h5, "r+") as f:
        del f["traj_1/obs/sensor_data/fetch_hand/depth"]
    stream = iter_h5_episodes(h5, keep_failed=True)
    assert next(stream).meta["trajectory"] == "traj_0"
    with pytest.raises(
        H5ConvertError, match=r"copy\.h5: traj_1/obs/sensor_data/fetch_hand/depth missing"
    ):
        next(stream)
    with pytest.raises(
        H5ConvertError, match=r"demo\.h5: camera 'fetch_head' \(head\) records rgb 128x128.*64x64"
    ):
        next(iter_h5_episodes(maniskill_recording, keep_failed=True, image_size=[64, 64]))
    with pytest.raises(ConfigError, match="cameras"):
        load_options(cameras={"fetch_head": "hand"})


def test_file_errors(maniskill_recording: Path, tmp_path: Path) -> None:
    lonely = tmp_path / "lonely" / "rec.h5"
    lonely.parent.mkdir()
    shutil.copyfile(maniskill_recording, lonely)
    with pytest.raises(H5ConvertError, match=r"rec\.h5: no json sidecar rec\.json"):
        iter_h5_episodes(lonely)
    not_h5 = tmp_path / "notes.h5"
    not_h5.write_text("hello")
    with pytest.raises(H5ConvertError, match=r"notes\.h5: not an HDF5 file"):
        iter_h5_episodes(not_h5)
    empty = _copy(maniskill_recording, tmp_path / "empty")
    with h5py.File(empty, "r+") as f:
        for key in list(f):
            del f[key]
    with pytest.raises(H5ConvertError, match=r"copy\.h5: no traj_<i> groups"):
        iter_h5_episodes(empty)
    with pytest.raises(H5ConvertError, match="no such file"):
        iter_h5_episodes(tmp_path / "absent.h5")


def test_options_defaults_and_typos() -> None:
    opts = load_options()
    assert opts.cameras == {"fetch_head": "head", "fetch_hand": "wrist"}
    assert opts.truncate_at_success and opts.clip_actions and not opts.keep_failed
    assert opts.privileged_extras == () and not opts.zero_head_actions
    assert opts.embodiment == "fetch_mshab" and opts.image_size == (128, 128)
    assert load_options(keep_failed=None) == opts  # None means "flag not given"
    with pytest.raises(ConfigError, match="truncate_at_sucess"):
        load_options(truncate_at_sucess=False)
    with pytest.raises(ConfigError, match="keep_failed"):
        load_options(keep_failed="yes")
    with pytest.raises(ConfigError, match="two recorded cameras"):
        load_options(cameras={"fetch_head": "head", "fetch_hand": "head"})


def _bigger_copy(src: Path, dst_dir: Path, times: int) -> Path:
    """A copy holding every trajectory `times` times (new ids, json entries to match)."""
    h5 = _copy(src, dst_dir, stem=f"x{times}")
    sidecar = json.loads(h5.with_suffix(".json").read_text())
    originals = list(sidecar["episodes"])
    with h5py.File(h5, "r+") as f:
        for rep in range(1, times):
            for ep in originals:
                new_id = rep * len(originals) + ep["episode_id"]
                f.copy(f[f"traj_{ep['episode_id']}"], f"traj_{new_id}")
                sidecar["episodes"].append({**ep, "episode_id": new_id})
    h5.with_suffix(".json").write_text(json.dumps(sidecar))
    return h5


def test_streaming_reads_one_trajectory_at_a_time(
    maniskill_recording: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # What this proves: (1) opening a stream reads no array data; (2) each next() reads only
    # the datasets of one trajectory, only its first rows, and never the unmapped camera, the
    # rewards or the other actors' states; (3) the numpy memory the stream allocates does not
    # grow with the number of trajectories in the file (tracemalloc sees numpy buffers, not
    # HDF5's own C-level chunk cache, which h5py bounds per dataset).
    reads: list[tuple[str, Any]] = []
    original_getitem = h5py.Dataset.__getitem__

    def spy(self: h5py.Dataset, args: Any, *rest: Any, **kw: Any) -> Any:
        reads.append((self.name, args))
        return original_getitem(self, args, *rest, **kw)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy)
    stream = iter_h5_episodes(maniskill_recording, keep_failed=True)
    assert reads == []
    first = next(stream)
    assert stream.report.converted == 1
    assert {name.split("/")[1] for name, _ in reads} == {"traj_0"}
    t = first.length
    wanted = {
        "actions",
        "success",
        "obs/agent/qpos",
        "obs/agent/qvel",
        "obs/extra/tcp_pose",
        "env_states/articulations/fetch",
        *(
            f"obs/sensor_data/{c}/{k}"
            for c in ("fetch_head", "fetch_hand")
            for k in ("rgb", "depth")
        ),
        *(
            f"obs/sensor_param/{c}/{k}"
            for c in ("fetch_head", "fetch_hand")
            for k in ("intrinsic_cv", "extrinsic_cv")  # extrinsics: the camera poses
        ),
    }
    assert {name.split("/", 2)[2] for name, _ in reads} == wanted
    for name, args in reads:
        rows = args[0] if isinstance(args, tuple) else args
        assert isinstance(rows, slice) and rows.start in (None, 0), (name, args)
        assert rows.stop is None or rows.stop <= t, (name, args)
    reads.clear()
    next(stream)
    assert {name.split("/")[1] for name, _ in reads} == {"traj_1"}
    stream.close()
    monkeypatch.undo()

    def peak_bytes(h5: Path) -> int:
        with iter_h5_episodes(h5, keep_failed=True) as s:
            tracemalloc.start()
            # Consume without keeping a reference, as a writer does (a loop variable would hold
            # the previous episode while the next one is read).
            deque(s, maxlen=0)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        return peak

    big = _bigger_copy(maniskill_recording, tmp_path, times=4)
    with h5py.File(big, "r") as f:
        assert len(f) == 4 * len(MANISKILL_STEPS_PER_EPISODE)
        image_bytes = sum(
            f[k][f"obs/sensor_data/{c}/{m}"].nbytes
            for k in f
            for c in ("fetch_head", "fetch_hand")
            for m in ("rgb", "depth")
        )
    peak_small, peak_big = peak_bytes(maniskill_recording), peak_bytes(big)
    # The longest trajectory's arrays (rgb, depth, float32 pointmaps of 2 cameras) bound both.
    assert peak_big < 1.1 * peak_small
    # Holding every converted array of the file at once would take ~18 bytes per pixel (rgb 3,
    # float32 pointmap 12, valid 1, int16 depth 2) against the recorded 5.
    assert peak_big < 0.25 * image_bytes / 5 * 18


def test_convert_h5_writes_a_store_and_resumes(maniskill_recording: Path, tmp_path: Path) -> None:
    from geohat_data.store.reader import open_store
    from geohat_data.store.validate import validate_store
    from geohat_data.store.writer import EpisodeWriter

    expected = list(iter_h5_episodes(maniskill_recording, keep_failed=True))
    out = tmp_path / "store"
    # A first run that stopped after one episode: written through the same writer.
    with (
        iter_h5_episodes(maniskill_recording, keep_failed=True) as stream,
        EpisodeWriter(
            out,
            embodiment=stream.dataset_embodiment(),
            cameras=stream.camera_sizes,
            task="PickCube-v1",
            source="maniskill_h5",
            camera_poses=stream.camera_poses,
        ) as writer,
    ):
        writer.append(next(stream))
    report = convert_h5(maniskill_recording, out, keep_failed=True, progress=False)
    assert (report.converted, report.skipped_existing) == (2, 1)
    store = open_store(out)
    assert store.num_episodes == 3
    assert store.attrs["task"] == "PickCube-v1"
    assert store.embodiment.state_names == Embodiment.load("fetch_mshab").state_names
    for i, exp in enumerate(expected):
        got = store.load_episode(i)
        assert got.meta["trajectory"] == exp.meta["trajectory"]
        assert got.meta["source_digest"] == recording_digest(maniskill_recording)
        np.testing.assert_array_equal(got.state, exp.state)
        np.testing.assert_array_equal(got.action, exp.action)
        for cam in ("head", "wrist"):
            np.testing.assert_array_equal(got.cameras[cam].rgb, exp.cameras[cam].rgb)
            np.testing.assert_array_equal(
                got.cameras[cam].pointmap_valid, exp.cameras[cam].pointmap_valid
            )
            # The layout stores PointMaps as int16 in 1e-4 units of the scaled coordinates.
            np.testing.assert_allclose(
                got.cameras[cam].pointmap, exp.cameras[cam].pointmap, atol=1e-4
            )
            np.testing.assert_array_equal(
                got.cameras[cam].cam_pose_wrt_base, exp.cameras[cam].cam_pose_wrt_base
            )
    assert store.has_camera_poses and store.attrs["geohat_format"]["version"] == 2
    again = convert_h5(maniskill_recording, out, keep_failed=True, progress=False)
    assert (again.converted, again.skipped_existing) == (0, 3)
    assert open_store(out).num_episodes == 3
    assert validate_store(out).ok, validate_store(out).errors
    # Failed episodes are re-checked (cheaply, from `success`) but never written.
    strict = convert_h5(maniskill_recording, tmp_path / "strict", progress=False)
    assert (strict.converted, strict.skipped_failed) == (0, 3)
