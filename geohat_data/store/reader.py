"""Read a geohat zarr store: what is committed, per-episode metadata, episodes and statistics.

A store may hold an uncommitted tail after a crash (array rows past the last episode end, a
trailing zero in `meta/episode_ends`); readers see only whole committed episodes and the next
writer trims the tail.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from geohat_data.embodiment import Embodiment
from geohat_data.episode import CameraFrames, Episode
from geohat_data.store.integrity import (
    StoreError,
    checked_read,
    explain_unopenable,
    is_interrupted_creation,
)
from geohat_data.store.layout import CAMERA_POSE

# 2: stores may hold the optional per-camera arrays of their layout (`cam_pose_wrt_base`);
# format 1 stores (without them) stay readable and appendable.
FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
EPISODE_ENDS = "meta/episode_ends"
EPISODE_META = "meta/episodes"
POINTMAP_ACC = "meta/pointmap_acc"


def committed_episode_count(
    ends: np.ndarray, data_lengths: list[int], meta_lengths: list[int]
) -> int:
    """The number of whole episodes: the longest prefix of `ends` that increases strictly from
    > 0 and whose data and per-episode metadata were written (data first, boundary last)."""
    limit_steps = min(data_lengths) if data_lengths else 0
    limit_eps = min(meta_lengths) if meta_lengths else 0
    n = 0
    prev = 0
    for end in ends.tolist():
        if end <= prev or end > limit_steps or n >= limit_eps:
            break
        prev = end
        n += 1
    return n


def all_arrays(group: zarr.Group, prefix: str = "") -> dict[str, zarr.Array]:
    out: dict[str, zarr.Array] = {}
    for name, member in group.members():
        key = f"{prefix}{name}"
        if isinstance(member, zarr.Array):
            out[key] = member
        else:
            out.update(all_arrays(member, key + "/"))
    return out


class DatasetStore:
    """Read-only view of the committed part of a store."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not (self.path / "zarr.json").is_file():
            if not self.path.exists():
                raise StoreError(f"{self.path}: no such dataset")
            if is_interrupted_creation(self.path):
                raise StoreError(explain_unopenable(self.path, FileNotFoundError("zarr.json")))
            raise StoreError(f"{self.path}: not a zarr store (no zarr.json)")
        try:
            self.refresh()
        except Exception as exc:  # zarr and json raise many types for a damaged store
            raise StoreError(explain_unopenable(self.path, exc)) from exc

    def refresh(self) -> None:
        """Re-read the commit state (another process may be appending)."""
        self.root = zarr.open_group(str(self.path), mode="r", zarr_format=3)
        self.attrs: dict[str, Any] = dict(self.root.attrs)
        fmt = self.attrs.get("geohat_format", {})
        if fmt.get("version") not in READABLE_FORMAT_VERSIONS:
            raise StoreError(
                f"{self.path}: not a geohat dataset of format version "
                f"{' or '.join(map(str, READABLE_FORMAT_VERSIONS))} (root attribute "
                f"geohat_format = {fmt or 'missing'}; a newer geohat-data may read it)"
            )
        self.arrays = all_arrays(self.root["data"])
        ends = checked_read(self.path, self.root[EPISODE_ENDS]).astype(np.int64)
        meta_lengths = [self.root[EPISODE_META].shape[0]] + [
            a.shape[0]
            for k, a in all_arrays(self.root["meta"]).items()
            if k.startswith("pointmap_acc/")
        ]
        n = committed_episode_count(ends, [a.shape[0] for a in self.arrays.values()], meta_lengths)
        self.episode_ends = ends[:n]
        self.raw_episode_ends = ends
        self.__dict__.pop("_meta_cache", None)

    @property
    def num_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.num_episodes else 0

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self.episode_ends])).astype(np.int64)

    @property
    def cameras(self) -> list[str]:
        return list(self.attrs["cameras"].keys())

    @cached_property
    def embodiment(self) -> Embodiment:
        return Embodiment(self.attrs["embodiment"])

    @property
    def has_camera_poses(self) -> bool:
        """True when every camera has its per-step pose in the base frame (`cam_pose_wrt_base`)."""
        return all(f"{cam}/{CAMERA_POSE}" in self.arrays for cam in self.cameras)

    def episode_slice(self, index: int) -> slice:
        if not 0 <= index < self.num_episodes:
            raise IndexError(
                f"{self.path}: episode {index} out of range (0..{self.num_episodes - 1})"
            )
        start = int(self.episode_ends[index - 1]) if index else 0
        return slice(start, int(self.episode_ends[index]))

    @cached_property
    def _meta_cache(self) -> list[dict[str, Any]]:
        n = self.num_episodes
        raw = checked_read(self.path, self.root[EPISODE_META], 0, n) if n else []
        return [json.loads(str(s)) for s in raw]

    def episode_meta(self, index: int) -> dict[str, Any]:
        self.episode_slice(index)
        return self._meta_cache[index]

    def all_episode_meta(self) -> list[dict[str, Any]]:
        return list(self._meta_cache)

    def read(self, key: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Committed rows [start, stop) of `data/<key>`."""
        if key not in self.arrays:
            raise KeyError(f"{self.path}: no array data/{key} (has: {sorted(self.arrays)})")
        stop = self.num_steps if stop is None else min(stop, self.num_steps)
        return checked_read(self.path, self.arrays[key], start, stop)

    def load_episode(self, index: int) -> Episode:
        sl = self.episode_slice(index)
        cams = {
            cam: CameraFrames(
                rgb=self.read(f"{cam}/rgb", sl.start, sl.stop),
                pointmap=self.read(f"{cam}/pointmap", sl.start, sl.stop),
                pointmap_valid=self.read(f"{cam}/pointmap_valid", sl.start, sl.stop),
                intrinsic_cv=self.read(f"{cam}/intrinsic_cv", sl.start, sl.stop),
                cam_pose_wrt_base=(
                    self.read(f"{cam}/{CAMERA_POSE}", sl.start, sl.stop)
                    if self.has_camera_poses
                    else None
                ),
            )
            for cam in self.cameras
        }
        return Episode(
            cameras=cams,
            state=self.read("state", sl.start, sl.stop),
            action=self.read("action", sl.start, sl.stop),
            meta=self.episode_meta(index),
        )

    def pointmap_accumulators(self) -> dict[str, dict[str, np.ndarray]]:
        n = self.num_episodes
        return {
            cam: {
                name: checked_read(self.path, self.root[f"{POINTMAP_ACC}/{cam}/{name}"], 0, n)
                for name in ("count", "moments", "hist")
            }
            for cam in self.cameras
        }

    def stats(self) -> dict[str, Any]:
        """Normalization statistics of the committed episodes (the stored snapshot when it is
        current, else recomputed: cheap, from low-dim arrays and per-episode accumulators)."""
        snap = self.attrs.get("stats")
        if (
            snap
            and snap.get("num_episodes") == self.num_episodes
            and snap.get("num_steps") == self.num_steps
        ):
            return snap
        from geohat_data.store.stats import dataset_stats

        return dataset_stats(
            self.read("state"), self.read("action"), self.pointmap_accumulators(), self.num_episodes
        )

    def stats_current(self) -> bool:
        snap = self.attrs.get("stats") or {}
        return (
            snap.get("num_episodes") == self.num_episodes
            and snap.get("num_steps") == self.num_steps
        )


def open_store(path: str | Path) -> DatasetStore:
    """Open a geohat dataset read-only."""
    return DatasetStore(path)
