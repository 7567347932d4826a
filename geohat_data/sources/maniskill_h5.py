"""ManiSkill RecordEpisode / MS-HAB h5 recordings -> Episodes (streaming).

A recording is `<name>.h5` plus `<name>.json` beside it. The h5 holds one group `traj_<i>` per
episode: `obs/...` with T+1 rows (`agent/qpos`, `agent/qvel`, `extra/<term>`,
`sensor_data/<cam>/{rgb,depth}`, `sensor_param/<cam>/intrinsic_cv`), `actions` (T, A), `success`,
`terminated`, `truncated` (T,), optionally `fail` (T,), `rewards` and `env_states` (T+1 rows). The
json holds `env_info` (env_id, env_kwargs) and `episodes[...]` (episode_id, episode_seed,
reset_kwargs, control_mode, elapsed_steps, ...).

Observation row t pairs with action t, so an episode of T transitions gives T steps (the last
observation row, after the final action, is dropped). MS-HAB files are ~10 GB: each trajectory
is read on its own, and only the rows and datasets the Episode needs.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from geohat_data.config import ConfigError, load_file, resolve_pipeline, validate_against
from geohat_data.embodiment import PRIVILEGED_EXTRA_DIMS, Embodiment, state_names
from geohat_data.episode import CameraFrames, Episode
from geohat_data.geometry import pointmap_from_depth
from geohat_data.robots import fetch

SOURCE_NAME = "maniskill_h5"
DEFAULT_CONFIG = "maniskill_h5"
OPTIONS_SCHEMA = "h5_convert"

# Control modes whose normalized actions each embodiment describes.
_EMBODIMENT_CONTROL_MODE = {"fetch_mshab": "pd_joint_delta_pos"}
# ManiSkill articulation state rows: root pose (p 3, q 4), root linear + angular velocity (6),
# then qpos (dof) and qvel (dof).
_ARTICULATION_STATE_HEAD = 13


class H5ConvertError(ValueError):
    """A recording lacks what the conversion needs; the message names the file and the key."""


# --------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class H5ConvertOptions:
    """Validated conversion options (defaults: `pipelines/convert/maniskill_h5.yaml`)."""

    cameras: dict[str, str]
    state_terms: tuple[str, ...]
    privileged_extras: tuple[str, ...]
    truncate_at_success: bool
    keep_failed: bool
    clip_actions: bool
    zero_head_actions: bool
    head_action_dims: tuple[int, ...]
    image_size: tuple[int, int]
    embodiment: str

    def to_dict(self) -> dict[str, Any]:
        """The options as plain JSON values (stored in every episode's meta)."""
        return {
            "cameras": dict(self.cameras),
            "state_terms": list(self.state_terms),
            "privileged_extras": list(self.privileged_extras),
            "truncate_at_success": self.truncate_at_success,
            "keep_failed": self.keep_failed,
            "clip_actions": self.clip_actions,
            "zero_head_actions": self.zero_head_actions,
            "head_action_dims": list(self.head_action_dims),
            "image_size": list(self.image_size),
            "embodiment": self.embodiment,
        }


def load_options(config: str | Path | None = None, **overrides: Any) -> H5ConvertOptions:
    """Defaults from `config` (a name under `pipelines/convert/` or a path; default
    `maniskill_h5`) with keyword overrides on top. An override of None means "not given" (so a
    CLI can pass every flag); the merged result is validated again, so a misspelt override key
    or a wrong value is an error naming it."""
    path = resolve_pipeline("convert", config or DEFAULT_CONFIG)
    merged = dict(load_file(path, OPTIONS_SCHEMA))
    given = {k: v for k, v in overrides.items() if v is not None}
    for key in ("state_terms", "privileged_extras", "head_action_dims", "image_size"):
        if isinstance(given.get(key), tuple):
            given[key] = list(given[key])
    merged.update(given)
    validate_against(merged, OPTIONS_SCHEMA, f"{path} with overrides {sorted(given)}")
    names = list(merged["cameras"].values())
    if len(set(names)) != len(names):
        raise ConfigError(
            f"{path}: cameras maps two recorded cameras to one name: {merged['cameras']}"
        )
    return H5ConvertOptions(
        cameras=dict(merged["cameras"]),
        state_terms=tuple(merged["state_terms"]),
        privileged_extras=tuple(merged["privileged_extras"]),
        truncate_at_success=bool(merged["truncate_at_success"]),
        keep_failed=bool(merged["keep_failed"]),
        clip_actions=bool(merged["clip_actions"]),
        zero_head_actions=bool(merged["zero_head_actions"]),
        head_action_dims=tuple(int(d) for d in merged["head_action_dims"]),
        image_size=(int(merged["image_size"][0]), int(merged["image_size"][1])),
        embodiment=str(merged["embodiment"]),
    )


# ---------------------------------------------------------------------------------- report
@dataclass
class H5ConvertReport:
    """What happened to each trajectory of one recording."""

    source_file: str
    source_digest: str
    trajectories: int = 0
    converted: int = 0
    skipped_failed: int = 0
    skipped_bad: int = 0
    skipped_existing: int = 0
    steps: int = 0
    actions_clipped: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)
    out_path: str | None = None

    def _skip(self, trajectory: str, kind: str, reason: str) -> None:
        if kind == "failed":
            self.skipped_failed += 1
        elif kind == "bad":
            self.skipped_bad += 1
        else:
            self.skipped_existing += 1
        self.skipped.append({"trajectory": trajectory, "kind": kind, "reason": reason})

    def to_dict(self) -> dict[str, Any]:
        return {
            "source_file": self.source_file,
            "source_digest": self.source_digest,
            "trajectories": self.trajectories,
            "converted": self.converted,
            "skipped_failed": self.skipped_failed,
            "skipped_bad": self.skipped_bad,
            "skipped_existing": self.skipped_existing,
            "steps": self.steps,
            "actions_clipped": self.actions_clipped,
            "skipped": list(self.skipped),
            "out_path": self.out_path,
        }

    def summary(self) -> str:
        lines = [
            f"{self.source_file}: {self.converted} of {self.trajectories} trajectories converted "
            f"({self.steps} steps, {self.actions_clipped} action values clipped); skipped "
            f"{self.skipped_failed} never successful, {self.skipped_bad} bad, "
            f"{self.skipped_existing} already in the store"
        ]
        for item in self.skipped:
            if item["kind"] == "bad":
                lines.append(f"  {item['trajectory']}: {item['reason']}")
        return "\n".join(lines)


# -------------------------------------------------------------------------------- the file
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


def _traj_index(key: str) -> int:
    return int(key[len("traj_") :])


_TRAJ_KEY = re.compile(r"^traj_\d+$")


class H5EpisodeStream:
    """Episodes of one recording, read one trajectory at a time.

    Iterating yields converted Episodes (an Iterator[Episode]); `trajectories()` yields
    (trajectory key, Episode or None) for every trajectory, None where it was skipped. The
    `report` counts what happened so far. `state_names` and `dataset_embodiment()` describe the
    state vectors before any trajectory is read. Use as a context manager or call `close()`.
    """

    def __init__(
        self,
        h5_path: str | Path,
        options: H5ConvertOptions | None = None,
        *,
        task: str | None = None,
        skip_trajectories: Collection[str] = (),
    ) -> None:
        self.path = Path(h5_path).expanduser().resolve()
        self.options = options or load_options()
        self._skip = frozenset(skip_trajectories)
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
        self.task: str = task or self.env_id or self.path.stem
        self._env_kwargs: dict[str, Any] = self.env_info.get("env_kwargs") or {}
        self._episodes_by_id = {
            int(ep["episode_id"]): ep
            for ep in self.sidecar.get("episodes", [])
            if "episode_id" in ep
        }
        self.source_digest = recording_digest(self.path)
        self.embodiment = Embodiment.load(self.options.embodiment)
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise H5ConvertError(f"{self.path}: cannot open as HDF5: {exc}") from exc
        try:
            keys = [k for k in self._file if _TRAJ_KEY.match(k)]
            if not keys:
                raise H5ConvertError(
                    f"{self.path}: no traj_<i> groups (top-level keys: {sorted(self._file)[:10]})"
                )
            self.trajectory_keys: list[str] = sorted(keys, key=_traj_index)
            self._check_control_mode()
            self._check_first_trajectory(self.trajectory_keys[0])
            self.state_names: list[str] = self._state_names(self._file[self.trajectory_keys[0]])
        except BaseException:
            self._file.close()
            raise
        self.report = H5ConvertReport(
            source_file=str(self.path),
            source_digest=self.source_digest,
            trajectories=len(self.trajectory_keys),
        )
        self._episodes = self._converted_only()

    def skip(self, trajectories: Collection[str]) -> None:
        """Also skip these trajectory keys (counted as already converted); call before iterating."""
        self._skip = self._skip | frozenset(trajectories)

    # -------------------------------------------------------------------- description
    @property
    def camera_sizes(self) -> dict[str, dict[str, int]]:
        """Dataset camera name -> {"height", "width"} (what EpisodeWriter wants)."""
        h, w = self.options.image_size
        return {name: {"height": h, "width": w} for name in self.options.cameras.values()}

    def dataset_embodiment(self) -> Embodiment:
        """The configured embodiment with this stream's state names (extras appended)."""
        return self.embodiment.with_state_names(self.state_names)

    def _where(self, key: str, rel: str = "") -> str:
        return f"{self.path}: {key}/{rel}" if rel else f"{self.path}: {key}"

    def _check_control_mode(self) -> None:
        expected = _EMBODIMENT_CONTROL_MODE.get(self.embodiment.name)
        recorded = self._env_kwargs.get("control_mode")
        if recorded is None and self._episodes_by_id:
            recorded = next(iter(self._episodes_by_id.values())).get("control_mode")
        if expected and recorded and recorded != expected:
            raise H5ConvertError(
                f"{self.path}: recorded with control_mode '{recorded}', but embodiment "
                f"'{self.embodiment.name}' describes '{expected}' actions"
            )

    def _state_names(self, group: h5py.Group) -> list[str]:
        try:
            names = state_names(
                self.embodiment, self.options.state_terms, self.options.privileged_extras
            )
        except ValueError as exc:
            raise H5ConvertError(str(exc)) from None
        for term in self.options.privileged_extras:
            ds = self._extra_dataset(group, group.name.strip("/"), term)
            width = int(np.prod(ds.shape[1:], dtype=np.int64))
            if width != PRIVILEGED_EXTRA_DIMS[term]:
                raise H5ConvertError(
                    f"{self.path}: {group.name}/obs/extra/{term} has {width} values per step; "
                    f"the state term has {PRIVILEGED_EXTRA_DIMS[term]}"
                )
        return names

    # ----------------------------------------------------------------------- h5 access
    def _dataset(self, group: h5py.Group, key: str, rel: str, what: str) -> h5py.Dataset:
        node = group.get(rel)
        if isinstance(node, h5py.Dataset):
            return node
        # Name the deepest part of the path that does exist and what it holds, so a wrong
        # camera name or a state-only recording is obvious from the message.
        parts = rel.split("/")
        parent = ""
        for i in range(len(parts) - 1, 0, -1):
            candidate = "/".join(parts[:i])
            if isinstance(group.get(candidate), h5py.Group):
                parent = candidate
                break
        have = sorted(group[parent]) if parent else sorted(group)
        raise H5ConvertError(
            f"{self._where(key, rel)} missing ({what}); {parent or key}/ has {have}"
        )

    def _extra_dataset(self, group: h5py.Group, key: str, term: str) -> h5py.Dataset:
        rel = f"obs/extra/{term}"
        node = group.get(rel)
        if not isinstance(node, h5py.Dataset):
            extra = group.get("obs/extra")
            have = sorted(extra) if isinstance(extra, h5py.Group) else []
            raise H5ConvertError(
                f"{self._where(key, rel)}: privileged extra '{term}' was asked for but is not "
                f"recorded (obs/extra has {have})"
            )
        return node

    def _robot_state_key(self, group: h5py.Group, key: str, dof: int) -> str:
        arts = group.get("env_states/articulations")
        if not isinstance(arts, h5py.Group):
            raise H5ConvertError(
                f"{self._where(key, 'env_states/articulations')} missing: the recording has "
                "neither obs/extra/tcp_pose_wrt_base nor the robot's env states needed to move "
                "obs/extra/tcp_pose into the base frame (record with record_env_state=True)"
            )
        uid = self._env_kwargs.get("robot_uids")
        for name in (uid if isinstance(uid, str) else None, "fetch"):
            if name and name in arts:
                return name
        width = _ARTICULATION_STATE_HEAD + 2 * dof
        fits = [n for n in arts if arts[n].ndim == 2 and arts[n].shape[1] == width]
        if len(fits) != 1:
            raise H5ConvertError(
                f"{self._where(key, 'env_states/articulations')}: cannot tell which of "
                f"{sorted(arts)} is the robot"
            )
        return fits[0]

    # ------------------------------------------------------------------------ reading
    def trajectories(self) -> Iterator[tuple[str, Episode | None]]:
        """(key, Episode or None) for every trajectory in file order; None where skipped."""
        for key in self.trajectory_keys:
            if key in self._skip:
                self.report._skip(key, "existing", "already converted into the store")
                yield key, None
                continue
            episode = self._read(key)
            if episode is not None:
                self.report.converted += 1
                self.report.steps += episode.length
                self.report.actions_clipped += int(episode.meta["actions_clipped"])
            yield key, episode
            # Drop our reference before reading the next trajectory: otherwise two episodes'
            # images and PointMaps are alive at once.
            del episode

    def _converted_only(self) -> Iterator[Episode]:
        for _, episode in self.trajectories():
            if episode is not None:
                yield episode
            del episode

    def __iter__(self) -> H5EpisodeStream:
        return self

    def __next__(self) -> Episode:
        return next(self._episodes)

    def _read(self, key: str) -> Episode | None:
        opts = self.options
        group = self._file[key]
        actions_ds = self._dataset(group, key, "actions", "the recorded actions")
        if actions_ds.ndim != 2:
            raise H5ConvertError(f"{self._where(key, 'actions')} is {actions_ds.shape}, not (T, A)")
        length_orig = int(actions_ds.shape[0])
        if length_orig == 0:
            self.report._skip(key, "bad", "no transitions (actions has 0 rows)")
            return None
        json_ep = self._episodes_by_id.get(_traj_index(key))
        if json_ep is None:
            self.report._skip(
                key, "bad", f"no entry with episode_id {_traj_index(key)} in {self.json_path.name}"
            )
            return None

        # The success flags decide the cut (and a skip) before any image is read.
        success_step: int | None = None
        if "success" in group:
            success = np.asarray(group["success"][:], dtype=bool).reshape(-1)
            if success.shape[0] != length_orig:
                self.report._skip(
                    key, "bad", f"success has {success.shape[0]} rows, actions {length_orig}"
                )
                return None
            hits = np.flatnonzero(success)
            success_step = int(hits[0]) if hits.size else None
        elif opts.truncate_at_success or not opts.keep_failed:
            raise H5ConvertError(
                f"{self._where(key, 'success')} missing: the env defines no success, so "
                "truncate_at_success and dropping failed episodes are impossible (set "
                "truncate_at_success=false, keep_failed=true)"
            )
        if success_step is None and not opts.keep_failed:
            self.report._skip(key, "failed", "never successful")
            return None
        cut = opts.truncate_at_success and success_step is not None
        n = success_step + 1 if cut else length_orig
        obs_rows = length_orig + 1

        def rows(rel: str, what: str) -> h5py.Dataset | None:
            ds = self._dataset(group, key, rel, what)
            if ds.shape[0] != obs_rows:
                self.report._skip(
                    key, "bad", f"{rel} has {ds.shape[0]} rows, expected T+1 = {obs_rows}"
                )
                return None
            return ds

        if not isinstance(group.get("obs"), h5py.Group):
            raise H5ConvertError(
                f"{self._where(key, 'obs')} is not a group: record with a dict obs_mode (e.g. "
                "rgb+depth) and without flattening observation wrappers"
            )

        # ---- state
        parts: list[np.ndarray] = []
        qpos_ds = rows("obs/agent/qpos", "joint positions")
        qvel_ds = rows("obs/agent/qvel", "joint velocities")
        if qpos_ds is None or qvel_ds is None:
            return None
        qpos_full = np.asarray(qpos_ds[:n], dtype=np.float32)
        qvel_full = np.asarray(qvel_ds[:n], dtype=np.float32)
        n_joints = len(self.embodiment.term_names("qpos"))
        qpos = self._drop_virtual(qpos_full, n_joints, key, "obs/agent/qpos")
        qvel = self._drop_virtual(qvel_full, n_joints, key, "obs/agent/qvel")
        tcp_source = None
        for term in opts.state_terms:
            if term == "qpos":
                parts.append(qpos)
            elif term == "qvel":
                parts.append(qvel)
            else:
                tcp, tcp_source = self._tcp_wrt_base(group, key, n, obs_rows, qpos_full)
                if tcp is None:
                    return None
                parts.append(tcp)
        for term in opts.privileged_extras:
            ds = self._extra_dataset(group, key, term)
            if ds.shape[0] != obs_rows:
                self.report._skip(
                    key, "bad", f"obs/extra/{term} has {ds.shape[0]} rows, expected {obs_rows}"
                )
                return None
            parts.append(np.asarray(ds[:n], dtype=np.float32).reshape(n, -1))
        state = np.concatenate(parts, axis=1).astype(np.float32)
        if state.shape[1] != len(self.state_names):
            raise H5ConvertError(
                f"{self._where(key)}: state has {state.shape[1]} dims, the first trajectory "
                f"gave {len(self.state_names)} ({self.state_names})"
            )

        # ---- actions
        action = np.asarray(actions_ds[:n], dtype=np.float32)
        if action.shape[1] != self.embodiment.action_dim:
            raise H5ConvertError(
                f"{self._where(key, 'actions')} has {action.shape[1]} dims, embodiment "
                f"'{self.embodiment.name}' has {self.embodiment.action_dim}"
            )
        for name, arr in (("state", state), ("actions", action)):
            if not np.all(np.isfinite(arr)):
                step = int(np.argwhere(~np.isfinite(arr))[0, 0])
                self.report._skip(key, "bad", f"non-finite {name} at step {step}")
                return None
        clipped = 0
        if opts.clip_actions:
            low, high = (
                float(b) for b in self.embodiment.spec["action"].get("bounds", [-1.0, 1.0])
            )
            clipped = int(np.count_nonzero((action < low) | (action > high)))
            action = np.clip(action, low, high)
        if opts.zero_head_actions:
            bad_dims = [d for d in opts.head_action_dims if d >= action.shape[1]]
            if bad_dims:
                raise H5ConvertError(
                    f"head_action_dims {bad_dims} beyond the {action.shape[1]} action dims"
                )
            action[:, list(opts.head_action_dims)] = 0.0

        # ---- cameras
        cameras: dict[str, CameraFrames] = {}
        for cam_uid, name in opts.cameras.items():
            rgb_ds, depth_ds, k_ds = self._camera_datasets(group, key, cam_uid, name)
            for ds in (rgb_ds, depth_ds):
                if ds.shape[0] != obs_rows:
                    rel = ds.name.split("/", 2)[2]
                    self.report._skip(
                        key, "bad", f"{rel} has {ds.shape[0]} rows, expected T+1 = {obs_rows}"
                    )
                    return None
            rgb = np.asarray(rgb_ds[:n])
            depth = np.asarray(depth_ds[:n])
            if k_ds.shape == (3, 3):
                intrinsic = np.asarray(k_ds[()], dtype=np.float32)
            elif k_ds.shape == (obs_rows, 3, 3):
                intrinsic = np.asarray(k_ds[:n], dtype=np.float32)
            else:
                raise H5ConvertError(
                    f"{self._where(key, k_ds.name.split('/', 2)[2])} is {k_ds.shape}, expected "
                    f"({obs_rows}, 3, 3)"
                )
            pointmap, valid = pointmap_from_depth(depth, intrinsic)
            cameras[name] = CameraFrames(
                rgb=rgb, pointmap=pointmap, pointmap_valid=valid, intrinsic_cv=intrinsic
            )

        meta = {
            "source": SOURCE_NAME,
            "task": self.task,
            "source_file": str(self.path),
            "source_digest": self.source_digest,
            "source_size_bytes": self.path.stat().st_size,
            "trajectory": key,
            "episode_id": json_ep.get("episode_id"),
            "episode_seed": json_ep.get("episode_seed"),
            "reset_kwargs": json_ep.get("reset_kwargs"),
            "control_mode": json_ep.get("control_mode", self._env_kwargs.get("control_mode")),
            "env_id": self.env_id,
            "source_type": self.sidecar.get("source_type"),
            "success_step": success_step,
            "success_once": bool(json_ep.get("success_once", success_step is not None)),
            "original_length": length_orig,
            "truncated_at_success": bool(cut),
            "actions_clipped": clipped,
            "head_actions_zeroed": list(opts.head_action_dims) if opts.zero_head_actions else [],
            "tcp_source": tcp_source,
            "options": opts.to_dict(),
        }
        episode = Episode(cameras=cameras, state=state, action=action, meta=meta)
        episode.check(image_size=opts.image_size)
        return episode

    def _camera_datasets(
        self, group: h5py.Group, key: str, cam_uid: str, name: str
    ) -> tuple[h5py.Dataset, h5py.Dataset, h5py.Dataset]:
        """rgb, depth and intrinsics of a mapped camera, checked from metadata only."""
        what = f"camera '{cam_uid}' -> {name}"
        rgb_ds = self._dataset(group, key, f"obs/sensor_data/{cam_uid}/rgb", what)
        depth_ds = self._dataset(group, key, f"obs/sensor_data/{cam_uid}/depth", what)
        k_ds = self._dataset(group, key, f"obs/sensor_param/{cam_uid}/intrinsic_cv", what)
        size = tuple(rgb_ds.shape[1:3])
        want = self.options.image_size
        if size != want or tuple(depth_ds.shape[1:3]) != want:
            raise H5ConvertError(
                f"{self.path}: camera '{cam_uid}' ({name}) records rgb {size[0]}x{size[1]} / "
                f"depth {depth_ds.shape[1]}x{depth_ds.shape[2]}, the dataset stores "
                f"{want[0]}x{want[1]} (no resizing here: record at that size)"
            )
        if rgb_ds.dtype != np.uint8 or rgb_ds.shape[-1] != 3:
            raise H5ConvertError(
                f"{self._where(key, f'obs/sensor_data/{cam_uid}/rgb')} is {rgb_ds.shape} "
                f"{rgb_ds.dtype}, expected (T+1, H, W, 3) uint8"
            )
        return rgb_ds, depth_ds, k_ds

    def _check_first_trajectory(self, key: str) -> None:
        # Structural problems show up before anything is written (e.g. an empty store created
        # for a file whose camera names are wrong); _read checks every trajectory again.
        group = self._file[key]
        if not isinstance(group.get("obs"), h5py.Group):
            raise H5ConvertError(
                f"{self._where(key, 'obs')} is not a group: record with a dict obs_mode (e.g. "
                "rgb+depth) and without flattening observation wrappers"
            )
        for cam_uid, name in self.options.cameras.items():
            self._camera_datasets(group, key, cam_uid, name)
        actions = self._dataset(group, key, "actions", "the recorded actions")
        if actions.ndim != 2 or actions.shape[1] != self.embodiment.action_dim:
            raise H5ConvertError(
                f"{self._where(key, 'actions')} is {actions.shape}; embodiment "
                f"'{self.embodiment.name}' has {self.embodiment.action_dim} action dims"
            )

    def _drop_virtual(self, q: np.ndarray, n_joints: int, key: str, rel: str) -> np.ndarray:
        if q.shape[1] == n_joints:
            return q
        if q.shape[1] == n_joints + fetch.NUM_VIRTUAL_JOINTS:
            return q[:, fetch.NUM_VIRTUAL_JOINTS :]
        raise H5ConvertError(
            f"{self._where(key, rel)} has {q.shape[1]} joints; embodiment "
            f"'{self.embodiment.name}' has {n_joints} (or {n_joints + 3} with Fetch's virtual "
            f"base joints {list(fetch.VIRTUAL_BASE_JOINTS)})"
        )

    def _tcp_wrt_base(
        self, group: h5py.Group, key: str, n: int, obs_rows: int, qpos_full: np.ndarray
    ) -> tuple[np.ndarray | None, str]:
        """(n, 7) TCP pose in the base frame, recorded (MS-HAB) or derived (ManiSkill envs)."""
        if isinstance(group.get("obs/extra/tcp_pose_wrt_base"), h5py.Dataset):
            ds = group["obs/extra/tcp_pose_wrt_base"]
            if ds.shape[0] != obs_rows:
                self.report._skip(key, "bad", f"obs/extra/tcp_pose_wrt_base has {ds.shape[0]} rows")
                return None, ""
            return np.asarray(ds[:n], dtype=np.float32), "obs/extra/tcp_pose_wrt_base"
        if not isinstance(group.get("obs/extra/tcp_pose"), h5py.Dataset):
            extra = group.get("obs/extra")
            have = sorted(extra) if isinstance(extra, h5py.Group) else []
            raise H5ConvertError(
                f"{self._where(key, 'obs/extra')}: neither tcp_pose_wrt_base nor tcp_pose "
                f"recorded (has {have})"
            )
        if qpos_full.shape[1] != fetch.DOF:
            raise H5ConvertError(
                f"{self._where(key, 'obs/agent/qpos')}: obs/extra/tcp_pose is in the world frame "
                f"and moving it into the base frame needs Fetch's {fetch.DOF} joints "
                f"including the virtual base joints; got {qpos_full.shape[1]}"
            )
        tcp_ds = group["obs/extra/tcp_pose"]
        robot = self._robot_state_key(group, key, fetch.DOF)
        state_ds = group[f"env_states/articulations/{robot}"]
        if tcp_ds.shape[0] != obs_rows or state_ds.shape[0] != obs_rows:
            self.report._skip(
                key,
                "bad",
                f"obs/extra/tcp_pose or env_states/articulations/{robot} row count != {obs_rows}",
            )
            return None, ""
        root_pose = np.asarray(state_ds[:n, :7], dtype=np.float64)
        tcp = fetch.tcp_wrt_base_from_world(np.asarray(tcp_ds[:n]), root_pose, qpos_full)
        return tcp, f"obs/extra/tcp_pose (world) + env_states/articulations/{robot} root pose"

    # ----------------------------------------------------------------------- lifetime
    def close(self) -> None:
        self._episodes.close()
        self._file.close()

    def __enter__(self) -> H5EpisodeStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_h5_episodes(
    h5_path: str | Path,
    options: H5ConvertOptions | None = None,
    *,
    task: str | None = None,
    skip_trajectories: Collection[str] = (),
    **overrides: Any,
) -> H5EpisodeStream:
    """Stream the Episodes of a recording, one trajectory read at a time.

    `options` defaults to `load_options(**overrides)`; `task` (default: the recording's env_id)
    goes into every episode's meta. The returned stream is an iterator of
    Episodes that also carries `.state_names`, `.dataset_embodiment()`, `.camera_sizes` and the
    running `.report` (converted / skipped-failed / skipped-bad counts with reasons).
    """
    if options is None:
        options = load_options(**overrides)
    elif overrides:
        raise TypeError("pass either options or keyword overrides, not both")
    return H5EpisodeStream(h5_path, options, task=task, skip_trajectories=skip_trajectories)


# ----------------------------------------------------------------------------- converting
def convert_h5(
    h5_path: str | Path,
    out_path: str | Path,
    *,
    task: str | None = None,
    progress: bool = True,
    config: str | Path | None = None,
    **overrides: Any,
) -> H5ConvertReport:
    """Convert a recording into the store at `out_path` (created, or appended to).

    Appending resumes: trajectories whose (source_digest, trajectory) an episode of the store
    already records are skipped. `task` defaults to the recording's env_id. Keyword overrides
    replace keys of the conversion config (see `load_options`).
    """
    from tqdm import tqdm

    from geohat_data.store.writer import EpisodeWriter

    options = load_options(config, **overrides)
    with H5EpisodeStream(h5_path, options, task=task) as stream:
        with EpisodeWriter(
            out_path,
            embodiment=stream.dataset_embodiment(),
            cameras=stream.camera_sizes,
            task=stream.task,
            source=SOURCE_NAME,
            attrs={"conversion": {SOURCE_NAME: options.to_dict()}},
        ) as writer:
            done = {
                m.get("trajectory")
                for m in writer.episode_meta()
                if m.get("source") == SOURCE_NAME and m.get("source_digest") == stream.source_digest
            }
            stream.skip(done)
            bar = tqdm(
                stream.trajectories(),
                total=len(stream.trajectory_keys),
                desc=stream.path.name,
                unit="traj",
                disable=not progress,
            )
            for _, episode in bar:
                if episode is not None:
                    writer.append(episode)
                del episode  # not alive while the next trajectory is read
                bar.set_postfix(
                    ok=stream.report.converted,
                    failed=stream.report.skipped_failed,
                    bad=stream.report.skipped_bad,
                    refresh=False,
                )
        stream.report.out_path = str(Path(out_path))
        return stream.report
