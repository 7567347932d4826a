"""Access to one recording: the h5 file and its json sidecar (opened and checked), and each
trajectory's datasets, found by path or named in the error with what the group does hold.

A recording is `<name>.h5` plus `<name>.json` beside it. The h5 holds one group `traj_<i>` per
episode: `obs/...` with T+1 rows (`agent/qpos`, `agent/qvel`, `extra/<term>`,
`sensor_data/<cam>/{rgb,depth}`, `sensor_param/<cam>/intrinsic_cv`), `actions` (T, A), `success`,
`terminated`, `truncated` (T,), optionally `fail` (T,), `rewards` and `env_states` (T+1 rows). The
json holds `env_info` (env_id, env_kwargs) and `episodes[...]` (episode_id, episode_seed,
reset_kwargs, control_mode, elapsed_steps, ...). Only metadata is read here: no dataset's
values but the ones a caller slices.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from geohat_data.embodiment import Embodiment
from geohat_data.robots import fetch
from geohat_data.sources.maniskill_h5.options import H5ConvertOptions

# Control modes whose normalized actions each embodiment describes.
EMBODIMENT_CONTROL_MODE = {"fetch_mshab": fetch.CONTROL_MODE}
# ManiSkill articulation state rows: root pose (p 3, q 4), root linear + angular velocity (6),
# then qpos (dof) and qvel (dof).
ARTICULATION_STATE_HEAD = 13
TRAJ_KEY = re.compile(r"^traj_\d+$")

# (kind, reason): records why a trajectory is skipped ("bad", "failed" or "existing")
Skip = Callable[[str, str], None]


class H5ConvertError(ValueError):
    """A recording lacks what the conversion needs; the message names the file and the key."""


def sidecar_path(h5_path: str | Path) -> Path:
    """The json RecordEpisode writes beside the h5 (same stem)."""
    return Path(h5_path).with_suffix(".json")


def recording_digest(h5_path: str | Path) -> str:
    """A cheap identity of a recording: sha256 of the json sidecar and the h5 size in bytes.

    Hashing a 10 GB h5 would cost minutes per conversion; the sidecar lists every episode
    (ids, seeds, lengths) and changes whenever RecordEpisode adds one. Blind spot: an in-place
    edit of the h5 that keeps its size keeps the digest."""
    h5_path = Path(h5_path)
    sha = hashlib.sha256(sidecar_path(h5_path).read_bytes())
    sha.update(f"\nh5_size_bytes={h5_path.stat().st_size}".encode())
    return "sha256:" + sha.hexdigest()[:16]


def traj_index(key: str) -> int:
    """The episode id of a `traj_<i>` key."""
    return int(key[len("traj_") :])


class H5Recording:
    """One recording: its sidecar, read and checked at construction, and its h5 file, opened by
    `open()` (which lists the trajectories)."""

    def __init__(self, h5_path: Path) -> None:
        self.path = h5_path
        if not self.path.is_file():
            raise H5ConvertError(f"{self.path}: no such file")
        if not h5py.is_hdf5(self.path):
            raise H5ConvertError(f"{self.path}: not an HDF5 file (expected a RecordEpisode .h5)")
        self.json_path = sidecar_path(self.path)
        if not self.json_path.is_file():
            raise H5ConvertError(
                f"{self.path}: no json sidecar {self.json_path.name} beside it (RecordEpisode "
                "writes <name>.h5 and <name>.json; the json holds env_info and the episodes' "
                "seeds and control modes)"
            )
        try:
            self.sidecar: dict[str, Any] = json.loads(self.json_path.read_text())
        except json.JSONDecodeError as exc:
            raise H5ConvertError(f"{self.json_path}: cannot parse: {exc}") from exc
        self.env_info: dict[str, Any] = self.sidecar.get("env_info") or {}
        self.env_id: str | None = self.env_info.get("env_id")
        self.env_kwargs: dict[str, Any] = self.env_info.get("env_kwargs") or {}
        self.episodes_by_id = {
            int(ep["episode_id"]): ep
            for ep in self.sidecar.get("episodes", [])
            if "episode_id" in ep
        }
        self.source_digest = recording_digest(self.path)
        self.trajectory_keys: list[str] = []

    def open(self) -> None:
        """Open the h5 and list its `traj_<i>` groups in index order (at least one)."""
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as exc:
            raise H5ConvertError(f"{self.path}: cannot open as HDF5: {exc}") from exc
        try:
            keys = [k for k in self.file if TRAJ_KEY.match(k)]
            if not keys:
                raise H5ConvertError(
                    f"{self.path}: no traj_<i> groups (top-level keys: {sorted(self.file)[:10]})"
                )
        except BaseException:
            self.file.close()
            raise
        self.trajectory_keys = sorted(keys, key=traj_index)

    def close(self) -> None:
        self.file.close()

    def trajectory(self, key: str) -> Trajectory:
        return Trajectory(self, key, self.file[key])

    def where(self, key: str, rel: str = "") -> str:
        return f"{self.path}: {key}/{rel}" if rel else f"{self.path}: {key}"

    def check_control_mode(self, embodiment: Embodiment) -> None:
        """The recorded control mode is the one whose actions `embodiment` describes."""
        expected = EMBODIMENT_CONTROL_MODE.get(embodiment.name)
        recorded = self.env_kwargs.get("control_mode")
        if recorded is None and self.episodes_by_id:
            recorded = next(iter(self.episodes_by_id.values())).get("control_mode")
        if expected and recorded and recorded != expected:
            raise H5ConvertError(
                f"{self.path}: recorded with control_mode '{recorded}', but embodiment "
                f"'{embodiment.name}' describes '{expected}' actions"
            )


@dataclass
class Trajectory:
    """One `traj_<i>` group of a recording and the datasets an Episode needs from it."""

    recording: H5Recording
    key: str
    group: h5py.Group

    def where(self, rel: str = "") -> str:
        return self.recording.where(self.key, rel)

    def dataset(self, rel: str, what: str) -> h5py.Dataset:
        node = self.group.get(rel)
        if isinstance(node, h5py.Dataset):
            return node
        # Name the deepest part of the path that does exist and what it holds, so a wrong
        # camera name or a state-only recording is obvious from the message.
        group = self.group
        parts = rel.split("/")
        parent = ""
        for i in range(len(parts) - 1, 0, -1):
            candidate = "/".join(parts[:i])
            if isinstance(group.get(candidate), h5py.Group):
                parent = candidate
                break
        have = sorted(group[parent]) if parent else sorted(group)
        raise H5ConvertError(
            f"{self.where(rel)} missing ({what}); {parent or self.key}/ has {have}"
        )

    def rows(self, rel: str, what: str, obs_rows: int, skip: Skip) -> h5py.Dataset | None:
        """The dataset at `rel` if it has one row per observation; else None (skipped)."""
        ds = self.dataset(rel, what)
        if ds.shape[0] != obs_rows:
            skip("bad", f"{rel} has {ds.shape[0]} rows, expected T+1 = {obs_rows}")
            return None
        return ds

    def extra_names(self) -> list[str]:
        """What `obs/extra` records (empty if it is not a group)."""
        extra = self.group.get("obs/extra")
        return sorted(extra) if isinstance(extra, h5py.Group) else []

    def extra_dataset(self, term: str) -> h5py.Dataset:
        rel = f"obs/extra/{term}"
        node = self.group.get(rel)
        if not isinstance(node, h5py.Dataset):
            raise H5ConvertError(
                f"{self.where(rel)}: privileged extra '{term}' was asked for but is not "
                f"recorded (obs/extra has {self.extra_names()})"
            )
        return node

    def robot_state_key(self, dof: int) -> str:
        """The `env_states/articulations` entry of the robot (by uid, or the one of its width)."""
        arts = self.group.get("env_states/articulations")
        if not isinstance(arts, h5py.Group):
            raise H5ConvertError(
                f"{self.where('env_states/articulations')} missing: the recording has "
                "neither obs/extra/tcp_pose_wrt_base nor the robot's env states needed to move "
                "obs/extra/tcp_pose into the base frame (record with record_env_state=True)"
            )
        uid = self.recording.env_kwargs.get("robot_uids")
        for name in (uid if isinstance(uid, str) else None, "fetch"):
            if name and name in arts:
                return name
        width = ARTICULATION_STATE_HEAD + 2 * dof
        fits = [n for n in arts if arts[n].ndim == 2 and arts[n].shape[1] == width]
        if len(fits) != 1:
            raise H5ConvertError(
                f"{self.where('env_states/articulations')}: cannot tell which of "
                f"{sorted(arts)} is the robot"
            )
        return fits[0]

    def require_obs_group(self) -> None:
        if not isinstance(self.group.get("obs"), h5py.Group):
            raise H5ConvertError(
                f"{self.where('obs')} is not a group: record with a dict obs_mode (e.g. "
                "rgb+depth) and without flattening observation wrappers"
            )

    def camera_datasets(
        self, cam_uid: str, name: str, image_size: tuple[int, int]
    ) -> tuple[h5py.Dataset, h5py.Dataset, h5py.Dataset]:
        """rgb, depth and intrinsics of a mapped camera, checked from metadata only."""
        what = f"camera '{cam_uid}' -> {name}"
        rgb_ds = self.dataset(f"obs/sensor_data/{cam_uid}/rgb", what)
        depth_ds = self.dataset(f"obs/sensor_data/{cam_uid}/depth", what)
        k_ds = self.dataset(f"obs/sensor_param/{cam_uid}/intrinsic_cv", what)
        size = tuple(rgb_ds.shape[1:3])
        want = image_size
        if size != want or tuple(depth_ds.shape[1:3]) != want:
            raise H5ConvertError(
                f"{self.recording.path}: camera '{cam_uid}' ({name}) records rgb "
                f"{size[0]}x{size[1]} / depth {depth_ds.shape[1]}x{depth_ds.shape[2]}, the "
                f"dataset stores {want[0]}x{want[1]} (no resizing here: record at that size)"
            )
        if rgb_ds.dtype != np.uint8 or rgb_ds.shape[-1] != 3:
            raise H5ConvertError(
                f"{self.where(f'obs/sensor_data/{cam_uid}/rgb')} is {rgb_ds.shape} "
                f"{rgb_ds.dtype}, expected (T+1, H, W, 3) uint8"
            )
        return rgb_ds, depth_ds, k_ds

    def check_structure(self, options: H5ConvertOptions, embodiment: Embodiment) -> None:
        """What every trajectory needs, from metadata only: a dict obs, the mapped cameras at
        the dataset's image size, actions with the embodiment's dims. Run on the first
        trajectory so structural problems show before anything is written (e.g. an empty store
        created for a file whose camera names are wrong); each trajectory is checked again as
        it is read."""
        self.require_obs_group()
        for cam_uid, name in options.cameras.items():
            self.camera_datasets(cam_uid, name, options.image_size)
        actions = self.dataset("actions", "the recorded actions")
        if actions.ndim != 2 or actions.shape[1] != embodiment.action_dim:
            raise H5ConvertError(
                f"{self.where('actions')} is {actions.shape}; embodiment "
                f"'{embodiment.name}' has {embodiment.action_dim} action dims"
            )
