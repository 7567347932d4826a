"""LeRobot dataset v3.0, written with pyarrow + PyAV (lerobot itself cannot be installed here):

    meta/info.json            codebase_version v3.0, robot_type, fps = control_hz, totals,
                              chunk / file size limits, splits, path templates, features
    meta/stats.json           per feature min, max, mean, std, count, q01, q10, q50, q90, q99
                              (images per channel, shape (3, 1, 1), in [0, 1])
    meta/tasks.parquet        the task strings (pandas index) and task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: tasks, length, data and
                              video file indices, from / to timestamps, per-episode stats
    meta/geohat_export.json   what LeRobot has no place for: the store, its episode indices,
                              camera facts, the depth encoding, episode metadata
    data/chunk-*/file-*.parquet                one row per frame, many episodes a file
    videos/<key>/chunk-*/file-*.mp4            many episodes a file

Features (LeRobot's names): `observation.images.<cam>` RGB video (h264 yuv444p crf 10, g 2:
>= 40 dB PSNR on rendered frames; LeRobot's AV1 yuv420p crf 30 with options video_codec="av1");
`observation.images.<cam>_depth` LeRobot's depth-map video: the PointMap's z in metres,
12-bit log-quantized (depth_min 0.01 m, depth_max 10 m, shift 3.5), `gray12le`, lossless (FFV1;
HEVC `lossless=1` with options depth_codec="hevc"; every file decoded again and checked),
`is_depth_map`; code 0 where the pixel is invalid (LeRobot decodes it as depth_min);
`observation.state`, `action` with the embodiment's per-dimension names;
`observation.intrinsics.<cam>` the per-step 3x3 K row-major as 9 floats (LeRobot has no field
for intrinsics); with options pointmaps=True also `observation.pointmap.<cam>` (H, W, 3)
float32 metres and `observation.pointmap_valid.<cam>` (H, W) bool as plain parquet features.

Episodes are written train first, then val (the store's split), so info.json's splits are
ranges; `meta/geohat_export.json` maps each LeRobot episode_index to the store's index.
"""

from __future__ import annotations

import json
import os
import zlib
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.export.common import (
    ExportError,
    ExportFormat,
    ExportPlan,
    ExportReport,
    dir_bytes,
    register_format,
)
from geohat_data.lerobot_v3 import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    DEPTH_MAX,
    DEPTH_MIN,
    DEPTH_QMAX,
    DEPTH_SHIFT,
    EPISODES_PATH,
    GEOHAT_EXPORT_PATH,
    INTRINSICS_NAMES,
    POSE_NAMES,
    VIDEO_FILES_SIZE_IN_MB,
    VIDEO_PATH,
    depth_error_bound,
    dequantize_depth,
    quantize_depth,
    require_av_pyarrow,
)
from geohat_data.store.stats import _hist_quantiles

NAME = "lerobot"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# RGB: (encoder, codec name, pixel format, options). The default is h264 High 4:4:4 at crf 10:
# on frames rendered by the built-in scenes (128x128, bench/bench_video_quality.py) it gives
# PSNR >= 41.9 dB (median 47.0) on the head camera and >= 46.8 dB on the wrist, at about half the
# store's own RGB bytes. AV1 (LeRobot's default, `libsvtav1`: the only AV1 encoder PyAV 18.1
# bundles) encodes 4:2:0 only, and 4:2:0 caps those frames near 37 dB (head) whatever the crf
# (crf 30: median 35.0 dB, min 30.7; crf 5: median 37.3); it stays one flag away for datasets
# meant for LeRobot's hub viewer (browsers do not play 4:4:4 h264; ffmpeg-based decoders,
# LeRobot's own included, read both).
DEFAULT_VIDEO_CODEC = "h264"
RGB_CODECS = {
    "h264": ("libx264", "h264", "yuv444p", {"g": "2", "crf": "10"}),
    "av1": ("libsvtav1", "av1", "yuv420p", {"g": "2", "crf": "30", "preset": "12"}),
}
# Depth: 12-bit codes, gray12le, lossless. x265's `lossless=1` (PyAV 18.1's bundled x265) was
# measured here not to be lossless: a few to a few hundred pixels a frame changed on random
# 32x32 and 64x64 frames (presets ultrafast to medium, with or without assembly; 128x128 came
# back exact). FFV1 (FFmpeg's own lossless codec, in mp4; LeRobot's archive-grade depth option)
# never altered a code, so it is the default; `depth_codec="hevc"` gives LeRobot's HEVC form.
# Either way every depth file is decoded again after writing and compared, frame by frame (CRC),
# with the codes written, and the export fails naming the file if one differs.
DEPTH_CODECS = {
    "ffv1": ("ffv1", "ffv1", "gray12le", {"g": "1", "level": "3"}),
    "hevc": (
        "libx265",
        "hevc",
        "gray12le",
        {"preset": "ultrafast", "x265-params": "lossless=1:log-level=error"},
    ),
}


def _require() -> tuple[Any, Any, Any]:
    return require_av_pyarrow("lerobot export", ExportError)


# ----------------------------------------------------------------------------- statistics
def _vector_stats(x: np.ndarray) -> dict[str, Any]:
    x = x.astype(np.float64).reshape(x.shape[0], -1)
    qs = np.quantile(x, QUANTILES, axis=0)
    out = {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(x.shape[0])],
    }
    out.update({f"q{round(q * 100):02d}": qs[j].tolist() for j, q in enumerate(QUANTILES)})
    return out


def _discrete_hist_stats(
    hist: np.ndarray, values: np.ndarray, frames: int, shape: tuple[int, ...]
) -> dict[str, Any]:
    """Stats per channel from exact histograms (C, B) of discrete values (B,)."""
    out: dict[str, Any] = {k: [] for k in ("min", "max", "mean", "std")}
    qout: list[list[float]] = [[] for _ in QUANTILES]
    for h in hist:
        total = h.sum()
        nz = np.flatnonzero(h)
        mean = float((h * values).sum() / total)
        out["min"].append(float(values[nz[0]]))
        out["max"].append(float(values[nz[-1]]))
        out["mean"].append(mean)
        out["std"].append(float(np.sqrt(max((h * (values - mean) ** 2).sum() / total, 0.0))))
        cum = np.cumsum(h)
        for j, q in enumerate(QUANTILES):
            qout[j].append(float(values[min(np.searchsorted(cum, q * total), len(cum) - 1)]))
    res = {k: np.reshape(v, shape).tolist() for k, v in out.items()}
    res["count"] = [int(frames)]
    for j, q in enumerate(QUANTILES):
        res[f"q{round(q * 100):02d}"] = np.reshape(qout[j], shape).tolist()
    return res


def _pointmap_stats(acc: dict[str, np.ndarray], scale: float, frames: int) -> dict[str, Any]:
    """Per axis over valid pixels, metres, from the store's per-episode accumulators."""
    n = int(acc["count"].sum())
    if n == 0:
        zeros = [0.0, 0.0, 0.0]
        return {**{k: zeros for k in ("min", "max", "mean", "std")}, "count": [frames]} | {
            f"q{round(q * 100):02d}": zeros for q in QUANTILES
        }
    s = acc["moments"][:, :, 0].sum(axis=0)
    ss = acc["moments"][:, :, 1].sum(axis=0)
    mean = s / n
    std = np.sqrt(np.maximum(ss / n - mean**2, 0.0))
    qs = _hist_quantiles(acc["hist"].sum(axis=0), QUANTILES) / scale
    out = {
        "min": (acc["moments"][:, :, 2].min(axis=0) / scale).tolist(),
        "max": (acc["moments"][:, :, 3].max(axis=0) / scale).tolist(),
        "mean": (mean / scale).tolist(),
        "std": (std / scale).tolist(),
        "count": [int(frames)],
    }
    out.update({f"q{round(q * 100):02d}": qs[:, j].tolist() for j, q in enumerate(QUANTILES)})
    return out


class _HistAcc:
    """Exact per-channel histograms of discrete codes, per episode and in total."""

    def __init__(self, channels: int, bins: int) -> None:
        self.total = np.zeros((channels, bins), np.int64)
        self.episode = np.zeros((channels, bins), np.int64)
        self.frames = 0
        self.episode_frames = 0

    def add(self, codes: np.ndarray, frames: int) -> None:
        """codes: (..., C) integer array."""
        c, b = self.episode.shape
        flat = codes.reshape(-1, c)
        for ch in range(c):
            self.episode[ch] += np.bincount(flat[:, ch], minlength=b)
        self.episode_frames += frames

    def end_episode(self) -> tuple[np.ndarray, int]:
        done = (self.episode, self.episode_frames)
        self.total += self.episode
        self.frames += self.episode_frames
        self.episode = np.zeros_like(self.episode)
        self.episode_frames = 0
        return done


# ----------------------------------------------------------------------------- files
class _Rolling:
    """Chunk / file indices of one kind of file, rolling at a size limit."""

    def __init__(self, limit_mb: int) -> None:
        self.limit = limit_mb * 1024 * 1024
        self.chunk = 0
        self.file = 0

    def advance(self) -> None:
        self.file += 1
        if self.file >= CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0


class _VideoWriter:
    """One video key: frames of many episodes appended to file-NNN.mp4, rolled at the limit."""

    def __init__(self, av: Any, root: Path, key: str, fps: Fraction, size, depth: bool, codec):
        self.av, self.root, self.key, self.fps = av, root, key, fps
        self.height, self.width = size
        self.depth = depth
        self.encoder, self.codec_name, self.pix_fmt, self.options = codec
        self.written: list[tuple[Path, list[int]]] = []  # depth files and their frames' CRCs
        self.files = _Rolling(VIDEO_FILES_SIZE_IN_MB)
        self.container = None
        self.frames_in_file = 0
        self.bytes_in_file = 0

    @property
    def path(self) -> Path:
        rel = VIDEO_PATH.format(
            video_key=self.key, chunk_index=self.files.chunk, file_index=self.files.file
        )
        return self.root / rel

    def _open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = self.av.open(str(self.path), "w")
        self.stream = self.container.add_stream(self.encoder, rate=self.fps)
        self.stream.width, self.stream.height = self.width, self.height
        self.stream.pix_fmt = self.pix_fmt
        self.stream.options = dict(self.options)
        self.stream.time_base = Fraction(1, 1) / self.fps
        self.frames_in_file = 0
        self.bytes_in_file = 0
        self.crcs: list[int] = []

    def _mux(self, packets: Any) -> None:
        for packet in packets:
            self.bytes_in_file += packet.size
            self.container.mux(packet)

    def add_episode(self, frames: np.ndarray) -> tuple[int, int, float, float]:
        """Append an episode's frames; (chunk, file, from_timestamp, to_timestamp)."""
        if self.container is not None and self.bytes_in_file >= self.files.limit:
            self._close()
            self.files.advance()
        if self.container is None:
            self._open()
        start = self.frames_in_file
        fmt = "gray12le" if self.depth else "rgb24"
        for img in frames:
            img = np.ascontiguousarray(img)
            if self.depth:
                self.crcs.append(zlib.crc32(img.tobytes()))
            frame = self.av.VideoFrame.from_ndarray(img, format=fmt)
            frame.pts = self.frames_in_file
            self.frames_in_file += 1
            self._mux(self.stream.encode(frame))
        return (
            self.files.chunk,
            self.files.file,
            float(start / self.fps),
            float(self.frames_in_file / self.fps),
        )

    def _close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode())
            self.container.close()
            self.container = None
            if self.depth:
                self.written.append((self.path, self.crcs))

    def verify_lossless(self) -> None:
        """Decode every depth file written: each frame must give back the codes written."""
        for path, crcs in self.written:
            with self.av.open(str(path)) as container:
                decoded = 0
                for i, frame in enumerate(container.decode(container.streams.video[0])):
                    codes = np.ascontiguousarray(frame.to_ndarray(format="gray12le"))
                    if i >= len(crcs) or zlib.crc32(codes.tobytes()) != crcs[i]:
                        raise ExportError(
                            f"{path.relative_to(self.root)}: frame {i} of the depth video does "
                            f"not decode to the codes written (the {self.codec_name} encoder was "
                            "not lossless; nothing was exported)"
                        )
                    decoded += 1
            if decoded != len(crcs):
                raise ExportError(
                    f"{path.relative_to(self.root)}: {decoded} frames decode, {len(crcs)} were "
                    "written (nothing was exported)"
                )

    def close(self) -> None:
        self._close()

    def info(self) -> dict[str, Any]:
        fps = int(self.fps) if self.fps.denominator == 1 else float(self.fps)
        info: dict[str, Any] = {
            "video.height": self.height,
            "video.width": self.width,
            "video.codec": self.codec_name,
            "video.pix_fmt": self.pix_fmt,
            "video.is_depth_map": self.depth,
            "video.fps": fps,
            "video.channels": 1 if self.depth else 3,
            "has_audio": False,
        }
        opts = self.options
        if self.depth:
            info.update(
                {
                    "is_depth_map": True,
                    "video.depth_min": DEPTH_MIN,
                    "video.depth_max": DEPTH_MAX,
                    "video.shift": DEPTH_SHIFT,
                    "video.use_log": True,
                    **(
                        {
                            "video.preset": "ultrafast",
                            "video.extra_options": {"x265-params": "lossless=1"},
                        }
                        if self.codec_name == "hevc"
                        else {"video.g": 1, "video.extra_options": {"level": 3}}
                    ),
                }
            )
        else:
            info.update({"video.g": int(opts["g"]), "video.crf": int(opts["crf"])})
            if "preset" in opts:
                info["video.preset"] = int(opts["preset"])
        return info


def _pandas_index_metadata(pa: Any, index: str, columns: list[tuple[str, str]]) -> bytes:
    """The schema metadata pandas writes, so `pd.read_parquet` restores `index` as the index."""
    return json.dumps(
        {
            "index_columns": [index],
            "column_indexes": [
                {
                    "name": None,
                    "field_name": None,
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": {"encoding": "UTF-8"},
                }
            ],
            "columns": [
                {
                    "name": name,
                    "field_name": name,
                    "pandas_type": ptype,
                    "numpy_type": "object" if ptype == "unicode" else ptype,
                    "metadata": None,
                }
                for name, ptype in columns
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.3",
        }
    ).encode()


def _fixed_list(pa: Any, arr: np.ndarray, value_type: Any) -> Any:
    """(N, *shape) numpy -> nested fixed-size lists, one row per frame."""
    flat = pa.array(np.ascontiguousarray(arr).reshape(-1), type=value_type)
    out = flat
    for size in reversed(arr.shape[1:]):
        out = pa.FixedSizeListArray.from_arrays(out, int(size))
    return out


def _fixed_type(pa: Any, shape: tuple[int, ...], value_type: Any) -> Any:
    t = value_type
    for size in reversed(shape):
        t = pa.list_(t, int(size))
    return t


# ----------------------------------------------------------------------------- write
def write(plan: ExportPlan, where: Path, report: ExportReport) -> None:
    av, pa, pq = _require()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration otherwise
    av.logging.set_level(av.logging.ERROR)
    codec_name = plan.options.get("video_codec", DEFAULT_VIDEO_CODEC)
    if codec_name not in RGB_CODECS:
        raise ExportError(f"lerobot: video_codec must be one of {sorted(RGB_CODECS)}")
    depth_codec = plan.options.get("depth_codec", "ffv1")
    if depth_codec not in DEPTH_CODECS:
        raise ExportError(f"lerobot: depth_codec must be one of {sorted(DEPTH_CODECS)}")
    with_pointmaps = bool(plan.options.get("pointmaps", False))
    with_depth = True  # the depth map is how the geometry survives without --pointmaps
    store, emb = plan.store, plan.store.embodiment
    fps = Fraction(emb.control_hz).limit_denominator(1000)
    scale = plan.pointmap_scale

    # Train first, then val: info.json's splits are index ranges.
    is_val = plan.is_val()
    order = [i for i, v in enumerate(is_val) if not v] + [i for i, v in enumerate(is_val) if v]
    episodes = [plan.episodes[i] for i in order]
    n_train = int((~is_val).sum())
    report.episodes = list(episodes)
    plan = ExportPlan(
        store, episodes, plan.cameras, plan.progress, plan.val_fraction, plan.split_seed
    )

    # Features.
    features: dict[str, dict[str, Any]] = {}
    videos: dict[str, _VideoWriter] = {}
    for cam in plan.cameras:
        size = plan.camera_size(cam)
        key = f"observation.images.{cam}"
        videos[key] = _VideoWriter(av, where, key, fps, size, False, RGB_CODECS[codec_name])
        if with_depth:
            videos[f"{key}_depth"] = _VideoWriter(
                av, where, f"{key}_depth", fps, size, True, DEPTH_CODECS[depth_codec]
            )
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [emb.state_dim],
        "names": emb.state_names,
    }
    features["action"] = {"dtype": "float32", "shape": [emb.action_dim], "names": emb.action_names}
    for key, vw in videos.items():
        features[key] = {
            "dtype": "video",
            "shape": [vw.height, vw.width, 1 if vw.depth else 3],
            "names": ["height", "width", "channels"],
            "info": None,  # filled in from the writer at the end
        }
    for cam in plan.cameras:
        features[f"observation.intrinsics.{cam}"] = {
            "dtype": "float32",
            "shape": [9],
            "names": INTRINSICS_NAMES,
        }
        if store.has_camera_poses:
            features[f"observation.cam_pose_wrt_base.{cam}"] = {
                "dtype": "float32",
                "shape": [16],
                "names": POSE_NAMES,
            }
        if with_pointmaps:
            h, w = plan.camera_size(cam)
            features[f"observation.pointmap.{cam}"] = {
                "dtype": "float32",
                "shape": [h, w, 3],
                "names": ["height", "width", "xyz"],
            }
            features[f"observation.pointmap_valid.{cam}"] = {
                "dtype": "bool",
                "shape": [h, w],
                "names": ["height", "width"],
            }
    for key, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}

    # Parquet schema of data files (every non-video feature).
    pa_types = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}
    fields = []
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        base = pa_types[ft["dtype"]]
        fields.append(
            pa.field(key, base if ft["shape"] == [1] else _fixed_type(pa, ft["shape"], base))
        )
    schema = pa.schema(fields)

    tasks: dict[str, int] = {}
    data_files = _Rolling(DATA_FILES_SIZE_IN_MB)
    data_writer = None
    data_bytes = 0
    episode_rows: list[dict[str, Any]] = []
    lowdim_all: dict[str, list[np.ndarray]] = {}
    hists = {
        key: _HistAcc(1 if vw.depth else 3, DEPTH_QMAX + 1 if vw.depth else 256)
        for key, vw in videos.items()
    }
    acc = store.pointmap_accumulators() if with_pointmaps else {}
    episode_meta = []
    index = 0
    try:
        for pos, store_index, ep in plan.iter_episodes(NAME):
            t = ep.length
            task = str(ep.meta.get("task") or store.attrs.get("task") or "")
            task_index = tasks.setdefault(task, len(tasks))
            columns: dict[str, np.ndarray] = {
                "observation.state": ep.state.astype(np.float32, copy=False),
                "action": ep.action.astype(np.float32, copy=False),
            }
            video_index: dict[str, tuple[int, int, float, float]] = {}
            for cam, frames in ep.cameras.items():
                key = f"observation.images.{cam}"
                video_index[key] = videos[key].add_episode(frames.rgb)
                hists[key].add(frames.rgb, t)
                z = plan.metres(frames.pointmap[..., 2])
                if with_depth:
                    codes = quantize_depth(z, frames.pointmap_valid)
                    video_index[f"{key}_depth"] = videos[f"{key}_depth"].add_episode(codes)
                    hists[f"{key}_depth"].add(codes[..., None], t)
                columns[f"observation.intrinsics.{cam}"] = frames.per_step_intrinsics().reshape(
                    t, 9
                )
                if frames.cam_pose_wrt_base is not None:
                    columns[f"observation.cam_pose_wrt_base.{cam}"] = np.asarray(
                        frames.cam_pose_wrt_base, dtype=np.float32
                    ).reshape(t, 16)
                if with_pointmaps:
                    columns[f"observation.pointmap.{cam}"] = plan.metres(frames.pointmap)
                    columns[f"observation.pointmap_valid.{cam}"] = frames.pointmap_valid
            columns["timestamp"] = (np.arange(t) / float(fps)).astype(np.float32)
            columns["frame_index"] = np.arange(t, dtype=np.int64)
            columns["episode_index"] = np.full(t, pos, dtype=np.int64)
            columns["index"] = np.arange(index, index + t, dtype=np.int64)
            columns["task_index"] = np.full(t, task_index, dtype=np.int64)

            arrays = []
            for f in schema:
                arr = columns[f.name]
                if pa.types.is_fixed_size_list(f.type):
                    arrays.append(_fixed_list(pa, arr, pa_types[features[f.name]["dtype"]]))
                else:
                    arrays.append(pa.array(arr, type=f.type))
            table = pa.Table.from_arrays(arrays, schema=schema)
            if data_writer is not None and data_bytes >= data_files.limit:
                data_writer.close()
                data_writer = None
                data_files.advance()
            if data_writer is None:
                path = where / DATA_PATH.format(
                    chunk_index=data_files.chunk, file_index=data_files.file
                )
                path.parent.mkdir(parents=True, exist_ok=True)
                data_writer = pq.ParquetWriter(str(path), schema)
                data_bytes = 0
            data_writer.write_table(table)
            data_bytes += table.nbytes

            row: dict[str, Any] = {
                "episode_index": pos,
                "tasks": [task],
                "length": t,
                "data/chunk_index": data_files.chunk,
                "data/file_index": data_files.file,
                "dataset_from_index": index,
                "dataset_to_index": index + t,
            }
            for key, (chunk, file, t0, t1) in video_index.items():
                row[f"videos/{key}/chunk_index"] = chunk
                row[f"videos/{key}/file_index"] = file
                row[f"videos/{key}/from_timestamp"] = t0
                row[f"videos/{key}/to_timestamp"] = t1
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            # Per-episode statistics.
            for key, arr in columns.items():
                if key.startswith(("observation.pointmap.", "observation.pointmap_valid.")):
                    continue
                stats = _vector_stats(arr.reshape(t, -1))
                for name, value in stats.items():
                    row[f"stats/{key}/{name}"] = value
                lowdim_all.setdefault(key, []).append(arr.reshape(t, -1))
            for key, vw in videos.items():
                if key not in video_index:
                    continue
                h, frames_n = hists[key].end_episode()
                values, shape = _hist_values(vw.depth)
                for name, value in _discrete_hist_stats(h, values, frames_n, shape).items():
                    row[f"stats/{key}/{name}"] = value
            if with_pointmaps:
                for cam in plan.cameras:
                    one = {k: v[store_index : store_index + 1] for k, v in acc[cam].items()}
                    for name, value in _pointmap_stats(one, scale, t).items():
                        row[f"stats/observation.pointmap.{cam}/{name}"] = value
                    valid = columns[f"observation.pointmap_valid.{cam}"].reshape(t, -1)
                    frac = valid.mean(axis=1, keepdims=True)
                    for name, value in _vector_stats(frac).items():
                        row[f"stats/observation.pointmap_valid.{cam}/{name}"] = value
                    lowdim_all.setdefault(f"observation.pointmap_valid.{cam}", []).append(frac)
            episode_rows.append(row)
            episode_meta.append(json.loads(json.dumps(ep.meta, default=str)))
            index += t
    finally:
        if data_writer is not None:
            data_writer.close()
        for vw in videos.values():
            vw.close()
    for vw in videos.values():
        vw.verify_lossless()

    # Global statistics.
    stats: dict[str, Any] = {}
    for key, parts in lowdim_all.items():
        stats[key] = _vector_stats(np.concatenate(parts))
    for key, vw in videos.items():
        values, shape = _hist_values(vw.depth)
        stats[key] = _discrete_hist_stats(hists[key].total, values, hists[key].frames, shape)
    if with_pointmaps:
        for cam in plan.cameras:
            sel = {k: v[plan.episodes] for k, v in acc[cam].items()}
            stats[f"observation.pointmap.{cam}"] = _pointmap_stats(sel, scale, plan.steps)

    # Metadata files.
    meta = where / "meta"
    meta.mkdir(exist_ok=True)
    for key, vw in videos.items():
        features[key]["info"] = vw.info()
    n = len(episodes)
    splits = {"train": f"0:{n_train}"}
    if n_train < n:
        splits["val"] = f"{n_train}:{n}"
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": emb.spec.get("robot", emb.name),
        "total_episodes": n,
        "total_frames": int(plan.steps),
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": int(fps) if fps.denominator == 1 else float(fps),
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": features,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(stats, indent=4))
    task_names = list(tasks)
    task_table = pa.table(
        {"task_index": pa.array(list(tasks.values()), pa.int64()), "task": pa.array(task_names)}
    )
    task_table = task_table.replace_schema_metadata(
        {
            b"pandas": _pandas_index_metadata(
                pa, "task", [("task_index", "int64"), ("task", "unicode")]
            )
        }
    )
    pq.write_table(task_table, str(meta / "tasks.parquet"))
    ep_path = where / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), str(ep_path))
    extra = plan.export_attrs(NAME)
    extra["episode_index_to_store_episode"] = [int(i) for i in episodes]
    extra["split"]["note"] = "episodes are ordered train first, then val (info.json splits)"
    extra["depth_encoding"] = {
        "feature": "observation.images.<cam>_depth",
        "depth": "PointMap z in metres",
        "quantization": "12-bit log: code = rint(4095 (log(d + shift) - log(min + shift)) / "
        "(log(max + shift) - log(min + shift)))",
        "depth_min": DEPTH_MIN,
        "depth_max": DEPTH_MAX,
        "shift": DEPTH_SHIFT,
        "invalid": "code 0 (decoded as depth_min by LeRobot's reader); valid pixels have codes >= 1",
        "max_error_m_at_3m": float(depth_error_bound(3.0)),
    }
    extra["intrinsics"] = (
        "observation.intrinsics.<cam>: K row-major (k00 .. k22), pixels, per frame"
    )
    if store.has_camera_poses:
        extra["camera_poses"] = (
            "observation.cam_pose_wrt_base.<cam>: camera-to-base 4x4 row-major (t00 .. t33), "
            "p_base = R p_cam + t, camera axes OpenCV, metres, per frame"
        )
    extra["episode_meta"] = episode_meta
    (where / GEOHAT_EXPORT_PATH).write_text(json.dumps(extra, indent=2))

    # Report.
    for key, ft in features.items():
        if ft["dtype"] == "video":
            nbytes = dir_bytes(where / "videos" / key)
            report.add_key(
                key,
                (plan.steps, *ft["shape"]),
                np.uint16 if videos[key].depth else np.uint8,
                nbytes,
                f"video {ft['info']['video.codec']} {ft['info']['video.pix_fmt']}",
            )
        else:
            report.add_key(
                key, (plan.steps, *ft["shape"]), np.dtype(ft["dtype"]), 0, "data parquet"
            )
    report.add_key(
        "data/*.parquet",
        (plan.steps,),
        None,
        dir_bytes(where / "data"),
        "all frames' non-video features",
    )
    report.add_key("meta", (n,), None, dir_bytes(meta), "info, stats, tasks, episodes")
    report.leave_out(
        "intrinsics",
        "LeRobot has no field for them; written as observation.intrinsics.<cam> (9 floats, K "
        "row-major, per frame)",
    )
    if with_pointmaps:
        report.leave_out(
            "PointMaps",
            "LeRobot has no point-cloud type; written as observation.pointmap.<cam> float32 "
            "metres and observation.pointmap_valid.<cam> (plain parquet features)",
        )
    else:
        report.leave_out(
            "PointMaps",
            "LeRobot has no point-cloud type; kept as the depth map observation.images.<cam>_depth "
            "(z only, 12-bit log-quantized, <= 1.1 mm error within 3 m; x, y follow from the "
            "intrinsics); options pointmaps=True (--pointmaps) writes them as float features",
        )
    report.leave_out(
        "validity",
        "depth code 0 marks invalid pixels (LeRobot decodes it as depth_min 0.01 m)"
        + ("; also observation.pointmap_valid.<cam>" if with_pointmaps else ""),
    )
    report.leave_out(
        "RGB",
        f"lossy video ({RGB_CODECS[codec_name][1]} {RGB_CODECS[codec_name][2]}, crf "
        f"{RGB_CODECS[codec_name][3]['crf']})",
    )
    report.leave_out(
        "episode order",
        "train episodes first, then val (splits are ranges); meta/geohat_export.json maps "
        "episode_index to the store's index",
    )
    report.leave_out(
        "episode metadata, embodiment action kinds / subspaces",
        "no field; in meta/geohat_export.json",
    )


def _hist_values(depth: bool) -> tuple[np.ndarray, tuple[int, ...]]:
    if depth:
        return dequantize_depth(np.arange(DEPTH_QMAX + 1)).astype(np.float64), (1, 1, 1)
    return np.arange(256) / 255.0, (3, 1, 1)


FORMAT = register_format(
    ExportFormat(
        NAME,
        write,
        is_dir=True,
        suffix="",
        description="LeRobot dataset v3.0 (parquet + mp4, written with pyarrow and PyAV)",
    )
)
