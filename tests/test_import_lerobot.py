"""`geohat-data import --format lerobot`: export -> import round trips (state, action, intrinsics
exactly; PointMaps within the 12-bit depth quantization's error plus the store's own step; RGB by
PSNR), a dataset that is not ours imported through a map (and refused, naming what is missing,
without one), resuming after a SIGKILL, and the command line."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from geohat_data.export import export_store
from geohat_data.lerobot_v3 import depth_error_bound
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store
from geohat_data.store.writer import KILL_AT_ENV
from tests.helpers.small_store import small_store

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

from geohat_data.sources.lerobot import LeRobotImportError, import_lerobot  # noqa: E402

SIZE = 64
# The store keeps PointMaps as int16 at 1/5000 of a scaled metre (layout geohat_v1/v2).
STORE_STEP = 1 / 5000
# Episode 1's head intrinsics change over its steps after its PointMap was made (small_store),
# so its x and y do not follow from z and K; only z is compared there.
INCONSISTENT_K = (1, "head")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("imp") / "s.zarr", size=SIZE)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * math.log10(255**2 / mse)


def _compare(src: Path, imported: Path, *, from_depth: bool, psnr_floor: float, k_exact=True):
    a, b = open_store(src), open_store(imported)
    assert b.num_episodes == a.num_episodes
    assert b.embodiment.state_names == a.embodiment.state_names
    assert b.embodiment.action_names == a.embodiment.action_names
    assert b.cameras == a.cameras
    scale = float(a.attrs["pointmap"]["scale"])
    assert float(b.attrs["pointmap"]["scale"]) == scale
    psnrs = []
    for i in range(a.num_episodes):
        ea, eb = a.load_episode(i), b.load_episode(i)
        np.testing.assert_array_equal(eb.state, ea.state)
        np.testing.assert_array_equal(eb.action, ea.action)
        for cam in a.cameras:
            fa, fb = ea.cameras[cam], eb.cameras[cam]
            if k_exact:
                np.testing.assert_array_equal(fb.per_step_intrinsics(), fa.per_step_intrinsics())
            np.testing.assert_array_equal(fb.pointmap_valid, fa.pointmap_valid)
            za = fa.pointmap[..., 2].astype(np.float64)
            zb = fb.pointmap[..., 2].astype(np.float64)
            if from_depth:
                tol = np.asarray(depth_error_bound(za / scale)) * scale + STORE_STEP
            else:
                tol = np.full(za.shape, STORE_STEP * 1.01)
            assert np.all(np.abs(zb - za) <= tol), (i, cam, np.abs(zb - za).max())
            if (i, cam) != INCONSISTENT_K and k_exact:
                # x = (u + 0.5 - cx) z / fx: the depth error scales by |x / z|
                ratio = np.abs(fa.pointmap[..., :2]) / np.maximum(za, 1e-9)[..., None]
                err = np.abs(fb.pointmap[..., :2].astype(np.float64) - fa.pointmap[..., :2])
                assert np.all(err <= ratio * (tol - STORE_STEP)[..., None] + STORE_STEP * 1.01)
            psnrs.append(_psnr(fb.rgb, fa.rgb))
        assert eb.meta["seed"] == ea.meta["seed"]
        assert eb.meta["success_step"] == ea.meta["success_step"]
        assert eb.meta["task"] == ea.meta["task"]
        assert eb.meta["lerobot"]["tasks"] == [ea.meta["task"]]
    assert min(psnrs) >= psnr_floor, psnrs
    report = validate_store(imported)
    assert report.ok, report.errors
    return min(psnrs)


@pytest.mark.parametrize(
    ("options", "floor"),
    [({}, 40.0), ({"pointmaps": True, "video_codec": "av1"}, 33.0)],
    ids=["depth-maps-h264", "pointmaps-av1"],
)
def test_round_trip(store: Path, tmp_path: Path, options: dict, floor: float) -> None:
    """The default export (depth maps) and the --pointmaps one import back to the store."""
    export_store(store, "lerobot", tmp_path / "lr", progress=False, options=options)
    report = import_lerobot(tmp_path / "lr", tmp_path / "back.zarr", progress=False)
    assert report.imported == open_store(store).num_episodes and report.skipped_existing == 0
    assert report.embodiment == "fetch_mshab"
    pointmaps = bool(options.get("pointmaps"))
    if pointmaps:
        assert "observation.pointmap.head" in report.used
        assert any(w == "observation.images.head_depth" for w, _ in report.left_out)
    else:
        assert "observation.images.head_depth" in report.used
    got = _compare(store, tmp_path / "back.zarr", from_depth=not pointmaps, psnr_floor=floor)
    print(f"RGB PSNR after the round trip ({options.get('video_codec', 'h264')}): {got:.1f} dB")
    # a second run finds everything there
    again = import_lerobot(tmp_path / "lr", tmp_path / "back.zarr", progress=False)
    assert again.imported == 0 and again.skipped_existing == report.imported
    assert open_store(tmp_path / "back.zarr").num_episodes == report.imported


def _make_foreign(exported: Path, out: Path) -> dict:
    """A LeRobot dataset as another tool writes it: no geohat_export.json, no intrinsics, other
    state names, an extra feature; returns the removed geohat_export.json."""
    shutil.copytree(exported, out)
    extra = json.loads((out / "meta/geohat_export.json").read_text())
    (out / "meta/geohat_export.json").unlink()
    info = json.loads((out / "meta/info.json").read_text())
    feats = info["features"]
    for cam in ("head", "wrist"):
        del feats[f"observation.intrinsics.{cam}"]
    feats["observation.state"]["names"] = [
        f"robot/{n}" for n in feats["observation.state"]["names"]
    ]
    feats["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    (out / "meta/info.json").write_text(json.dumps(info, indent=2))
    for path in out.glob("data/*/*.parquet"):
        table = pq.read_table(path)
        table = table.drop_columns([c for c in table.column_names if "intrinsics" in c])
        table = table.append_column("next.reward", pa.array(np.zeros(table.num_rows, np.float32)))
        pq.write_table(table, path)
    return extra


def test_foreign_dataset_through_a_map(store: Path, tmp_path: Path) -> None:
    export_store(store, "lerobot", tmp_path / "ours", progress=False)
    extra = _make_foreign(tmp_path / "ours", tmp_path / "theirs")
    theirs = tmp_path / "theirs"
    with pytest.raises(LeRobotImportError, match="embodiment"):
        import_lerobot(theirs, tmp_path / "x.zarr", progress=False)
    ds = open_store(store)
    k = ds.load_episode(0).cameras["head"].per_step_intrinsics()[0].tolist()
    emb = ds.embodiment.name
    partial = {"embodiment": emb}
    (tmp_path / "partial.yaml").write_text(yaml.safe_dump(partial))
    with pytest.raises(LeRobotImportError, match="rename"):  # names differ, no renames
        import_lerobot(theirs, tmp_path / "x.zarr", map_path=tmp_path / "partial.yaml")
    rename = {f"robot/{n}": n for n in ds.embodiment.state_names}
    no_k = {"embodiment": emb, "rename": rename}
    (tmp_path / "no_k.yaml").write_text(yaml.safe_dump(no_k))
    with pytest.raises(LeRobotImportError, match="intrinsic_cv"):
        import_lerobot(theirs, tmp_path / "x.zarr", map_path=tmp_path / "no_k.yaml")
    cameras = {
        cam: {
            "rgb": f"observation.images.{cam}",
            "depth": f"observation.images.{cam}_depth",
            "intrinsic_cv": k,
        }
        for cam in ("head", "wrist")
    }
    full = {"embodiment": emb, "rename": rename, "cameras": cameras, "task": "pick"}
    (tmp_path / "full.yaml").write_text(yaml.safe_dump(full))
    assert not (tmp_path / "x.zarr").exists()  # the refusals wrote nothing
    report = import_lerobot(theirs, tmp_path / "x.zarr", map_path=tmp_path / "full.yaml")
    left = dict(report.left_out)
    assert "next.reward" in left and "not mapped" in left["next.reward"]
    got = open_store(tmp_path / "x.zarr")
    assert got.attrs["task"] == "pick" and got.num_episodes == ds.num_episodes
    order = extra["episode_index_to_store_episode"]  # without it: LeRobot's episode order
    for pos, store_index in enumerate(order):
        want, ep = ds.load_episode(store_index), got.load_episode(pos)
        np.testing.assert_array_equal(ep.state, want.state)
        np.testing.assert_array_equal(ep.action, want.action)
        assert ep.meta["source"] == "lerobot" and ep.meta["task"] == want.meta["task"]
        assert ep.meta["lerobot"]["episode_index"] == pos
        for cam in ("head", "wrist"):
            np.testing.assert_array_equal(
                ep.cameras[cam].per_step_intrinsics(), np.broadcast_to(k, (ep.length, 3, 3))
            )
            np.testing.assert_array_equal(
                ep.cameras[cam].pointmap_valid, want.cameras[cam].pointmap_valid
            )


def test_bad_datasets_and_maps_are_named(store: Path, tmp_path: Path) -> None:
    with pytest.raises(LeRobotImportError, match="meta/info.json"):
        import_lerobot(tmp_path, tmp_path / "x.zarr", progress=False)
    export_store(store, "lerobot", tmp_path / "lr", progress=False)
    old = tmp_path / "old"
    shutil.copytree(tmp_path / "lr", old)
    info = json.loads((old / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (old / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotImportError, match="v2.1"):
        import_lerobot(old, tmp_path / "x.zarr", progress=False)
    (tmp_path / "typo.yaml").write_text("embodment: fetch_mshab\n")
    from geohat_data.config import ConfigError

    with pytest.raises(ConfigError, match="embodment"):
        import_lerobot(tmp_path / "lr", tmp_path / "x.zarr", map_path=tmp_path / "typo.yaml")
    (tmp_path / "cam.yaml").write_text(
        yaml.safe_dump({"cameras": {"head": {"rgb": "observation.images.top"}}})
    )
    with pytest.raises(LeRobotImportError, match="observation.images.top"):
        import_lerobot(tmp_path / "lr", tmp_path / "x.zarr", map_path=tmp_path / "cam.yaml")
    with pytest.raises(LeRobotImportError, match="no episode 9"):
        import_lerobot(tmp_path / "lr", tmp_path / "x.zarr", episodes=[9], progress=False)
    assert not (tmp_path / "x.zarr").exists()


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=300,
    )


def test_cli_import_resumes_after_sigkill(store: Path, tmp_path: Path) -> None:
    """Killed right after its second commit, the import leaves a valid two-episode store; the
    same command then imports exactly the rest."""
    export_store(store, "lerobot", tmp_path / "lr", progress=False)
    out = tmp_path / "back.zarr"
    args = ("import", str(tmp_path / "lr"), "--format", "lerobot", "-o", str(out), "--no-progress")
    killed = _cli(*args, env={KILL_AT_ENV: "append:committed@2"})
    assert killed.returncode == -9, killed.stderr
    assert open_store(out).num_episodes == 2 and validate_store(out).ok
    done = _cli(*args, "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    n = open_store(store).num_episodes
    assert report["imported"] == n - 2 and report["skipped_existing"] == 2
    _compare(store, out, from_depth=True, psnr_floor=40.0)
    bad = _cli("import", str(tmp_path), "--format", "lerobot", "-o", str(tmp_path / "y.zarr"))
    assert bad.returncode == 2 and "meta/info.json" in bad.stderr
    assert "--map" in _cli("import", "--help").stdout


def test_camera_poses_survive_every_export(tmp_path: Path) -> None:
    """A store with camera poses: the LeRobot export carries them as 16-float features and the
    import gives them back exactly; diffusion_policy and robomimic hold them as arrays."""
    import h5py
    import zarr

    src = small_store(tmp_path / "posed.zarr", size=SIZE, camera_poses=True)
    store = open_store(src)
    export_store(src, "lerobot", tmp_path / "lr", progress=False)
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert info["features"]["observation.cam_pose_wrt_base.head"]["shape"] == [16]
    report = import_lerobot(tmp_path / "lr", tmp_path / "back.zarr", progress=False)
    assert report.used["observation.cam_pose_wrt_base.wrist"] == "wrist/cam_pose_wrt_base"
    back = open_store(tmp_path / "back.zarr")
    assert back.has_camera_poses
    for i in range(store.num_episodes):
        for cam in store.cameras:
            np.testing.assert_array_equal(
                back.load_episode(i).cameras[cam].cam_pose_wrt_base,
                store.load_episode(i).cameras[cam].cam_pose_wrt_base,
            )
    want = {cam: store.read(f"{cam}/cam_pose_wrt_base") for cam in store.cameras}
    export_store(src, "diffusion_policy", tmp_path / "dp.zarr", progress=False)
    dp = zarr.open_group(str(tmp_path / "dp.zarr"), mode="r", zarr_format=2)
    np.testing.assert_array_equal(dp["data/wrist_cam_pose_wrt_base"][:], want["wrist"])
    export_store(src, "robomimic", tmp_path / "rm.hdf5", progress=False)
    with h5py.File(tmp_path / "rm.hdf5", "r") as f:
        first = f["data/demo_0/obs/head_cam_pose_wrt_base"][:]
    np.testing.assert_array_equal(first, want["head"][: store.episode_lengths[0]])
