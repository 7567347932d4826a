"""LeRobot v3.0 datasets -> Episodes (streaming), and into a store (`geohat-data import`).

`LeRobotSource` reads one local dataset: `meta/info.json`, the episodes and tasks tables, and
`meta/geohat_export.json` where this project wrote it. The import map (`pipelines/convert/
lerobot.yaml`, schema `lerobot_map`) says which features are the cameras, the state and the
action, and which embodiment they mean. An Episode is read from the data-parquet rows of its
index range and from the frames of its [from_timestamp, to_timestamp) range in each video (PyAV);
a depth map becomes a PointMap through the intrinsics (`geometry.pointmap_from_depth`), valid
where the depth code is > 0 and the depth within (0, max_depth_m]. Everything the map does not
use is listed in the report, never dropped silently. `import_lerobot` writes the episodes through
EpisodeWriter and resumes an interrupted import (episodes keyed by dataset digest and index).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.config import ConfigError, load_file, resolve_pipeline, validate_against
from geohat_data.embodiment import Embodiment
from geohat_data.episode import CAMERA_NAMES, CameraFrames, Episode
from geohat_data.lerobot_v3 import (
    DEPTH_MAX,
    DEPTH_MIN,
    DEPTH_SHIFT,
    GEOHAT_EXPORT_PATH,
    depth_error_bound,
    dequantize_depth,
    require_av_pyarrow,
)

SOURCE_NAME = "lerobot"
MAP_SCHEMA = "lerobot_map"
DEFAULT_MAP = "lerobot"
# LeRobot's own bookkeeping columns: every dataset has them, they become the store's structure.
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
# Keys of an exported episode's metadata that the writer sets itself.
WRITER_META_KEYS = ("index", "length", "start")


class LeRobotImportError(ValueError):
    """A dataset or map that cannot be imported; the message names the file, feature or key."""


def _require() -> tuple[Any, Any, Any]:
    return require_av_pyarrow("lerobot import", LeRobotImportError)


# ------------------------------------------------------------------------------- the map
def load_map(path: str | Path | None = None) -> dict[str, Any]:
    """The import map: `path` (a name under pipelines/convert/ or a file), schema-checked; the
    keys a user file leaves out come from the default map."""
    default_path = resolve_pipeline("convert", DEFAULT_MAP)
    merged = dict(load_file(default_path, MAP_SCHEMA))
    if path is not None:
        given_path = resolve_pipeline("convert", path)
        given = load_file(given_path)
        if not isinstance(given, dict):
            raise ConfigError(f"{given_path}: an import map is a mapping of keys")
        merged.update(given)
        validate_against(merged, MAP_SCHEMA, str(given_path))
    return merged


# ------------------------------------------------------------------------------- report
@dataclass
class ImportReport:
    """What an import read, wrote and left out."""

    source: str
    digest: str
    embodiment: str = ""
    out: str | None = None
    episodes_total: int = 0
    imported: int = 0
    skipped_existing: int = 0
    steps: int = 0
    used: dict[str, str] = field(default_factory=dict)  # LeRobot feature -> what it became
    left_out: list[tuple[str, str]] = field(default_factory=list)
    depth_beyond_max: int = 0  # coded (valid) depth pixels beyond max_depth_m, made invalid
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    def leave_out(self, what: str, reason: str) -> None:
        self.left_out.append((what, reason))

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["left_out"] = [{"what": w, "why": r} for w, r in self.left_out]
        return out

    def summary(self) -> str:
        lines = [
            f"{self.source}: {self.imported} of {self.episodes_total} episodes imported "
            f"({self.steps} steps) into {self.out} as embodiment '{self.embodiment}'; "
            f"{self.skipped_existing} already in the store"
            + (f"; {self.seconds:.1f} s wall, {self.cpu_seconds:.1f} s CPU" if self.seconds else "")
        ]
        if self.used:
            lines.append("read:")
            lines += [f"  {key}: {what}" for key, what in self.used.items()]
        if self.depth_beyond_max:
            lines.append(
                f"{self.depth_beyond_max} depth pixels beyond max_depth_m were made invalid"
            )
        if self.left_out:
            lines.append("left out:")
            lines += [f"  {what}: {why}" for what, why in self.left_out]
        return "\n".join(lines)


# ------------------------------------------------------------------------------- arrays
def _column_numpy(pa: Any, column: Any, shape: list[int], dtype: str) -> np.ndarray:
    """A parquet column of (nested, fixed-size or variable) lists -> (N, *shape) numpy."""
    arr = column.combine_chunks()
    n = len(arr)
    while isinstance(arr.type, pa.ListType | pa.LargeListType | pa.FixedSizeListType):
        arr = arr.flatten()
    values = arr.to_numpy(zero_copy_only=False)
    dims = [int(s) for s in shape] if list(shape) != [1] else []
    if values.size != n * int(np.prod(dims, dtype=np.int64)):
        raise LeRobotImportError(f"a column of {values.size} values is not {n} x {shape}")
    return values.astype(np.dtype(dtype), copy=False).reshape(n, *dims)


def _feature_names(feature: dict[str, Any]) -> list[str] | None:
    names = feature.get("names")
    if isinstance(names, dict):  # LeRobot v2 datasets: {"motors": [...]}
        lists = [v for v in names.values() if isinstance(v, list)]
        names = lists[0] if len(lists) == 1 else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return None
    return list(names)


def _file_digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------------- video
class _VideoCursor:
    """Frames of one video file, decoded in order; reopened only when asked to go back."""

    def __init__(self, av: Any, path: Path, pix_fmt: str) -> None:
        self.av, self.path, self.pix_fmt = av, path, pix_fmt
        self.container = None
        self._open()

    def _open(self) -> None:
        self.close()
        try:
            self.container = self.av.open(str(self.path))
        except Exception as exc:  # av raises its own error types per cause
            raise LeRobotImportError(f"{self.path}: cannot open the video: {exc}") from None
        stream = self.container.streams.video[0]
        stream.thread_type = "AUTO"
        self._frames = self.container.decode(stream)
        self._pending: Any = None
        self._last_time = -np.inf

    def _next(self) -> Any:
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return frame
        return next(self._frames, None)

    def frames(self, t0: float, t1: float, fps: float) -> np.ndarray:
        """The frames whose timestamps fall in [t0, t1) (to half a frame), stacked."""
        tol = 0.5 / fps
        if self._last_time > t0 - tol:
            self._open()  # an earlier range than the last one read
        out = []
        while True:
            frame = self._next()
            if frame is None:
                break
            ts = float(frame.time)
            if ts < t0 - tol:
                continue
            if ts >= t1 - tol:
                self._pending = frame
                break
            self._last_time = ts
            out.append(frame.to_ndarray(format=self.pix_fmt))
        if not out:
            raise LeRobotImportError(f"{self.path}: no frames between {t0:.3f} s and {t1:.3f} s")
        return np.stack(out)

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = None


# ------------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CameraSource:
    """Which features make one dataset camera."""

    name: str
    rgb: str
    height: int
    width: int
    depth: str | None = None
    pointmap: str | None = None
    pointmap_valid: str | None = None
    intrinsics: str | None = None
    intrinsic_cv: tuple[tuple[float, ...], ...] | None = None
    pose: str | None = None


# ------------------------------------------------------------------------------- source
class LeRobotSource:
    """A local LeRobot v3.0 dataset, read an episode at a time as Episodes.

    `episodes()` yields (LeRobot episode_index, Episode) in the order the store should hold them
    (a dataset this project exported: its store's order; otherwise episode_index order). The
    `report` says which features were read and what was left out. Use as a context manager.
    """

    def __init__(self, root: str | Path, mapping: dict[str, Any] | None = None) -> None:
        self.av, self.pa, self.pq = _require()
        self.root = Path(root).expanduser().resolve()
        self.map = mapping if mapping is not None else load_map()
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise LeRobotImportError(
                f"{self.root}: not a LeRobot dataset (no meta/info.json; a hub dataset must be "
                "downloaded first, e.g. `huggingface-cli download --repo-type dataset REPO "
                "--local-dir DIR`)"
            )
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as exc:
            raise LeRobotImportError(f"{info_path}: not valid JSON: {exc}") from None
        version = str(self.info.get("codebase_version", "?"))
        if not version.startswith("v3."):
            raise LeRobotImportError(
                f"{info_path}: codebase_version {version}; this import reads v3.x datasets "
                "(convert older ones with LeRobot's convert_dataset_v21_to_v30 script)"
            )
        for key in ("fps", "features", "data_path", "total_episodes"):
            if key not in self.info:
                raise LeRobotImportError(f"{info_path}: no '{key}'")
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        geohat_path = self.root / GEOHAT_EXPORT_PATH
        self.geohat: dict[str, Any] = (
            json.loads(geohat_path.read_text()) if geohat_path.is_file() else {}
        )
        self.episode_rows = self._read_episodes()
        self._rows_by_index = {int(r["episode_index"]): r for r in self.episode_rows}
        self.tasks = self._read_tasks()
        meta_files = [info_path, *sorted(self.root.glob("meta/episodes/*/*.parquet"))]
        self.digest = _file_digest(meta_files)
        self.report = ImportReport(
            source=str(self.root), digest=self.digest, episodes_total=len(self.episode_rows)
        )
        self.embodiment = self._embodiment()
        self.report.embodiment = self.embodiment.name
        self.state_index = self._dims("state", self.embodiment.state_names)
        self.action_index = self._dims("action", self.embodiment.action_names)
        self.cameras = self._cameras()
        self.task = self._task()
        self._report_unused()
        self._tables: dict[Path, Any] = {}
        self._videos: dict[str, tuple[Path, _VideoCursor]] = {}

    # ---------------------------------------------------------------- metadata
    def _read_episodes(self) -> list[dict[str, Any]]:
        files = sorted(self.root.glob("meta/episodes/chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotImportError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        rows: list[dict[str, Any]] = []
        for path in files:
            try:
                rows += self.pq.read_table(str(path)).to_pylist()
            except Exception as exc:  # pyarrow's errors differ by cause
                raise LeRobotImportError(f"{path}: cannot read: {exc}") from None
        for key in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
            if rows and key not in rows[0]:
                raise LeRobotImportError(f"{files[0]}: no column '{key}'")
        rows.sort(key=lambda r: int(r["episode_index"]))
        return rows

    def _read_tasks(self) -> dict[int, str]:
        path = self.root / "meta" / "tasks.parquet"
        if not path.is_file():
            return {}
        table = self.pq.read_table(str(path))
        names = table.column_names
        task_col = "task" if "task" in names else "__index_level_0__"
        if task_col not in names or "task_index" not in names:
            return {}
        return {
            int(i): str(t)
            for i, t in zip(
                table.column("task_index").to_pylist(),
                table.column(task_col).to_pylist(),
                strict=True,
            )
        }

    def _feature(self, key: str, what: str) -> dict[str, Any]:
        if key not in self.features:
            known = ", ".join(sorted(self.features))
            raise LeRobotImportError(
                f"{self.root}: no feature '{key}' for {what} in meta/info.json (it has: {known})"
            )
        return self.features[key]

    def _embodiment(self) -> Embodiment:
        name = self.map["embodiment"]
        if name != "auto":
            return Embodiment.load(name)
        if not self.geohat.get("embodiment"):
            raise LeRobotImportError(
                f"{self.root}: the dataset does not say which embodiment it is (no "
                f"{GEOHAT_EXPORT_PATH}); name one in an import map (--map FILE, key "
                "'embodiment': a name under pipelines/embodiments/ or a path)"
            )
        try:
            emb = Embodiment.load(self.geohat["embodiment"])
        except ConfigError as exc:
            raise LeRobotImportError(
                f"{self.root}: {GEOHAT_EXPORT_PATH} names embodiment "
                f"'{self.geohat['embodiment']}', which is not known here ({exc}); name one in "
                "an import map (--map FILE, key 'embodiment')"
            ) from None
        if self.geohat.get("action_names") not in (None, emb.action_names):
            raise LeRobotImportError(
                f"{self.root}: the export's action names differ from embodiment "
                f"'{emb.name}''s; name the embodiment in an import map"
            )
        return emb.with_state_names(list(self.geohat.get("state_names") or emb.state_names))

    def _dims(self, role: str, target: list[str]) -> np.ndarray:
        """Indices into the LeRobot feature's dims giving the embodiment's dims, in order."""
        key = self.map[role]
        ft = self._feature(key, role)
        shape = [int(s) for s in ft.get("shape", [])]
        if len(shape) != 1:
            raise LeRobotImportError(f"{self.root}: feature '{key}' ({role}) has shape {shape}")
        source = _feature_names(ft)
        if source is None:
            if shape[0] != len(target):
                raise LeRobotImportError(
                    f"{self.root}: feature '{key}' has {shape[0]} unnamed dims, embodiment "
                    f"'{self.embodiment.name}' has {len(target)} {role} dims"
                )
            self.report.used[key] = f"{role} (no names: mapped by position)"
            return np.arange(shape[0])
        renamed = [self.map["rename"].get(n, n) for n in source]
        if len(set(renamed)) != len(renamed):
            dup = next(n for n in renamed if renamed.count(n) > 1)
            raise LeRobotImportError(f"{self.root}: two dims of '{key}' are named '{dup}'")
        where = {n: i for i, n in enumerate(renamed)}
        missing = [n for n in target if n not in where]
        if missing:
            raise LeRobotImportError(
                f"{self.root}: embodiment '{self.embodiment.name}' {role} dims "
                f"{missing[:8]}{' ...' if len(missing) > 8 else ''} are not in feature '{key}' "
                f"(its names: {source[:12]}{' ...' if len(source) > 12 else ''}); map them with "
                "'rename' in an import map (--map FILE)"
            )
        index = np.array([where[n] for n in target])
        unused = [source[i] for i in range(len(source)) if i not in set(index.tolist())]
        if unused:
            self.report.leave_out(
                f"{key} dims {unused}", f"not {role} dims of embodiment '{self.embodiment.name}'"
            )
        order = "in order" if np.array_equal(index, np.arange(len(source))) else "reordered"
        self.report.used[key] = f"{role} ({len(target)} dims by name, {order})"
        return index

    def _cameras(self) -> dict[str, CameraSource]:
        spec = self.map["cameras"]
        if spec == "auto":
            spec = {}
            for cam in CAMERA_NAMES:
                key = f"observation.images.{cam}"
                if key not in self.features:
                    continue
                entry: dict[str, Any] = {"rgb": key}
                for role, candidate in (
                    ("depth", f"{key}_depth"),
                    ("pointmap", f"observation.pointmap.{cam}"),
                    ("pointmap_valid", f"observation.pointmap_valid.{cam}"),
                    ("intrinsics", f"observation.intrinsics.{cam}"),
                    ("pose", f"observation.cam_pose_wrt_base.{cam}"),
                ):
                    if candidate in self.features:
                        entry[role] = candidate
                if "intrinsics" not in entry:
                    k = (self.geohat.get("cameras", {}).get(cam) or {}).get("intrinsic_cv")
                    if k is not None:
                        entry["intrinsic_cv"] = k
                spec[cam] = entry
            if not spec:
                raise LeRobotImportError(
                    f"{self.root}: no observation.images.head / observation.images.wrist "
                    "feature; map the dataset's cameras in an import map (--map FILE, key "
                    "'cameras')"
                )
        cams = {}
        for cam, entry in spec.items():
            rgb = self._feature(entry["rgb"], f"camera {cam} rgb")
            if rgb.get("dtype") != "video":
                raise LeRobotImportError(
                    f"{self.root}: feature '{entry['rgb']}' (camera {cam}) is "
                    f"{rgb.get('dtype')!r}; only video features are read"
                )
            h, w = (int(s) for s in rgb["shape"][:2])
            if "pointmap" not in entry and "depth" not in entry:
                raise LeRobotImportError(
                    f"{self.root}: camera {cam} has no depth map or PointMap feature (GeoHAT "
                    "needs the geometry); name one in the import map (cameras.{cam}.depth)"
                )
            if "pointmap" not in entry:
                dft = self._feature(entry["depth"], f"camera {cam} depth")
                dinfo = dft.get("info") or {}
                if dft.get("dtype") != "video" or not (
                    dinfo.get("video.is_depth_map") or dinfo.get("is_depth_map")
                ):
                    raise LeRobotImportError(
                        f"{self.root}: feature '{entry['depth']}' (camera {cam} depth) is not a "
                        "depth-map video (info video.is_depth_map)"
                    )
                if not dinfo.get("video.use_log", True):
                    raise LeRobotImportError(
                        f"{self.root}: feature '{entry['depth']}' uses linear depth "
                        "quantization (video.use_log false), which this import does not read"
                    )
            if "intrinsics" not in entry and "intrinsic_cv" not in entry:
                raise LeRobotImportError(
                    f"{self.root}: no intrinsics for camera {cam} (LeRobot has no field for "
                    f"them); give cameras.{cam}.intrinsic_cv (3x3 K in pixels) or "
                    f"cameras.{cam}.intrinsics (a 9-float feature) in an import map (--map FILE)"
                )
            if "intrinsics" in entry:
                kft = self._feature(entry["intrinsics"], f"camera {cam} intrinsics")
                if [int(s) for s in kft.get("shape", [])] not in ([9], [3, 3]):
                    raise LeRobotImportError(
                        f"{self.root}: feature '{entry['intrinsics']}' is not 9 floats"
                    )
            for role in ("pointmap", "pointmap_valid"):
                if role in entry:
                    self._feature(entry[role], f"camera {cam} {role}")
            if "pose" in entry:
                pft = self._feature(entry["pose"], f"camera {cam} pose")
                if [int(s) for s in pft.get("shape", [])] not in ([16], [4, 4]):
                    raise LeRobotImportError(
                        f"{self.root}: feature '{entry['pose']}' is not 16 floats (a 4x4 pose)"
                    )
            k = entry.get("intrinsic_cv")
            cams[cam] = CameraSource(
                name=cam,
                rgb=entry["rgb"],
                height=h,
                width=w,
                depth=entry.get("depth") if "pointmap" not in entry else None,
                pointmap=entry.get("pointmap"),
                pointmap_valid=entry.get("pointmap_valid"),
                intrinsics=entry.get("intrinsics"),
                intrinsic_cv=tuple(tuple(float(v) for v in row) for row in k) if k else None,
                pose=entry.get("pose"),
            )
            if cams[cam].pose:
                self.report.used[cams[cam].pose] = f"{cam}/cam_pose_wrt_base"
            self.report.used[entry["rgb"]] = f"{cam}/rgb (decoded video)"
            if cams[cam].pointmap:
                self.report.used[cams[cam].pointmap] = f"{cam}/pointmap (metres x scale)"
                if cams[cam].pointmap_valid:
                    self.report.used[cams[cam].pointmap_valid] = f"{cam}/pointmap_valid"
                if entry.get("depth"):
                    self.report.leave_out(
                        entry["depth"], f"the float PointMap feature of {cam} is read instead"
                    )
            else:
                self.report.used[entry["depth"]] = (
                    f"{cam}/pointmap + pointmap_valid (depth map back-projected, valid: code > 0 "
                    f"and depth <= {self.map['max_depth_m']} m)"
                )
            self.report.used[entry.get("intrinsics") or f"map: cameras.{cam}.intrinsic_cv"] = (
                f"{cam}/intrinsic_cv"
            )
        return cams

    def _task(self) -> str:
        if self.map["task"] != "auto":
            return str(self.map["task"])
        return str(self.geohat.get("task") or self.root.name)

    def _report_unused(self) -> None:
        used = set(self.report.used) | set(BOOKKEEPING)
        for key, ft in self.features.items():
            if key not in used and not any(what == key for what, _ in self.report.left_out):
                self.report.leave_out(key, f"{ft.get('dtype')} {ft.get('shape')}: not mapped")
        posed = [c.pose for c in self.cameras.values() if c.pose]
        if posed and not self.camera_poses:
            for key in posed:
                self.report.used.pop(key, None)
                self.report.leave_out(
                    key, "not every camera has a pose feature (a store holds all or none)"
                )
        if abs(self.fps - self.embodiment.control_hz) > 1e-6:
            raise LeRobotImportError(
                f"{self.root}: fps {self.info['fps']} differs from embodiment "
                f"'{self.embodiment.name}''s control_hz {self.embodiment.control_hz} (the import "
                "does not resample); name a matching embodiment in an import map"
            )
        self.report.leave_out(
            "meta/stats.json", "recomputed by the store from the imported episodes"
        )

    # ---------------------------------------------------------------- episodes
    def order(self) -> list[int]:
        """LeRobot episode indices in the order the store gets them."""
        indices = [int(r["episode_index"]) for r in self.episode_rows]
        mapping = self.geohat.get("episode_index_to_store_episode")
        if isinstance(mapping, list) and len(mapping) == len(indices):
            return sorted(indices, key=lambda i: (mapping[i], i))
        return indices

    def row(self, episode_index: int) -> dict[str, Any]:
        if episode_index not in self._rows_by_index:
            raise LeRobotImportError(f"{self.root}: no episode {episode_index}")
        return self._rows_by_index[episode_index]

    def _data_table(self, row: dict[str, Any]) -> Any:
        rel = self.info["data_path"].format(
            chunk_index=int(row.get("data/chunk_index", 0)),
            file_index=int(row.get("data/file_index", 0)),
        )
        path = self.root / rel
        if path not in self._tables:
            if not path.is_file():
                raise LeRobotImportError(f"{path}: missing (episode {row['episode_index']})")
            columns = [self.map["state"], self.map["action"], "index", "episode_index"]
            for cam in self.cameras.values():
                columns += [
                    c for c in (cam.intrinsics, cam.pointmap, cam.pointmap_valid, cam.pose) if c
                ]
            try:
                self._tables = {path: self.pq.read_table(str(path), columns=columns)}
            except Exception as exc:  # pyarrow's errors differ by cause
                raise LeRobotImportError(f"{path}: cannot read: {exc}") from None
        return path, self._tables[path]

    def _video(self, key: str, row: dict[str, Any], pix_fmt: str) -> np.ndarray:
        rel = self.info["video_path"].format(
            video_key=key,
            chunk_index=int(row[f"videos/{key}/chunk_index"]),
            file_index=int(row[f"videos/{key}/file_index"]),
        )
        path = self.root / rel
        held = self._videos.get(key)
        if held is None or held[0] != path:
            if held is not None:
                held[1].close()
            if not path.is_file():
                raise LeRobotImportError(f"{path}: missing (episode {row['episode_index']})")
            self._videos[key] = (path, _VideoCursor(self.av, path, pix_fmt))
        t0 = float(row[f"videos/{key}/from_timestamp"])
        t1 = float(row[f"videos/{key}/to_timestamp"])
        frames = self._videos[key][1].frames(t0, t1, self.fps)
        if frames.shape[0] != int(row["length"]):
            raise LeRobotImportError(
                f"{path}: episode {row['episode_index']} has {row['length']} frames, the video "
                f"holds {frames.shape[0]} between {t0:.3f} s and {t1:.3f} s"
            )
        return frames

    def read(self, episode_index: int) -> Episode:
        """Episode `episode_index` of the dataset."""
        row = self.row(episode_index)
        a, b, t = int(row["dataset_from_index"]), int(row["dataset_to_index"]), int(row["length"])
        path, table = self._data_table(row)
        index = table.column("index").to_numpy()
        lo = int(np.searchsorted(index, a))
        if b - a != t or lo + t > len(index) or index[lo] != a or index[lo + t - 1] != b - 1:
            raise LeRobotImportError(
                f"{path}: rows {a}..{b - 1} of episode {episode_index} are not all there"
            )
        rows = table.slice(lo, t)
        if np.any(rows.column("episode_index").to_numpy() != episode_index):
            raise LeRobotImportError(f"{path}: rows {a}..{b - 1} are not episode {episode_index}")

        def col(key: str) -> np.ndarray:
            ft = self.features[key]
            try:
                return _column_numpy(self.pa, rows.column(key), ft["shape"], ft["dtype"])
            except LeRobotImportError as exc:
                raise LeRobotImportError(f"{path}: feature '{key}': {exc}") from None

        state = col(self.map["state"]).astype(np.float32)[:, self.state_index]
        action = col(self.map["action"]).astype(np.float32)[:, self.action_index]
        scale, max_depth = float(self.map["pointmap_scale"]), float(self.map["max_depth_m"])
        cameras = {}
        for cam in self.cameras.values():
            rgb = self._video(cam.rgb, row, "rgb24")
            if cam.intrinsics:
                k = col(cam.intrinsics).astype(np.float32).reshape(t, 3, 3)
            else:
                k = np.asarray(cam.intrinsic_cv, dtype=np.float32)
            if cam.pointmap:
                pm_m = col(cam.pointmap).astype(np.float32).reshape(t, cam.height, cam.width, 3)
                valid = (
                    col(cam.pointmap_valid).astype(bool).reshape(t, cam.height, cam.width)
                    if cam.pointmap_valid
                    else pm_m[..., 2] > 0
                )
                valid &= np.isfinite(pm_m).all(axis=-1) & (pm_m[..., 2] > 0)
                valid &= pm_m[..., 2] <= max_depth
                pointmap = np.where(valid[..., None], pm_m * np.float32(scale), np.float32(0))
            else:
                pointmap, valid = self._depth_to_pointmap(cam, row, k, scale, max_depth)
            pose = None
            if self.camera_poses:
                pose = col(cam.pose).astype(np.float32).reshape(t, 4, 4)
            cameras[cam.name] = CameraFrames(
                rgb=rgb,
                pointmap=pointmap.astype(np.float32),
                pointmap_valid=valid,
                intrinsic_cv=k,
                cam_pose_wrt_base=pose,
            )
        return Episode(cameras=cameras, state=state, action=action, meta=self._meta(row))

    def _depth_to_pointmap(
        self, cam: CameraSource, row: dict[str, Any], k: np.ndarray, scale: float, max_depth: float
    ) -> tuple[np.ndarray, np.ndarray]:
        from geohat_data.geometry import pointmap_from_depth

        info = self.features[cam.depth].get("info") or {}
        params = (
            float(info.get("video.depth_min", DEPTH_MIN)),
            float(info.get("video.depth_max", DEPTH_MAX)),
            float(info.get("video.shift", DEPTH_SHIFT)),
        )
        codes = self._video(cam.depth, row, "gray12le")
        if codes.ndim == 4:
            codes = codes[..., 0]
        depth_m = dequantize_depth(codes, *params)
        coded = codes > 0
        # A valid depth at max_depth_m may decode up to half a code step above it.
        within = depth_m <= max_depth + float(depth_error_bound(max_depth, *params))
        self.report.depth_beyond_max += int((coded & ~within).sum())
        depth_m = np.where(coded & within, np.minimum(depth_m, np.float32(max_depth)), 0)
        return pointmap_from_depth(
            depth_m.astype(np.float32), k, depth_unit="m", scale=scale, max_depth_m=max_depth
        )

    def _meta(self, row: dict[str, Any]) -> dict[str, Any]:
        i = int(row["episode_index"])
        exported = self.geohat.get("episode_meta")
        meta: dict[str, Any] = {}
        if isinstance(exported, list) and i < len(exported) and isinstance(exported[i], dict):
            meta = {k: v for k, v in exported[i].items() if k not in WRITER_META_KEYS}
        tasks = [str(t) for t in (row.get("tasks") or [])]
        if not tasks and "task_index" in row:
            tasks = [self.tasks.get(int(row["task_index"]), "")]
        meta.setdefault("source", SOURCE_NAME)
        if tasks:
            meta.setdefault("task", tasks[0])
        meta[SOURCE_NAME] = {
            "dataset": str(self.root),
            "digest": self.digest,
            "episode_index": i,
            "tasks": tasks,
        }
        return meta

    def episodes(self, only: list[int] | None = None) -> Iterator[tuple[int, Episode]]:
        """(episode_index, Episode) in store order; `only`: these LeRobot indices."""
        chosen = set(only) if only is not None else None
        for i in self.order():
            if chosen is None or i in chosen:
                yield i, self.read(i)

    @property
    def camera_poses(self) -> bool:
        """Every camera has a pose feature (a store holds poses for all cameras or none)."""
        return all(c.pose for c in self.cameras.values())

    def camera_sizes(self) -> dict[str, dict[str, int]]:
        return {c.name: {"height": c.height, "width": c.width} for c in self.cameras.values()}

    def close(self) -> None:
        for _, cursor in self._videos.values():
            cursor.close()
        self._videos.clear()
        self._tables.clear()

    def __enter__(self) -> LeRobotSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------- importing
def import_lerobot(
    root: str | Path,
    out: str | Path,
    *,
    map_path: str | Path | None = None,
    episodes: list[int] | str | None = None,
    progress: bool = True,
) -> ImportReport:
    """Import the LeRobot v3.0 dataset at `root` into the store at `out` (created, or appended
    to). `map_path`: an import map (default `pipelines/convert/lerobot.yaml`); `episodes`:
    LeRobot episode indices (a list or '0,2-5'). Appending resumes: episodes the store already
    holds from this dataset (same digest and episode_index) are skipped."""
    from tqdm import tqdm

    from geohat_data.export.common import ExportError, parse_episodes
    from geohat_data.store.writer import EpisodeWriter

    wall, cpu = time.perf_counter(), time.process_time()
    mapping = load_map(map_path)
    with LeRobotSource(root, mapping) as src:
        report = src.report
        n = len(src.episode_rows)
        if isinstance(episodes, str):
            try:
                episodes = parse_episodes(episodes, n, str(src.root))
            except ExportError as exc:
                raise LeRobotImportError(str(exc)) from None
        if episodes is not None:
            known = {int(r["episode_index"]) for r in src.episode_rows}
            bad = [i for i in episodes if i not in known]
            if bad:
                raise LeRobotImportError(
                    f"{src.root}: no episode {bad[0]} (episode_index 0..{n - 1})"
                )
        with EpisodeWriter(
            out,
            embodiment=src.embodiment,
            cameras=src.camera_sizes(),
            task=src.task,
            source=SOURCE_NAME,
            attrs={"conversion": {SOURCE_NAME: {"dataset": str(src.root), "map": mapping}}},
            pointmap_scale=float(mapping["pointmap_scale"]),
            max_depth_m=float(mapping["max_depth_m"]),
            camera_poses=src.camera_poses,
        ) as writer:
            done = {
                m[SOURCE_NAME]["episode_index"]
                for m in writer.episode_meta()
                if isinstance(m.get(SOURCE_NAME), dict)
                and m[SOURCE_NAME].get("digest") == src.digest
            }
            todo = [i for i in src.order() if (episodes is None or i in episodes)]
            report.skipped_existing = sum(1 for i in todo if i in done)
            todo = [i for i in todo if i not in done]
            steps = sum(int(src.row(i)["length"]) for i in todo)
            with tqdm(total=steps, unit="step", desc=src.root.name, disable=not progress) as bar:
                for _, episode in src.episodes(todo):
                    writer.append(episode)
                    report.imported += 1
                    report.steps += episode.length
                    bar.update(episode.length)
                    del episode
        report.out = str(out)
    report.seconds = time.perf_counter() - wall
    report.cpu_seconds = time.process_time() - cpu
    return report
