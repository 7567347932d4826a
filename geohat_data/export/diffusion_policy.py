"""diffusion_policy's ReplayBuffer layout, in zarr format 2 (what its ReplayBuffer opens):

    data/<cam>_rgb            (N, H, W, 3) uint8, HWC as its image datasets expect
    data/<cam>_pointmap       (N, H, W, 3) float32, metres in the camera's OpenCV frame, 0 invalid
    data/<cam>_pointmap_valid (N, H, W) bool
    data/<cam>_intrinsics     (N, 3, 3) float32, pixels (per step)
    data/<cam>_cam_pose_wrt_base  (N, 4, 4) float32, camera-to-base (where the store has poses)
    data/state                (N, S) float32      attrs: names
    data/action               (N, A) float32      attrs: names, kinds
    meta/episode_ends         (E,) int64, exclusive ends of the episodes concatenated on axis 0

The root attributes `geohat_export` carry the embodiment's names, the camera facts, the store's
train/val split and each episode's metadata (diffusion_policy has no field for any of them).
Arrays are Blosc-zstd compressed (byte shuffle; bit shuffle for masks), chunked on axis 0 to
about 4 MiB, and written chunk-aligned so no chunk is compressed twice.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from geohat_data.export.common import (
    ExportFormat,
    ExportPlan,
    ExportReport,
    dir_bytes,
    register_format,
)

NAME = "diffusion_policy"
CHUNK_BYTES = 4 * 1024 * 1024


def _compressor(dtype: np.dtype) -> numcodecs.Blosc:
    shuffle = numcodecs.Blosc.BITSHUFFLE if dtype == np.bool_ else numcodecs.Blosc.SHUFFLE
    return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=shuffle)


class _ChunkAlignedWriter:
    """Appends rows to a zarr array, writing only whole chunks (the last one at `close`)."""

    def __init__(self, arr: zarr.Array) -> None:
        self.arr = arr
        self.rows = int(arr.chunks[0])
        self.pos = 0
        self.pending: list[np.ndarray] = []
        self.count = 0

    def add(self, rows: np.ndarray) -> None:
        self.pending.append(rows)
        self.count += rows.shape[0]
        if self.count >= self.rows:
            self._write(final=False)

    def _write(self, final: bool) -> None:
        data = self.pending[0] if len(self.pending) == 1 else np.concatenate(self.pending)
        n = data.shape[0] if final else (data.shape[0] // self.rows) * self.rows
        if n:
            self.arr[self.pos : self.pos + n] = data[:n]
            self.pos += n
        rest = data[n:]
        self.pending = [rest] if rest.shape[0] else []
        self.count = rest.shape[0]

    def close(self) -> None:
        if self.count:
            self._write(final=True)


def _json(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def write(plan: ExportPlan, where: Path, report: ExportReport) -> None:
    emb = plan.store.embodiment
    n = plan.steps
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    for cam in plan.cameras:
        h, w = plan.camera_size(cam)
        shapes[f"{cam}_rgb"] = ((h, w, 3), np.dtype(np.uint8))
        shapes[f"{cam}_pointmap"] = ((h, w, 3), np.dtype(np.float32))
        shapes[f"{cam}_pointmap_valid"] = ((h, w), np.dtype(np.bool_))
        shapes[f"{cam}_intrinsics"] = ((3, 3), np.dtype(np.float32))
        if plan.store.has_camera_poses:
            shapes[f"{cam}_cam_pose_wrt_base"] = ((4, 4), np.dtype(np.float32))
    shapes["state"] = ((emb.state_dim,), np.dtype(np.float32))
    shapes["action"] = ((emb.action_dim,), np.dtype(np.float32))

    root = zarr.open_group(str(where), mode="w", zarr_format=2)
    data = root.create_group("data")
    writers: dict[str, _ChunkAlignedWriter] = {}
    for key, (step_shape, dtype) in shapes.items():
        step_bytes = int(np.prod(step_shape)) * dtype.itemsize
        rows = max(1, min(n, CHUNK_BYTES // max(step_bytes, 1)))
        arr = data.create_array(
            key,
            shape=(n, *step_shape),
            chunks=(rows, *step_shape),
            dtype=dtype,
            compressors=_compressor(dtype),
            fill_value=False if dtype == np.bool_ else 0,
        )
        writers[key] = _ChunkAlignedWriter(arr)
    data["state"].attrs["names"] = emb.state_names
    data["action"].attrs.update({"names": emb.action_names, "kinds": emb.action_kinds})

    ends = np.cumsum(plan.lengths).astype(np.int64)
    episode_meta = []
    for _, _, ep in plan.iter_episodes(NAME):
        for cam, frames in ep.cameras.items():
            writers[f"{cam}_rgb"].add(frames.rgb)
            writers[f"{cam}_pointmap"].add(plan.metres(frames.pointmap))
            writers[f"{cam}_pointmap_valid"].add(frames.pointmap_valid)
            writers[f"{cam}_intrinsics"].add(frames.per_step_intrinsics())
            if frames.cam_pose_wrt_base is not None:
                writers[f"{cam}_cam_pose_wrt_base"].add(frames.cam_pose_wrt_base)
        writers["state"].add(ep.state.astype(np.float32, copy=False))
        writers["action"].add(ep.action.astype(np.float32, copy=False))
        episode_meta.append(_json(ep.meta))
    for wr in writers.values():
        wr.close()

    meta = root.create_group("meta")
    ends_arr = meta.create_array(
        "episode_ends",
        shape=ends.shape,
        chunks=ends.shape,
        dtype=np.int64,
        compressors=_compressor(np.dtype(np.int64)),
    )
    ends_arr[:] = ends
    is_val = plan.is_val()
    attrs = plan.export_attrs(NAME)
    attrs["split"]["val_episodes"] = [int(i) for i in np.flatnonzero(is_val)]
    attrs["split"]["note"] = "positions in this export (meta/episode_ends order)"
    attrs["episode_meta"] = episode_meta
    root.attrs["geohat_export"] = attrs

    for key, (step_shape, dtype) in shapes.items():
        report.add_key(f"data/{key}", (n, *step_shape), dtype, dir_bytes(where / "data" / key))
    report.add_key("meta/episode_ends", ends.shape, np.int64, dir_bytes(where / "meta"))
    for cam in plan.cameras:
        report.keys[f"data/{cam}_pointmap"].note = "metres (store scale undone)"
    report.leave_out(
        "intrinsics",
        "diffusion_policy has no field for them; written as data/<cam>_intrinsics (N, 3, 3) "
        "per step",
    )
    report.leave_out(
        "PointMaps",
        "diffusion_policy has no geometry type (its image datasets read the *_rgb keys its "
        "shape_meta names); written as data/<cam>_pointmap float32 in metres and "
        "data/<cam>_pointmap_valid",
    )
    report.leave_out(
        "statistics",
        "diffusion_policy fits its normalizer on the data when training starts; the store's "
        "statistics are not written",
    )
    report.leave_out(
        "train/val split",
        "diffusion_policy draws its own (val_ratio, seed); the store's split is in the root "
        "attrs geohat_export.split.val_episodes",
    )
    report.leave_out(
        "state/action names, episode metadata",
        "no field; in the root attrs geohat_export (and data/state, data/action attrs names)",
    )


FORMAT = register_format(
    ExportFormat(
        NAME,
        write,
        is_dir=True,
        suffix=".zarr",
        description="diffusion_policy ReplayBuffer (zarr format 2: data/<key> + meta/episode_ends)",
    )
)
