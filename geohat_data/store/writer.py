"""EpisodeWriter: append whole episodes to a store, crash-safe, one writer at a time.

Commit protocol (zarr-python's LocalStore replaces each file atomically, so every single write
is all-or-nothing; a crash can only stop the sequence between two writes):
  1. data arrays: resize to the new length, write the episode's rows;
  2. per-episode metadata (`meta/episodes`, `meta/pointmap_acc/...`);
  3. the boundary: `meta/episode_ends` grows by one element holding the new end (the commit);
  4. the statistics snapshot in the root attributes (a cache, recomputed on open if stale).
On open, everything past the committed prefix is trimmed, so a store interrupted at any point
holds exactly the episodes whose step 3 finished.

Creation is atomic: the empty store is built in a temporary sibling (`.<name>.creating-*`) and
renamed into place, so a path holds either no store or a complete empty one. Temporary siblings
a killed writer left are removed by the next writer (it holds the lock, so nobody else is
building them), and so is a root group without `data/` left by writers from before.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
import uuid
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from geohat_data import __version__
from geohat_data.config import validate_against
from geohat_data.embodiment import Embodiment
from geohat_data.episode import Episode
from geohat_data.store.chunks import ChunkEncoder, write_rows
from geohat_data.store.integrity import is_interrupted_creation, missing_nodes
from geohat_data.store.layout import (
    CAMERA_POSE,
    DEFAULT_LAYOUT,
    ArraySpec,
    array_specs,
    fixed_scale_limits,
    has_checksum,
    load_layout,
    zarr_codecs,
)
from geohat_data.store.lock import LEGACY_LOCK_NAME, StoreLock
from geohat_data.store.reader import (
    EPISODE_ENDS,
    EPISODE_META,
    FORMAT_VERSION,
    POINTMAP_ACC,
    READABLE_FORMAT_VERSIONS,
    StoreError,
    all_arrays,
    committed_episode_count,
)
from geohat_data.store.stats import POINTMAP_HIST_BINS, dataset_stats, pointmap_accumulator

POINTMAP_SCALE = 0.2
MAX_DEPTH_M = 3.0
_META_CHUNK = 64
# Test hook: `GEOHAT_KILL_AT=<step>[@<n>]` makes the writer SIGKILL itself at the n-th (default
# first) pass of a named step of creation or of the commit protocol (see `_failpoint` calls), so
# tests can stop it deterministically in every window.
KILL_AT_ENV = "GEOHAT_KILL_AT"
_failpoint_passes: dict[str, int] = {}


def _failpoint(step: str) -> None:
    spec = os.environ.get(KILL_AT_ENV)
    if not spec:
        return
    name, _, nth = spec.partition("@")
    if name != step:
        return
    _failpoint_passes[step] = _failpoint_passes.get(step, 0) + 1
    if _failpoint_passes[step] == int(nth or 1):
        os.kill(os.getpid(), signal.SIGKILL)


def store_exists(path: str | Path) -> bool:
    """True when `path` holds a created store (one an EpisodeWriter opens and appends to); False
    for nothing, or for what an interrupted creation left (the writer rebuilds that)."""
    path = Path(path)
    return (path / "zarr.json").is_file() and not is_interrupted_creation(path)


class EpisodeWriter:
    """Append-only writer of one store (a context manager; also `close()`).

    Creating a store needs `embodiment`, `cameras` ({name: {"height": H, "width": W}}), `task`
    and `source`; reopening an existing one checks that any of them given still match.
    `camera_poses=True` creates the per-camera `cam_pose_wrt_base` arrays (every episode must
    then carry each camera's pose); a store without them ignores poses episodes carry (e.g. one
    created before format version 2), with a warning.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        embodiment: Embodiment | None = None,
        cameras: dict[str, dict[str, Any]] | None = None,
        task: str | None = None,
        source: str | None = None,
        attrs: dict[str, Any] | None = None,
        layout: str | dict[str, Any] = DEFAULT_LAYOUT,
        pointmap_scale: float = POINTMAP_SCALE,
        max_depth_m: float = MAX_DEPTH_M,
        camera_poses: bool = False,
    ) -> None:
        self.path = Path(path)
        self._warned_poses = False
        self._lock = StoreLock(self.path).acquire()
        try:
            self._remove_leftovers()
            if store_exists(self.path):
                self._open_existing(embodiment, cameras, task)
            else:
                if embodiment is None or cameras is None or task is None or source is None:
                    raise StoreError(
                        f"{self.path}: creating a store needs embodiment, cameras, task and source"
                    )
                self._create_atomically(
                    embodiment,
                    cameras,
                    task,
                    source,
                    attrs or {},
                    layout,
                    pointmap_scale,
                    max_depth_m,
                    camera_poses,
                )
            self._load_state()
        except BaseException:
            self._lock.release()
            raise

    # ----------------------------------------------------------------- creation / recovery
    def _siblings(self, kind: str) -> list[Path]:
        return list(self.path.absolute().parent.glob(f".{self.path.name}.{kind}-*"))

    def _remove_leftovers(self) -> None:
        """Temporary siblings of killed writers (safe: this writer holds the lock) and the lock
        file earlier writers kept inside the store."""
        for stale in self._siblings("creating") + self._siblings("replaced"):
            shutil.rmtree(stale, ignore_errors=True)
        if self.path.is_dir():
            (self.path / LEGACY_LOCK_NAME).unlink(missing_ok=True)

    def _create_atomically(self, *args: Any) -> None:
        """Build the empty store in a temporary sibling, then rename it into place. An existing
        path must be an empty folder or an interrupted creation (moved aside, then deleted)."""
        reusable = self.path.is_dir() and (
            not any(self.path.iterdir()) or is_interrupted_creation(self.path)
        )
        if self.path.exists() and not reusable:
            what = "a file" if not self.path.is_dir() else "a folder that is not a geohat store"
            raise StoreError(
                f"{self.path}: exists and is {what}; choose another output path or remove it"
            )
        parent = self.path.absolute().parent
        tmp = parent / f".{self.path.name}.creating-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            self._create(tmp, *args)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if self.path.exists():
            # Renamed aside first: a kill while deleting it must not leave half a store here.
            aside = parent / f".{self.path.name}.replaced-{uuid.uuid4().hex[:8]}"
            os.rename(self.path, aside)
            _failpoint("create:moved-aside")
            os.rename(tmp, self.path)
            shutil.rmtree(aside, ignore_errors=True)
        else:
            os.rename(tmp, self.path)
        _failpoint("create:renamed")

    def _create(
        self,
        where: Path,
        embodiment: Embodiment,
        cameras: dict[str, dict[str, Any]],
        task: str,
        source: str,
        attrs: dict[str, Any],
        layout_name: str | dict[str, Any],
        scale: float,
        max_depth_m: float,
        camera_poses: bool = False,
    ) -> None:
        if isinstance(layout_name, dict):  # e.g. copied from another store's attributes
            validate_against(layout_name, "layout", f"layout '{layout_name.get('name', '?')}'")
            layout = layout_name
        else:
            layout = load_layout(layout_name)
        _failpoint("create:folder")
        root = zarr.open_group(str(where), mode="w", zarr_format=3)
        root.attrs.update(
            {
                **attrs,
                "geohat_format": {"version": FORMAT_VERSION, "layout": layout},
                "task": task,
                "source": source,
                "embodiment": embodiment.to_attrs(),
                "control_hz": embodiment.control_hz,
                "cameras": {
                    cam: {
                        "height": int(info["height"]),
                        "width": int(info["width"]),
                        "frame": "opencv (x right, y down, z forward)",
                        "intrinsic_cv": None,
                        "intrinsics_constant": True,
                        **{k: v for k, v in info.items() if k not in ("height", "width")},
                    }
                    for cam, info in cameras.items()
                },
                "pointmap": {
                    "scale": scale,
                    "valid_depth_m": [0.0, max_depth_m],
                    "valid_rule": f"0 < depth_m <= {max_depth_m} and finite",
                    "frame": "camera_opencv",
                    "pixel_center": "x = (u + 0.5 - cx) z / fx, y = (v + 0.5 - cy) z / fy",
                    "invalid_value": 0.0,
                },
                **(
                    {
                        "camera_poses": {
                            "array": f"data/<camera>/{CAMERA_POSE}",
                            "meaning": "camera-to-base transform per step: p_base = R p_cam + t",
                            "camera_axes": "opencv (x right, y down, z forward)",
                            "unit": "m",
                        }
                    }
                    if camera_poses
                    else {}
                ),
                "created": {
                    "by": f"geohat-data {__version__}",
                    "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                },
            }
        )
        _failpoint("create:root")
        checksum = has_checksum(layout)
        data = root.create_group("data")
        optional = (CAMERA_POSE,) if camera_poses else ()
        for spec in array_specs(
            layout, cameras, embodiment.state_dim, embodiment.action_dim, optional
        ).values():
            self._create_array(data, spec, layout["codecs"][spec.codec], checksum)
        _failpoint("create:data")
        # Metadata arrays keep zarr's default compression; a checksummed layout adds crc32c.
        meta_codecs = {"compressors": [ZstdCodec(level=0), Crc32cCodec()]} if checksum else {}
        meta = root.create_group("meta")
        meta.create_array(
            "episode_ends", shape=(0,), chunks=(1024,), dtype="int64", fill_value=0, **meta_codecs
        )
        meta.create_array("episodes", shape=(0,), chunks=(_META_CHUNK,), dtype=str, **meta_codecs)
        for cam in cameras:
            g = meta.require_group(f"pointmap_acc/{cam}")
            g.create_array(
                "count", shape=(0,), chunks=(1024,), dtype="int64", fill_value=0, **meta_codecs
            )
            g.create_array(
                "moments",
                shape=(0, 3, 4),
                chunks=(256, 3, 4),
                dtype="float64",
                fill_value=0,
                **meta_codecs,
            )
            g.create_array(
                "hist",
                shape=(0, 3, POINTMAP_HIST_BINS),
                chunks=(16, 3, POINTMAP_HIST_BINS),
                dtype="int32",
                fill_value=0,
                **meta_codecs,
            )
        empty_acc = {
            "count": np.zeros((0,), np.int64),
            "moments": np.zeros((0, 3, 4)),
            "hist": np.zeros((0, 3, POINTMAP_HIST_BINS), np.int32),
        }
        root.attrs["stats"] = dataset_stats(
            np.zeros((0, embodiment.state_dim), np.float32),
            np.zeros((0, embodiment.action_dim), np.float32),
            {cam: empty_acc for cam in cameras},
            0,
        )
        _failpoint("create:meta")
        if missing_nodes(where):  # the definition of a created store (integrity.CREATED_NODES)
            raise StoreError(f"{where}: creation left out {missing_nodes(where)}")

    @staticmethod
    def _create_array(
        group: zarr.Group, spec: ArraySpec, codec: dict[str, Any], checksum: bool
    ) -> None:
        chunks = (spec.chunk_steps, *spec.step_shape)
        shards = (spec.shard_steps, *spec.step_shape) if spec.shard_steps else None
        parent, _, name = spec.key.rpartition("/")
        target = group.require_group(parent) if parent else group
        target.create_array(
            name,
            shape=(0, *spec.step_shape),
            chunks=chunks,
            shards=shards,
            dtype=spec.dtype,
            fill_value=False if spec.dtype == "bool" else 0,
            **zarr_codecs(codec, spec, checksum),
        )

    def _open_existing(
        self,
        embodiment: Embodiment | None,
        cameras: dict[str, dict[str, Any]] | None,
        task: str | None,
    ) -> None:
        root = zarr.open_group(str(self.path), mode="r+", zarr_format=3)
        fmt = root.attrs.get("geohat_format", {})
        if fmt.get("version") not in READABLE_FORMAT_VERSIONS:
            raise StoreError(
                f"{self.path}: not a geohat store of format version "
                f"{' or '.join(map(str, READABLE_FORMAT_VERSIONS))} (geohat_format = {fmt})"
            )
        attrs = dict(root.attrs)
        if embodiment is not None and attrs["embodiment"] != embodiment.to_attrs():
            raise StoreError(
                f"{self.path}: holds embodiment '{attrs['embodiment'].get('name')}' with other "
                f"state/action dimensions than the '{embodiment.name}' being written"
            )
        if cameras is not None:
            have = {c: (i["height"], i["width"]) for c, i in attrs["cameras"].items()}
            want = {c: (int(i["height"]), int(i["width"])) for c, i in cameras.items()}
            if have != want:
                raise StoreError(f"{self.path}: holds cameras {have}, not {want}")
        if task is not None and attrs.get("task") != task:
            raise StoreError(f"{self.path}: holds task '{attrs.get('task')}', not '{task}'")
        self._recover(root)

    def _recover(self, root: zarr.Group) -> None:
        """Trim everything an interrupted append left past the committed prefix."""
        data = all_arrays(root["data"])
        meta_arrays = {k: a for k, a in all_arrays(root["meta"]).items() if k != "episode_ends"}
        ends_arr = root[EPISODE_ENDS]
        ends = np.asarray(ends_arr[:], dtype=np.int64)
        n = committed_episode_count(
            ends, [a.shape[0] for a in data.values()], [a.shape[0] for a in meta_arrays.values()]
        )
        if ends.shape[0] > n:
            # Zero the stale tail while it is still in bounds, so a later grow can never read an
            # old end back as if it were committed.
            ends_arr[n:] = 0
            ends_arr.resize((n,))
        steps = int(ends[n - 1]) if n else 0
        for arr in data.values():
            if arr.shape[0] != steps:
                arr.resize((steps, *arr.shape[1:]))
        for arr in meta_arrays.values():
            if arr.shape[0] != n:
                arr.resize((n, *arr.shape[1:]))
        for partial in self.path.rglob("*.partial"):
            partial.unlink(missing_ok=True)

    def _load_state(self) -> None:
        self.root = zarr.open_group(str(self.path), mode="r+", zarr_format=3)
        self.attrs = dict(self.root.attrs)
        self.embodiment = Embodiment(self.attrs["embodiment"])
        self.cameras = list(self.attrs["cameras"])
        self.layout = self.attrs["geohat_format"]["layout"]
        self._data = all_arrays(self.root["data"])
        self._encoders = {key: ChunkEncoder.for_array(arr) for key, arr in self._data.items()}
        self._ends_arr = self.root[EPISODE_ENDS]
        self._ends = np.asarray(self._ends_arr[:], dtype=np.int64)
        self._meta_arr = self.root[EPISODE_META]
        self._state = np.asarray(self._data["state"][:], dtype=np.float32)
        self._action = np.asarray(self._data["action"][:], dtype=np.float32)
        self._acc_arrays = {
            cam: {
                name: self.root[f"{POINTMAP_ACC}/{cam}/{name}"]
                for name in ("count", "moments", "hist")
            }
            for cam in self.cameras
        }
        self._acc = {
            cam: {name: np.asarray(arr[:]) for name, arr in arrays.items()}
            for cam, arrays in self._acc_arrays.items()
        }
        self._pointmap_quant = fixed_scale_limits(
            self.layout["codecs"][self.layout["camera_arrays"]["pointmap"]["codec"]]
        )
        snap = self.attrs.get("stats") or {}
        if snap.get("num_episodes") != self.num_episodes or snap.get("num_steps") != self.num_steps:
            self._write_stats()

    # --------------------------------------------------------------------------- appending
    @property
    def num_episodes(self) -> int:
        return int(self._ends.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self._ends[-1]) if self._ends.shape[0] else 0

    def episode_meta(self) -> list[dict[str, Any]]:
        """Metadata of every committed episode (e.g. to skip work already done)."""
        n = self.num_episodes
        return [json.loads(str(s)) for s in self._meta_arr[:n]] if n else []

    def _check(self, ep: Episode) -> dict[str, dict[str, Any]]:
        """Validate an episode against the store; returns its per-camera PointMap accumulators,
        whose single pass also gives the PointMap checks (flags, per-axis valid min / max)."""
        cams = self.attrs["cameras"]
        if set(ep.cameras) != set(cams):
            raise ValueError(
                f"{self.path}: episode has cameras {sorted(ep.cameras)}, store has {sorted(cams)}"
            )
        ep.check(image_size={cam: (cams[cam]["height"], cams[cam]["width"]) for cam in cams})
        if ep.state.shape[1] != self.embodiment.state_dim:
            raise ValueError(
                f"state has {ep.state.shape[1]} dims, embodiment '{self.embodiment.name}' has {self.embodiment.state_dim}"
            )
        if ep.action.shape[1] != self.embodiment.action_dim:
            raise ValueError(
                f"action has {ep.action.shape[1]} dims, embodiment '{self.embodiment.name}' has {self.embodiment.action_dim}"
            )
        accs = {}
        for cam, frames in ep.cameras.items():
            pm, valid = frames.pointmap, frames.pointmap_valid
            acc = pointmap_accumulator(pm, valid)
            if acc["invalid_nonzero"]:
                t = int(np.argwhere(np.any(pm != 0, axis=-1) & ~valid)[0, 0])
                raise ValueError(f"{cam}/pointmap is non-zero at an invalid pixel (step {t})")
            if not acc["finite"]:  # invalid pixels are all zero (checked above)
                raise ValueError(f"{cam}/pointmap has non-finite values")
            if not acc["count"]:
                accs[cam] = acc
                continue
            valid_min, valid_max = acc["moments"][:, 2], acc["moments"][:, 3]
            if valid_min[2] <= 0:
                raise ValueError(f"{cam}/pointmap has a valid point with z <= 0")
            if self._pointmap_quant is not None:
                step, limit = self._pointmap_quant
                reach = float(max(-valid_min.min(), valid_max.max(), 0.0))
                if reach > limit:
                    raise ValueError(
                        f"{cam}/pointmap reaches |{reach:.3f}|, beyond what the layout's "
                        f"quantized storage holds ({limit:.3f}); is the scale applied?"
                    )
                # A valid point must not round to the all-zero "invalid" value.
                if valid_min[2] < step / 2:
                    raise ValueError(
                        f"{cam}/pointmap has a valid point closer than the storage step {step:g}"
                    )
            accs[cam] = acc
        return accs

    def append(self, episode: Episode, extra: dict[str, np.ndarray] | None = None) -> int:
        """Write one whole episode and commit it; returns its index. `extra`: rows of further
        arrays the store holds under `data/` (keyed like `<camera>/<name>`) that the Episode
        record does not carry, e.g. when an edit copies a store array by array."""
        accs = self._check(episode)
        start, length = self.num_steps, episode.length
        stop = start + length
        columns: dict[str, np.ndarray] = {
            "state": episode.state.astype(np.float32, copy=False),
            "action": episode.action.astype(np.float32, copy=False),
        }
        for cam, frames in episode.cameras.items():
            columns[f"{cam}/rgb"] = frames.rgb
            columns[f"{cam}/pointmap"] = frames.pointmap.astype(np.float32, copy=False)
            columns[f"{cam}/pointmap_valid"] = frames.pointmap_valid
            columns[f"{cam}/intrinsic_cv"] = frames.per_step_intrinsics()
            if frames.cam_pose_wrt_base is not None:
                key = f"{cam}/{CAMERA_POSE}"
                if key in self._data:
                    columns[key] = np.asarray(frames.cam_pose_wrt_base, dtype=np.float32)
                elif not self._warned_poses:
                    self._warned_poses = True
                    warnings.warn(
                        f"{self.path}: the store has no camera pose arrays (created without "
                        "them); the episodes' camera poses are not written",
                        stacklevel=2,
                    )
        for key, rows in (extra or {}).items():
            if key not in self._data:
                raise ValueError(f"{self.path}: the store has no array data/{key}")
            if rows.shape[0] != length:
                raise ValueError(f"data/{key} has {rows.shape[0]} rows, the episode {length}")
            columns.setdefault(key, rows)
        # 1. data
        missing = [key for key in self._data if key not in columns]
        if missing:
            raise ValueError(f"{self.path}: episode does not provide data/{missing[0]}")
        try:
            for key, arr in self._data.items():
                arr.resize((stop, *arr.shape[1:]))
                write_rows(arr, self._encoders[key], start, columns[key])
        except BaseException:
            # Chunks past the committed end may now hold this episode's rows.
            for enc in self._encoders.values():
                if enc is not None:
                    enc.forget()
            raise
        _failpoint("append:data")
        # 2. per-episode metadata
        index = self.num_episodes
        meta = {**episode.meta, "index": index, "length": length, "start": start}
        self._meta_arr.resize((index + 1,))
        self._meta_arr[index] = json.dumps(meta, default=_json_default)
        for cam, acc in accs.items():
            for name in ("count", "moments", "hist"):
                target = self._acc_arrays[cam][name]
                target.resize((index + 1, *target.shape[1:]))
                target[index] = acc[name]
        _failpoint("append:meta")
        # 3. commit
        self._ends_arr.resize((index + 1,))
        _failpoint("append:resized-ends")
        self._ends_arr[index] = stop
        _failpoint("append:committed")
        # in-memory bookkeeping, then 4. the statistics snapshot
        self._ends = np.append(self._ends, stop)
        self._state = np.concatenate([self._state, columns["state"]])
        self._action = np.concatenate([self._action, columns["action"]])
        for cam, acc in accs.items():
            for name in ("count", "moments", "hist"):
                self._acc[cam][name] = np.concatenate(
                    [self._acc[cam][name], np.asarray(acc[name])[None]]
                )
        self._update_camera_intrinsics(episode)
        self._write_stats()
        return index

    def _update_camera_intrinsics(self, episode: Episode) -> None:
        cams = self.attrs["cameras"]
        changed = False
        for cam, frames in episode.cameras.items():
            k = frames.per_step_intrinsics()
            info = cams[cam]
            if not info["intrinsics_constant"]:
                continue
            first = np.asarray(info["intrinsic_cv"]) if info["intrinsic_cv"] is not None else k[0]
            if np.allclose(k, first[None], atol=1e-5):
                if info["intrinsic_cv"] is None:
                    info["intrinsic_cv"] = first.astype(float).tolist()
                    changed = True
            else:
                info["intrinsic_cv"] = None
                info["intrinsics_constant"] = False
                changed = True
        if changed:
            self.root.attrs["cameras"] = cams

    def _write_stats(self) -> None:
        stats = dataset_stats(self._state, self._action, self._acc, self.num_episodes)
        self.root.attrs["stats"] = stats
        self.attrs["stats"] = stats

    def set_camera_attr(self, camera: str, key: str, value: Any) -> None:
        """Set a producer's own key of one camera's root attributes (e.g. the bag converter's
        crop_resize); the keys the writer manages are refused."""
        if key in ("height", "width", "frame", "intrinsic_cv", "intrinsics_constant"):
            raise ValueError(f"camera attribute '{key}' is managed by the writer")
        cams = self.attrs["cameras"]
        cams[camera][key] = json.loads(json.dumps(value, default=_json_default))
        self.root.attrs["cameras"] = cams

    def set_attr(self, key: str, value: Any) -> None:
        """Set a root attribute (e.g. a collector's progress record); one atomic metadata write."""
        if key in ("geohat_format", "embodiment", "cameras", "stats", "pointmap"):
            raise ValueError(f"root attribute '{key}' is managed by the writer")
        self.root.attrs[key] = json.loads(json.dumps(value, default=_json_default))
        self.attrs[key] = self.root.attrs[key]

    def close(self) -> None:
        self._lock.release()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"episode metadata value of type {type(obj).__name__} is not JSON-serializable")
