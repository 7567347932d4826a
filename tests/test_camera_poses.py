"""Camera poses in the store (format version 2): `data/<cam>/cam_pose_wrt_base`, written where
the source knows them, validated as rigid transforms, carried by merge and export; format 1
stores (without them) stay readable and appendable. (That `collect` and the h5 import record
the right poses is tested in test_collect.py and test_maniskill_h5.py against the simulator.)"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import zarr

from geohat_data.embodiment import Embodiment
from geohat_data.store.merge import MergeError, merge_stores
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import synthetic_episode
from tests.helpers.small_store import SIZE, SMALL_CAMERAS, small_store, synthetic_camera_poses


def _episode(n: int = 4, seed: int = 0, poses: bool = True):
    ep = synthetic_episode(Embodiment.load("fetch_mshab"), n, seed=seed, size=SIZE)
    if poses:
        for cam, pose in synthetic_camera_poses(n, seed).items():
            ep.cameras[cam].cam_pose_wrt_base = pose
    return ep


def _writer(path: Path, **kw) -> EpisodeWriter:
    emb = Embodiment.load("fetch_mshab")
    return EpisodeWriter(path, embodiment=emb, cameras=SMALL_CAMERAS, task="t", source="sim", **kw)


def test_poses_round_trip_and_validate(tmp_path: Path) -> None:
    path = small_store(tmp_path / "s.zarr", camera_poses=True)
    store = open_store(path)
    assert store.has_camera_poses and store.attrs["geohat_format"]["version"] == 2
    assert store.attrs["camera_poses"]["camera_axes"].startswith("opencv")
    for i, n in enumerate(store.episode_lengths):
        ep = store.load_episode(i)
        for cam, want in synthetic_camera_poses(int(n), i).items():
            np.testing.assert_array_equal(ep.cameras[cam].cam_pose_wrt_base, want)
    assert validate_store(path).ok, validate_store(path).errors
    # A pose that is not rigid (a scaled rotation) is an error naming the array and step.
    arr = zarr.open_array(str(path / "data/wrist/cam_pose_wrt_base"), mode="r+")
    bad = arr[7]
    bad[:3, :3] *= 1.1
    arr[7] = bad
    report = validate_store(path)
    assert not report.ok
    assert any("data/wrist/cam_pose_wrt_base[7]" in e and "rigid" in e for e in report.errors)


def test_writer_needs_poses_in_a_pose_store_and_refuses_bad_ones(tmp_path: Path) -> None:
    with _writer(tmp_path / "p.zarr", camera_poses=True) as w:
        with pytest.raises(ValueError, match="cam_pose_wrt_base"):
            w.append(_episode(poses=False))
        ep = _episode()
        ep.cameras["head"].cam_pose_wrt_base = ep.cameras["head"].cam_pose_wrt_base * 2
        with pytest.raises(ValueError, match="head/cam_pose_wrt_base at step 0 is not a rigid"):
            w.append(ep)
        assert w.num_episodes == 0
        w.append(_episode())
    assert open_store(tmp_path / "p.zarr").num_episodes == 1
    assert validate_store(tmp_path / "p.zarr").ok


def test_store_without_pose_arrays_warns_and_stays_valid(tmp_path: Path) -> None:
    with _writer(tmp_path / "n.zarr") as w:
        with pytest.warns(UserWarning, match="no camera pose arrays"):
            w.append(_episode())
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # once per writer, not per episode
            w.append(_episode(seed=1))
    store = open_store(tmp_path / "n.zarr")
    assert not store.has_camera_poses and "camera_poses" not in store.attrs
    assert store.load_episode(0).cameras["head"].cam_pose_wrt_base is None
    assert validate_store(tmp_path / "n.zarr").ok


def test_format_1_stores_stay_readable_and_appendable(tmp_path: Path) -> None:
    path = small_store(tmp_path / "v1.zarr")
    root = zarr.open_group(str(path), mode="r+")
    fmt = dict(root.attrs["geohat_format"])
    fmt["version"] = 1
    fmt["layout"] = {k: v for k, v in fmt["layout"].items() if k != "optional_camera_arrays"}
    root.attrs["geohat_format"] = fmt
    store = open_store(path)
    n = store.num_episodes
    assert validate_store(path).ok
    with EpisodeWriter(path) as w, pytest.warns(UserWarning):
        w.append(_episode())
    assert open_store(path).num_episodes == n + 1
    assert open_store(path).attrs["geohat_format"]["version"] == 1
    assert validate_store(path).ok
    # merge: a format 1 store and a new one without poses have the same arrays
    new = small_store(tmp_path / "v2.zarr")
    report = merge_stores([path, new], tmp_path / "m.zarr", progress=False)
    assert report.copied + report.duplicates == 2 * n + 1 and report.copied >= n + 1
    assert validate_store(tmp_path / "m.zarr").ok
    root.attrs["geohat_format"] = {**fmt, "version": 3}
    with pytest.raises(Exception, match="format version 1 or 2"):
        open_store(path)


def test_merge_keeps_poses_and_refuses_mixed_stores(tmp_path: Path) -> None:
    a = small_store(tmp_path / "a.zarr", camera_poses=True)
    b = small_store(tmp_path / "b.zarr", lengths=(3, 4), camera_poses=True)
    plain = small_store(tmp_path / "plain.zarr", lengths=(3,))
    report = merge_stores([a, b], tmp_path / "ab.zarr", progress=False)
    ab = open_store(tmp_path / "ab.zarr")
    assert ab.has_camera_poses and ab.num_episodes == report.copied >= 5
    np.testing.assert_array_equal(
        ab.load_episode(4).cameras["wrist"].cam_pose_wrt_base,
        open_store(a).load_episode(4).cameras["wrist"].cam_pose_wrt_base,
    )
    assert validate_store(tmp_path / "ab.zarr").ok
    with pytest.raises(MergeError, match="camera poses"):
        merge_stores([a, plain], tmp_path / "mixed.zarr", progress=False)
    assert not (tmp_path / "mixed.zarr").exists()
