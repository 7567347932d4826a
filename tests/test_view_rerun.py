"""`view --rerun`: the .rrd read back with rerun's own reader (rr.chunk.RrdReader) and compared
with the store: entities, frames per entity, point clouds, images, scalar series, events."""

from __future__ import annotations

import io
import sys
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

rr = pytest.importorskip("rerun")
pa = pytest.importorskip("pyarrow")

from geohat_data.cli import main  # noqa: E402
from geohat_data.store.reader import DatasetStore, open_store  # noqa: E402
from geohat_data.view_rerun import (  # noqa: E402
    CameraPoseWarning,
    RerunViewError,
    build_view,
    episode_file,
    import_rerun,
)
from tests.helpers.small_store import small_store  # noqa: E402

CAMS = ("head", "wrist")
PER_FRAME = ("image", "image/rgb", "image/valid", "points")
NO_POSES = r"no data/<cam>/cam_pose_wrt_base"


@pytest.fixture(scope="module")
def store_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("rerun") / "s.zarr")


@pytest.fixture(scope="module")
def store(store_path: Path) -> DatasetStore:
    return open_store(store_path)


def _concat(batches: list) -> pa.Table:
    """One table of an entity's chunks (their components may differ: missing ones are null)."""
    tables = [pa.Table.from_batches([b]) for b in batches]
    return pa.concat_tables(tables, promote_options="permissive")


class Rrd:
    """One recording of an .rrd: entity path -> its temporal rows (sorted by step) and its
    static rows, as pyarrow tables."""

    def __init__(self, path: Path, recording: int = 0) -> None:
        reader = rr.chunk.RrdReader(path)
        entry = reader.recordings()[recording]
        self.recording_id = entry.recording_id
        self.application_id = entry.application_id
        temporal: dict[str, list] = defaultdict(list)
        static: dict[str, list] = defaultdict(list)
        for chunk in reader.stream(store=entry):
            batch = chunk.to_record_batch()
            (static if chunk.is_static else temporal)[chunk.entity_path].append(batch)
        self.static = {e: _concat(bs) for e, bs in static.items()}
        self.temporal = {e: _concat(bs).sort_by("step") for e, bs in temporal.items()}

    def steps(self, entity: str) -> np.ndarray:
        return np.asarray(self.temporal[entity].column("step").to_pylist())

    def cell(self, entity: str, component: str, step: int) -> list:
        table = self.temporal[entity]
        rows = np.flatnonzero(self.steps(entity) == step)
        assert rows.size == 1, f"{entity}: {rows.size} rows at step {step}"
        return table.column(component)[int(rows[0])].as_py()

    def column(self, entity: str, component: str) -> list:
        return self.temporal[entity].column(component).to_pylist()


def _expected_points(store: DatasetStore, cam: str, row: int, stride: int) -> tuple:
    scale = store.attrs["pointmap"]["scale"]
    pm = store.read(f"{cam}/pointmap", row, row + 1)[0][::stride, ::stride]
    valid = store.read(f"{cam}/pointmap_valid", row, row + 1)[0][::stride, ::stride]
    rgb = store.read(f"{cam}/rgb", row, row + 1)[0][::stride, ::stride]
    return pm[valid] / scale, rgb[valid]


def _packed_rgba(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.uint32)
    return (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | 0xFF


@pytest.fixture(scope="module")
def one_timeline(store_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Rrd:
    out = tmp_path_factory.mktemp("rrd") / "all.rrd"
    with pytest.warns(CameraPoseWarning, match=NO_POSES):
        view = build_view(store_path, save=out, point_stride=2, progress=False)
    assert view.files == [out] and view.web_url is None and not view.camera_poses
    return Rrd(out)


def test_entities_and_frames_per_entity(one_timeline: Rrd, store: DatasetStore) -> None:
    emb = store.embodiment
    expected = {f"/base/{c}/{e}" for c in CAMS for e in PER_FRAME}
    expected |= {f"/state/{n}" for n in emb.state_names} | {
        f"/action/{n}" for n in emb.action_names
    }
    expected |= {"/events"}
    assert set(one_timeline.temporal) == expected
    assert {"/base", "/base/head", "/base/wrist"} <= set(one_timeline.static)
    assert one_timeline.application_id == "geohat_data_view"
    every_step = np.arange(store.num_steps)  # all episodes on one timeline: the store's rows
    for entity in expected - {"/events"}:
        np.testing.assert_array_equal(one_timeline.steps(entity), every_step, err_msg=entity)


def test_point_cloud_equals_valid_points_in_metres(one_timeline: Rrd, store: DatasetStore) -> None:
    for cam, episode, t in (("head", 1, 3), ("wrist", 4, 0)):
        row = int(store.episode_starts[episode]) + t
        xyz_m, rgb = _expected_points(store, cam, row, stride=2)
        assert 0 < len(xyz_m) < (32 // 2) ** 2  # some pixels are invalid
        got = np.asarray(one_timeline.cell(f"/base/{cam}/points", "Points3D:positions", row))
        np.testing.assert_allclose(got, xyz_m, rtol=0, atol=1e-6)
        colors = np.asarray(one_timeline.cell(f"/base/{cam}/points", "Points3D:colors", row))
        np.testing.assert_array_equal(colors, _packed_rgba(rgb))


def test_images_mask_and_pinhole(one_timeline: Rrd, store: DatasetStore) -> None:
    from PIL import Image

    row = int(store.episode_starts[1]) + 2  # episode 1: the head's fx changes per step
    rgb = store.read("head/rgb", row, row + 1)[0]
    blob = one_timeline.cell("/base/head/image/rgb", "EncodedImage:blob", row)[0]
    assert one_timeline.cell("/base/head/image/rgb", "EncodedImage:media_type", row) == [
        "image/jpeg"
    ]
    decoded = np.asarray(Image.open(io.BytesIO(bytes(blob))).convert("RGB")).astype(int)
    assert decoded.shape == rgb.shape and np.abs(decoded - rgb).mean() < 6

    valid = store.read("head/pointmap_valid", row, row + 1)[0]
    mask = one_timeline.cell("/base/head/image/valid", "SegmentationImage:buffer", row)[0]
    np.testing.assert_array_equal(np.asarray(mask).reshape(valid.shape), valid.astype(np.uint8))

    k = store.read("head/intrinsic_cv", row, row + 1)[0]
    got = one_timeline.cell("/base/head/image", "Pinhole:image_from_camera", row)[0]
    np.testing.assert_allclose(np.asarray(got).reshape(3, 3).T, k)  # rerun: column-major
    assert one_timeline.cell("/base/head/image", "Pinhole:resolution", row) == [[32.0, 32.0]]
    # Fallback without poses: identity camera -> base, logged once.
    static = one_timeline.static["/base/head"]
    assert [t for t in static.column("Transform3D:translation").to_pylist() if t] == [
        [[0.0, 0.0, 0.0]]
    ]


def test_scalar_series_named_from_the_embodiment(one_timeline: Rrd, store: DatasetStore) -> None:
    emb = store.embodiment
    state, action = store.read("state"), store.read("action")
    for d in (0, 7, len(emb.state_names) - 1):
        got = one_timeline.column(f"/state/{emb.state_names[d]}", "Scalars:scalars")
        np.testing.assert_allclose(np.asarray(got)[:, 0], state[:, d], rtol=1e-6)
    for d in range(len(emb.action_names)):
        got = one_timeline.column(f"/action/{emb.action_names[d]}", "Scalars:scalars")
        np.testing.assert_allclose(np.asarray(got)[:, 0], action[:, d], rtol=1e-6)
    names = one_timeline.static[f"/action/{emb.action_names[0]}"]
    assert names.column("SeriesLines:names").to_pylist() == [[emb.action_names[0]]]


def test_success_step_marked(one_timeline: Rrd, store: DatasetStore) -> None:
    texts = [t[0] for t in one_timeline.column("/events", "TextLog:text")]
    steps = one_timeline.steps("/events").tolist()
    successes = {s: t for s, t in zip(steps, texts, strict=True) if "first success" in t}
    want = {
        int(store.episode_starts[i]) + m["success_step"]: i
        for i, m in enumerate(store.all_episode_meta())
        if m["success_step"] is not None
    }
    assert len(want) == store.num_episodes - 1  # the middle episode has no success
    assert sorted(successes) == sorted(want)
    for step, episode in want.items():
        assert successes[step].startswith(f"episode {episode}:")
    starts = [s for s, t in zip(steps, texts, strict=True) if "first success" not in t]
    assert starts == store.episode_starts.tolist()


def test_one_recording_per_episode(store_path: Path, store: DatasetStore, tmp_path: Path) -> None:
    with pytest.warns(CameraPoseWarning, match=NO_POSES):
        view = build_view(
            store_path,
            episodes=[3, 1],
            save=tmp_path / "v.rrd",
            recording_per_episode=True,
            progress=False,
        )
    assert view.files == [episode_file(tmp_path / "v.rrd", i) for i in (3, 1)]
    assert view.files[0].name == "v_ep0003.rrd"
    for episode, path in zip((3, 1), view.files, strict=True):
        rrd = Rrd(path)
        assert rrd.recording_id == f"s_ep{episode:04d}"
        n = int(store.episode_lengths[episode])
        for entity in ("/base/wrist/points", "/state/tcp_z", "/action/gripper"):
            np.testing.assert_array_equal(rrd.steps(entity), np.arange(n))
        xyz_m, _ = _expected_points(store, "wrist", int(store.episode_starts[episode]) + 1, 1)
        got = np.asarray(rrd.cell("/base/wrist/points", "Points3D:positions", 1))
        np.testing.assert_allclose(got, xyz_m, atol=1e-6)


def test_web_viewer_is_served(store_path: Path, tmp_path: Path) -> None:
    with pytest.warns(CameraPoseWarning, match=NO_POSES):
        view = build_view(
            store_path, episodes=[0], save=tmp_path / "w.rrd", web=True, progress=False
        )
    assert view.web_url and view.web_url.startswith("http://127.0.0.1:")
    assert "url=rerun%2Bhttp%3A%2F%2F127.0.0.1" in view.web_url
    with urllib.request.urlopen(view.web_url, timeout=10) as page:
        assert page.status == 200 and b"<html" in page.read().lower()
    # The file beside the server is whole (footer written): rerun's lazy store opens it.
    rr.chunk.RrdReader(tmp_path / "w.rrd").store()
    assert Rrd(tmp_path / "w.rrd").steps("/base/head/points").size == 5


def test_cli(
    store_path: Path, store: DatasetStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = CliRunner()
    out = tmp_path / "cli.rrd"
    args = ["view", str(store_path), "--rerun", "--episodes", "0,2-3", "--point-stride", "4"]
    res = runner.invoke(main, [*args, "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert f"saved {out}" in res.output and "warning: " in res.output
    assert "cam_pose_wrt_base" in res.output
    rrd = Rrd(out)
    rows = np.concatenate(
        [np.arange(*store.episode_slice(i).indices(store.num_steps)) for i in (0, 2, 3)]
    )
    np.testing.assert_array_equal(rrd.steps("/base/head/points"), rows)
    assert len(rrd.cell("/base/head/points", "Points3D:positions", 0)) <= 8 * 8

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = runner.invoke(main, args)
    assert res.exit_code == 2 and "--save OUT.rrd" in res.output and "--web" in res.output
    res = runner.invoke(main, [*args, "--save", str(out), "--episodes", "9"])
    assert res.exit_code == 2 and "out of range" in res.output
    res = runner.invoke(main, ["view", str(store_path), "--save", str(out)])
    assert res.exit_code == 2 and "go with --rerun" in res.output


def test_missing_extra_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # what an environment without it sees
    with pytest.raises(RerunViewError, match=r"pip install 'geohat-data\[viz\]'"):
        import_rerun()


def test_camera_poses_from_the_store(tmp_path: Path) -> None:
    from geohat_data.embodiment import Embodiment
    from geohat_data.store.writer import EpisodeWriter
    from geohat_data.synthetic import FETCH_K, synthetic_episode

    emb = Embodiment.load("fetch_mshab")
    k = FETCH_K.copy()
    k[0, 2] = k[1, 2] = 16
    rng = np.random.default_rng(0)
    poses = {}
    with EpisodeWriter(
        tmp_path / "p.zarr",
        embodiment=emb,
        cameras={c: {"height": 32, "width": 32} for c in CAMS},
        task="t",
        source="sim",
        camera_poses=True,
    ) as w:
        ep = synthetic_episode(emb, 4, seed=0, size=32, K=k)
        for c in CAMS:
            q, _ = np.linalg.qr(rng.normal(size=(4, 3, 3)))
            pose = np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))
            pose[:, :3, :3] = q * np.sign(np.linalg.det(q))[:, None, None]
            pose[:, :3, 3] = rng.normal(size=(4, 3))
            ep.cameras[c].cam_pose_wrt_base = poses[c] = pose
        ep.meta.update(source="sim", task="t", success_step=2)
        w.append(ep)
    view = build_view(tmp_path / "p.zarr", save=tmp_path / "p.rrd", progress=False)
    assert view.camera_poses
    rrd = Rrd(tmp_path / "p.rrd")
    for c in CAMS:
        np.testing.assert_array_equal(rrd.steps(f"/base/{c}"), np.arange(4))
        for t in range(4):
            mat = np.asarray(rrd.cell(f"/base/{c}", "Transform3D:mat3x3", t)[0]).reshape(3, 3).T
            np.testing.assert_allclose(mat, poses[c][t, :3, :3], atol=1e-6)
            trans = rrd.cell(f"/base/{c}", "Transform3D:translation", t)[0]
            np.testing.assert_allclose(trans, poses[c][t, :3, 3], atol=1e-6)
