"""The LeRobot v3 export, checked by a reader written here from the format description
(REFERENCE.md section 7), independent of the writer's code: info fields, features against the
parquet schema, episode index ranges, video frame counts and timestamps, statistics; then the
content against the store (state, action, intrinsics exactly; depth within the 12-bit
quantization's error; RGB PSNR)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from geohat_data.export import export_store
from geohat_data.splits import val_mask
from geohat_data.store.reader import open_store
from tests.helpers.small_store import small_store

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

STATS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
SIZE = 64


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("lr") / "s.zarr", size=SIZE)


def _arrow_shape(t: pa.DataType) -> tuple[list[int], pa.DataType]:
    shape = []
    while pa.types.is_fixed_size_list(t):
        shape.append(t.list_size)
        t = t.value_type
    return shape, t


def _decode(path: Path, fmt: str) -> tuple[np.ndarray, list[float]]:
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        frames, times = [], []
        for frame in c.decode(stream):
            frames.append(frame.to_ndarray(format=fmt))
            times.append(float(frame.pts * stream.time_base))
    return np.stack(frames), times


def _dequantize(codes: np.ndarray, info: dict) -> np.ndarray:
    lo = math.log(info["video.depth_min"] + info["video.shift"])
    hi = math.log(info["video.depth_max"] + info["video.shift"])
    d = np.exp(codes.astype(np.float64) * (hi - lo) / 4095 + lo) - info["video.shift"]
    return np.clip(d, info["video.depth_min"], info["video.depth_max"])


def read_lerobot(root: Path) -> dict:
    """Everything a LeRobot v3 reader needs, checked against the format as it goes."""
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    for key in ("robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size"):
        assert key in info
    for key in ("data_files_size_in_mb", "video_files_size_in_mb"):
        assert isinstance(info[key], int | float) and info[key] >= 0
    n, fps, features = info["total_episodes"], info["fps"], info["features"]
    # splits: ranges covering 0..n exactly once
    covered = []
    for rng in info["splits"].values():
        a, b = (int(x) for x in rng.split(":"))
        covered += list(range(a, b))
    assert sorted(covered) == list(range(n))
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("index", "int64")):
        assert features[key]["dtype"] == dtype and features[key]["shape"] == [1]
    for key in ("episode_index", "task_index"):
        assert features[key]["dtype"] == "int64"
    for ft in features.values():
        names = ft.get("names")
        if names is not None and ft["dtype"] != "video" and len(ft["shape"]) == 1:
            assert len(names) == ft["shape"][0]
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]

    # data files: schema == non-video features
    data_files = sorted(root.glob("data/chunk-*/file-*.parquet"))
    assert data_files
    table = pa.concat_tables([pq.read_table(p) for p in data_files])
    plain = {k: f for k, f in features.items() if f["dtype"] != "video"}
    assert set(table.column_names) == set(plain)
    for key, ft in plain.items():
        shape, base = _arrow_shape(table.schema.field(key).type)
        assert (shape or [1]) == ft["shape"], key
        assert base == pa.from_numpy_dtype(np.dtype(ft["dtype"])), key
    assert table.num_rows == info["total_frames"]
    col = {k: table.column(k).to_numpy() for k in ("index", "episode_index", "frame_index")}
    np.testing.assert_array_equal(col["index"], np.arange(info["total_frames"]))
    ts = table.column("timestamp").to_numpy()
    np.testing.assert_allclose(ts, col["frame_index"] / fps, atol=1e-6)

    # episodes: contiguous index ranges, data and video indices
    ep_files = sorted(root.glob("meta/episodes/chunk-*/file-*.parquet"))
    episodes = pa.concat_tables([pq.read_table(p) for p in ep_files]).to_pylist()
    assert [e["episode_index"] for e in episodes] == list(range(n))
    assert episodes[0]["dataset_from_index"] == 0
    assert episodes[-1]["dataset_to_index"] == info["total_frames"]
    for e, nxt in zip(episodes, episodes[1:], strict=False):
        assert e["dataset_to_index"] == nxt["dataset_from_index"]
    for e in episodes:
        a, b = e["dataset_from_index"], e["dataset_to_index"]
        assert e["length"] == b - a
        np.testing.assert_array_equal(col["episode_index"][a:b], e["episode_index"])
        np.testing.assert_array_equal(col["frame_index"][a:b], np.arange(b - a))
        path = root / info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]
        )
        assert path.is_file()
        for key in features:
            assert all(f"stats/{key}/{s}" in e for s in STATS), key
    # videos: frame counts and timestamps per file
    videos: dict[str, dict[int, np.ndarray]] = {k: {} for k in video_keys}
    for key in video_keys:
        vinfo = features[key]["info"]
        depth = bool(vinfo.get("video.is_depth_map"))
        assert vinfo["video.fps"] == fps
        assert vinfo["video.pix_fmt"] in (("gray12le",) if depth else ("yuv420p", "yuv444p"))
        if depth:
            assert vinfo["is_depth_map"] is True and vinfo["video.codec"] in ("ffv1", "hevc")
        by_file: dict[tuple[int, int], list[dict]] = {}
        for e in episodes:
            by_file.setdefault(
                (e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]), []
            ).append(e)
        for (chunk, file), eps in by_file.items():
            path = root / info["video_path"].format(
                video_key=key, chunk_index=chunk, file_index=file
            )
            frames, times = _decode(path, "gray12le" if depth else "rgb24")
            assert frames.shape[1:3] == tuple(features[key]["shape"][:2])
            assert len(frames) == sum(e["length"] for e in eps)
            np.testing.assert_allclose(times, np.arange(len(frames)) / fps, atol=1e-6)
            for e in eps:
                t0, t1 = e[f"videos/{key}/from_timestamp"], e[f"videos/{key}/to_timestamp"]
                assert t1 - t0 == pytest.approx(e["length"] / fps)
                first = round(t0 * fps)
                videos[key][e["episode_index"]] = frames[first : first + e["length"]]
    # statistics
    stats = json.loads((root / "meta/stats.json").read_text())
    for key, ft in features.items():
        assert all(s in stats[key] for s in STATS), key
        order = [np.asarray(stats[key][s]) for s in ("min", "q01", "q10", "q50", "q90", "q99")]
        order.append(np.asarray(stats[key]["max"]))
        for lo, hi in zip(order, order[1:], strict=False):
            assert np.all(lo <= hi + 1e-9), key
        if ft["dtype"] == "video":
            channels = 1 if ft["info"].get("video.is_depth_map") else 3
            assert np.asarray(stats[key]["mean"]).shape == (channels, 1, 1)
    # tasks: the task strings are the (pandas) index
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert sorted(tasks.column("task_index").to_pylist()) == list(range(info["total_tasks"]))
    return {"info": info, "table": table, "episodes": episodes, "videos": videos, "stats": stats}


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * math.log10(255**2 / mse)


@pytest.mark.parametrize(
    ("episodes", "cameras", "options"),
    [
        (None, None, {}),
        ([4, 1, 2, 0], ["wrist"], {"pointmaps": True, "video_codec": "av1"}),
    ],
    ids=["default", "pointmaps-av1-subset"],
)
def test_lerobot_export_reads_back(store: Path, tmp_path: Path, episodes, cameras, options):
    out = tmp_path / "lr"
    report = export_store(store, "lerobot", out, episodes, cameras, False, options=options)
    ds = open_store(store)
    eps = list(range(ds.num_episodes)) if episodes is None else episodes
    cams = ds.cameras if cameras is None else cameras
    got = read_lerobot(out)
    info, table = got["info"], got["table"]
    emb = ds.embodiment
    assert info["fps"] == emb.control_hz and info["total_episodes"] == len(eps)
    assert info["features"]["observation.state"]["names"] == emb.state_names
    assert info["features"]["action"]["names"] == emb.action_names
    extra = json.loads((out / "meta/geohat_export.json").read_text())
    order = extra["episode_index_to_store_episode"]
    assert sorted(order) == sorted(eps)
    # train first, then val, as the store splits them
    is_val = val_mask(ds.num_episodes)
    assert [bool(is_val[i]) for i in order] == sorted(bool(is_val[i]) for i in eps)
    n_train = sum(not is_val[i] for i in eps)
    assert info["splits"]["train"] == f"0:{n_train}"
    scale = ds.attrs["pointmap"]["scale"]
    psnrs = []
    for e in got["episodes"]:
        want = ds.load_episode(order[e["episode_index"]])
        a, b = e["dataset_from_index"], e["dataset_to_index"]
        rows = table.slice(a, b - a)
        state = np.stack(rows.column("observation.state").to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(state, want.state)
        action = np.stack(rows.column("action").to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(action, want.action)
        for cam in cams:
            fr = want.cameras[cam]
            k = np.stack(
                rows.column(f"observation.intrinsics.{cam}").to_numpy(zero_copy_only=False)
            )
            np.testing.assert_array_equal(k.reshape(-1, 3, 3), fr.per_step_intrinsics())
            rgb = got["videos"][f"observation.images.{cam}"][e["episode_index"]]
            psnrs.append(_psnr(rgb, fr.rgb))
            key = f"observation.images.{cam}_depth"
            codes = got["videos"][key][e["episode_index"]]
            z = fr.pointmap[..., 2].astype(np.float64) / scale
            valid = fr.pointmap_valid
            assert np.all(codes[~valid] == 0) and np.all(codes[valid] > 0)
            depth = _dequantize(codes, info["features"][key]["info"])
            bound = (z[valid] + 3.5) * (math.exp(math.log(13.5 / 3.51) / 4095 / 2) - 1)
            assert np.all(np.abs(depth[valid] - z[valid]) <= bound + 1e-6)
            assert bound.max() < 1.2e-3  # <= 1.1 mm within the store's 3 m
            if options.get("pointmaps"):
                pm = np.asarray(rows.column(f"observation.pointmap.{cam}").to_pylist())
                np.testing.assert_allclose(pm, fr.pointmap.astype(np.float64) / scale, rtol=1e-6)
                pv = np.asarray(rows.column(f"observation.pointmap_valid.{cam}").to_pylist())
                np.testing.assert_array_equal(pv, fr.pointmap_valid)
    # RGB quality on these synthetic frames (saturated colour blocks): AV1 4:2:0 at LeRobot's
    # crf 30 is capped by chroma subsampling (~34-37 dB); the default h264 4:4:4 clears 40 dB.
    floor = 33.0 if options.get("video_codec") == "av1" else 40.0
    assert min(psnrs) >= floor, psnrs
    assert report.steps == info["total_frames"]
    assert any(w == "intrinsics" for w, _ in report.left_out)
    print(f"RGB PSNR {options.get('video_codec', 'h264')}: min {min(psnrs):.1f} dB")


def test_lerobot_rolls_data_and_video_files(store: Path, tmp_path: Path, monkeypatch) -> None:
    """Size limits of 0 MB: every episode opens new data and video files, and two files a
    chunk roll the chunk index; the reader finds every episode where its indices say."""
    from geohat_data.export import lerobot

    monkeypatch.setattr(lerobot, "DATA_FILES_SIZE_IN_MB", 0)
    monkeypatch.setattr(lerobot, "VIDEO_FILES_SIZE_IN_MB", 0)
    monkeypatch.setattr(lerobot, "CHUNKS_SIZE", 2)
    out = tmp_path / "lr"
    export_store(store, "lerobot", out, cameras=["head"], progress=False)
    got = read_lerobot(out)
    eps = got["episodes"]
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [
        (0, 0),
        (0, 1),
        (1, 0),
        (1, 1),
        (2, 0),
    ]
    key = "observation.images.head_depth"
    assert [e[f"videos/{key}/from_timestamp"] for e in eps] == [0.0] * len(eps)
    assert len(list((out / "videos" / key).glob("chunk-*/file-*.mp4"))) == len(eps)


def test_lerobot_cli_and_missing_dependencies(store: Path, tmp_path: Path, monkeypatch) -> None:
    import sys

    from click.testing import CliRunner

    from geohat_data.cli import main

    args = ["export", str(store), "--format", "lerobot", "--no-progress", "--cameras", "head"]
    result = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "a"), "--pointmaps"])
    assert result.exit_code == 0, result.output
    assert "observation.pointmap.head" in result.output and "intrinsics: LeRobot" in result.output
    monkeypatch.setitem(sys.modules, "av", None)  # as if PyAV were not installed
    result = CliRunner().invoke(main, [*args, "-o", str(tmp_path / "b")])
    assert result.exit_code == 2 and "geohat-data[export]" in result.output
    assert not (tmp_path / "b").exists()


def test_lerobot_hevc_depth_is_checked(store: Path, tmp_path: Path) -> None:
    """HEVC's lossless mode is not reliably lossless in this FFmpeg build: the export either
    reads back exactly or refuses, naming the file; it never keeps altered depth codes."""
    from geohat_data.export import ExportError

    out = tmp_path / "lr"
    try:
        export_store(store, "lerobot", out, progress=False, options={"depth_codec": "hevc"})
    except ExportError as exc:
        assert "_depth" in str(exc) and "was not lossless" in str(exc)
        assert list(tmp_path.iterdir()) == []
        return
    got = read_lerobot(out)
    assert got["info"]["features"]["observation.images.head_depth"]["info"]["video.codec"] == "hevc"
