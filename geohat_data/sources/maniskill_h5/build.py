"""One trajectory's h5 datasets -> an Episode: state assembly (joints without Fetch's virtual
base joints, TCP in the base frame, privileged extras), actions (clipped, head zeroed),
cameras (PointMaps from depth) and the episode's meta.

Observation row t pairs with action t, so an episode of T transitions gives T steps (the last
observation row, after the final action, is dropped). Only the rows the Episode keeps are read.
"""

from __future__ import annotations

from collections.abc import Callable

import h5py
import numpy as np

from geohat_data.embodiment import Embodiment, state_names
from geohat_data.episode import CameraFrames, Episode
from geohat_data.geometry import pointmap_from_depth
from geohat_data.pose import camera_pose_wrt_base, pose_to_matrix
from geohat_data.robots import fetch
from geohat_data.sources.maniskill_h5.options import H5ConvertOptions
from geohat_data.sources.maniskill_h5.read import H5ConvertError, Skip, Trajectory, traj_index
from geohat_data.sources.maniskill_h5.truncate import Cut, first_success_cut

SOURCE_NAME = "maniskill_h5"


def dataset_state_names(
    traj: Trajectory, embodiment: Embodiment, options: H5ConvertOptions
) -> list[str]:
    """The state names `options` give: the terms, then each privileged extra recorded in
    `traj` (obs/extra/<extra>, any name) at the width the recording has."""
    widths = {
        extra: int(np.prod(traj.extra_dataset(extra).shape[1:], dtype=np.int64))
        for extra in options.privileged_extras
    }
    try:
        return state_names(
            embodiment, options.state_terms, options.privileged_extras, extra_dims=widths
        )
    except ValueError as exc:
        raise H5ConvertError(str(exc)) from None


def build_episode(
    traj: Trajectory,
    *,
    options: H5ConvertOptions,
    embodiment: Embodiment,
    names: list[str],
    task: str,
    skip: Skip,
) -> Episode | None:
    """The Episode of one trajectory, or None where it is skipped (`skip` says why); what no
    trajectory of the recording could give is an H5ConvertError."""
    rec = traj.recording
    actions_ds = traj.dataset("actions", "the recorded actions")
    if actions_ds.ndim != 2:
        raise H5ConvertError(f"{traj.where('actions')} is {actions_ds.shape}, not (T, A)")
    length_orig = int(actions_ds.shape[0])
    if length_orig == 0:
        skip("bad", "no transitions (actions has 0 rows)")
        return None
    json_ep = rec.episodes_by_id.get(traj_index(traj.key))
    if json_ep is None:
        skip("bad", f"no entry with episode_id {traj_index(traj.key)} in {rec.json_path.name}")
        return None
    # The success flags decide the cut (and a skip) before any image is read.
    cut = first_success_cut(traj, length_orig, options, skip)
    if cut is None:
        return None
    traj.require_obs_group()
    built = _state(traj, cut, embodiment, options, skip)
    if built is None:
        return None
    state, tcp_source = built
    if state.shape[1] != len(names):
        raise H5ConvertError(
            f"{traj.where()}: state has {state.shape[1]} dims, the first trajectory "
            f"gave {len(names)} ({names})"
        )
    action = np.asarray(actions_ds[: cut.steps], dtype=np.float32)
    if action.shape[1] != embodiment.action_dim:
        raise H5ConvertError(
            f"{traj.where('actions')} has {action.shape[1]} dims, embodiment "
            f"'{embodiment.name}' has {embodiment.action_dim}"
        )
    for name, arr in (("state", state), ("actions", action)):
        if not np.all(np.isfinite(arr)):
            step = int(np.argwhere(~np.isfinite(arr))[0, 0])
            skip("bad", f"non-finite {name} at step {step}")
            return None
    action, clipped = _limit_actions(action, embodiment, options)
    cameras = _cameras(traj, cut, options, skip)
    if cameras is None:
        return None
    for name, pose in (_camera_poses(traj, cut.steps, options) or {}).items():
        cameras[name].cam_pose_wrt_base = pose
    meta = {
        "source": SOURCE_NAME,
        "task": task,
        "source_file": str(rec.path),
        "source_digest": rec.source_digest,
        "source_size_bytes": rec.path.stat().st_size,
        "trajectory": traj.key,
        "episode_id": json_ep.get("episode_id"),
        "episode_seed": json_ep.get("episode_seed"),
        "reset_kwargs": json_ep.get("reset_kwargs"),
        "control_mode": json_ep.get("control_mode", rec.env_kwargs.get("control_mode")),
        "env_id": rec.env_id,
        "source_type": rec.sidecar.get("source_type"),
        "success_step": cut.success_step,
        "success_once": bool(json_ep.get("success_once", cut.success_step is not None)),
        "original_length": length_orig,
        "truncated_at_success": cut.truncated,
        "actions_clipped": clipped,
        "head_actions_zeroed": list(options.head_action_dims) if options.zero_head_actions else [],
        "tcp_source": tcp_source,
        "options": options.to_dict(),
    }
    episode = Episode(cameras=cameras, state=state, action=action, meta=meta)
    episode.check(image_size=options.image_size)
    return episode


def _state(
    traj: Trajectory, cut: Cut, embodiment: Embodiment, options: H5ConvertOptions, skip: Skip
) -> tuple[np.ndarray, str | None] | None:
    """(state (n, D) float32 in the order of the state terms then the extras, where the TCP
    came from); None where skipped."""
    n, obs_rows = cut.steps, cut.obs_rows
    parts: list[np.ndarray] = []
    qpos_ds = traj.rows("obs/agent/qpos", "joint positions", obs_rows, skip)
    qvel_ds = traj.rows("obs/agent/qvel", "joint velocities", obs_rows, skip)
    if qpos_ds is None or qvel_ds is None:
        return None
    qpos_full = np.asarray(qpos_ds[:n], dtype=np.float32)
    qvel_full = np.asarray(qvel_ds[:n], dtype=np.float32)
    n_joints = len(embodiment.term_names("qpos"))
    qpos = drop_virtual(qpos_full, n_joints, embodiment, traj.where, "obs/agent/qpos")
    qvel = drop_virtual(qvel_full, n_joints, embodiment, traj.where, "obs/agent/qvel")
    tcp_source = None
    for term in options.state_terms:
        if term == "qpos":
            parts.append(qpos)
        elif term == "qvel":
            parts.append(qvel)
        else:
            tcp, tcp_source = _tcp_wrt_base(traj, n, obs_rows, qpos_full, skip)
            if tcp is None:
                return None
            parts.append(tcp)
    for term in options.privileged_extras:
        ds = traj.extra_dataset(term)
        if ds.shape[0] != obs_rows:
            skip("bad", f"obs/extra/{term} has {ds.shape[0]} rows, expected {obs_rows}")
            return None
        parts.append(np.asarray(ds[:n], dtype=np.float32).reshape(n, -1))
    return np.concatenate(parts, axis=1).astype(np.float32), tcp_source


def drop_virtual(
    q: np.ndarray, n_joints: int, embodiment: Embodiment, where: Callable[[str], str], rel: str
) -> np.ndarray:
    """Joint rows (T, n_joints) without Fetch's virtual base joints, where they are recorded."""
    if q.shape[1] == n_joints:
        return q
    if q.shape[1] == n_joints + fetch.NUM_VIRTUAL_JOINTS:
        return q[:, fetch.NUM_VIRTUAL_JOINTS :]
    raise H5ConvertError(
        f"{where(rel)} has {q.shape[1]} joints; embodiment '{embodiment.name}' has "
        f"{n_joints} (or {n_joints + fetch.NUM_VIRTUAL_JOINTS} with Fetch's virtual base "
        f"joints {list(fetch.VIRTUAL_BASE_JOINTS)})"
    )


def _tcp_wrt_base(
    traj: Trajectory, n: int, obs_rows: int, qpos_full: np.ndarray, skip: Skip
) -> tuple[np.ndarray | None, str]:
    """(n, 7) TCP pose in the base frame, recorded (MS-HAB) or derived (ManiSkill envs)."""
    group = traj.group
    if isinstance(group.get("obs/extra/tcp_pose_wrt_base"), h5py.Dataset):
        ds = group["obs/extra/tcp_pose_wrt_base"]
        if ds.shape[0] != obs_rows:
            skip("bad", f"obs/extra/tcp_pose_wrt_base has {ds.shape[0]} rows")
            return None, ""
        return np.asarray(ds[:n], dtype=np.float32), "obs/extra/tcp_pose_wrt_base"
    if not isinstance(group.get("obs/extra/tcp_pose"), h5py.Dataset):
        raise H5ConvertError(
            f"{traj.where('obs/extra')}: neither tcp_pose_wrt_base nor tcp_pose "
            f"recorded (has {traj.extra_names()})"
        )
    if qpos_full.shape[1] != fetch.DOF:
        raise H5ConvertError(
            f"{traj.where('obs/agent/qpos')}: obs/extra/tcp_pose is in the world frame "
            f"and moving it into the base frame needs Fetch's {fetch.DOF} joints "
            f"including the virtual base joints; got {qpos_full.shape[1]}"
        )
    tcp_ds = group["obs/extra/tcp_pose"]
    robot = traj.robot_state_key(fetch.DOF)
    state_ds = group[f"env_states/articulations/{robot}"]
    if tcp_ds.shape[0] != obs_rows or state_ds.shape[0] != obs_rows:
        skip(
            "bad",
            f"obs/extra/tcp_pose or env_states/articulations/{robot} row count != {obs_rows}",
        )
        return None, ""
    root_pose = np.asarray(state_ds[:n, :7], dtype=np.float64)
    tcp = fetch.tcp_wrt_base_from_world(np.asarray(tcp_ds[:n]), root_pose, qpos_full)
    return tcp, f"obs/extra/tcp_pose (world) + env_states/articulations/{robot} root pose"


def _limit_actions(
    action: np.ndarray, embodiment: Embodiment, options: H5ConvertOptions
) -> tuple[np.ndarray, int]:
    """(actions clipped to the embodiment's bounds and with the head dims zeroed, as `options`
    ask; how many values were clipped)."""
    clipped = 0
    if options.clip_actions:
        low, high = (float(b) for b in embodiment.spec["action"].get("bounds", [-1.0, 1.0]))
        clipped = int(np.count_nonzero((action < low) | (action > high)))
        action = np.clip(action, low, high)
    if options.zero_head_actions:
        bad_dims = [d for d in options.head_action_dims if d >= action.shape[1]]
        if bad_dims:
            raise H5ConvertError(
                f"head_action_dims {bad_dims} beyond the {action.shape[1]} action dims"
            )
        action[:, list(options.head_action_dims)] = 0.0
    return action, clipped


def _cameras(
    traj: Trajectory, cut: Cut, options: H5ConvertOptions, skip: Skip
) -> dict[str, CameraFrames] | None:
    """Each mapped camera's rgb, PointMap and intrinsics over the kept rows; None where
    skipped."""
    n, obs_rows = cut.steps, cut.obs_rows
    cameras: dict[str, CameraFrames] = {}
    for cam_uid, name in options.cameras.items():
        rgb_ds, depth_ds, k_ds = traj.camera_datasets(cam_uid, name, options.image_size)
        for ds in (rgb_ds, depth_ds):
            if ds.shape[0] != obs_rows:
                rel = ds.name.split("/", 2)[2]
                skip("bad", f"{rel} has {ds.shape[0]} rows, expected T+1 = {obs_rows}")
                return None
        rgb = np.asarray(rgb_ds[:n])
        depth = np.asarray(depth_ds[:n])
        if k_ds.shape == (3, 3):
            intrinsic = np.asarray(k_ds[()], dtype=np.float32)
        elif k_ds.shape == (obs_rows, 3, 3):
            intrinsic = np.asarray(k_ds[:n], dtype=np.float32)
        else:
            raise H5ConvertError(
                f"{traj.where(k_ds.name.split('/', 2)[2])} is {k_ds.shape}, expected "
                f"({obs_rows}, 3, 3)"
            )
        pointmap, valid = pointmap_from_depth(depth, intrinsic)
        cameras[name] = CameraFrames(
            rgb=rgb, pointmap=pointmap, pointmap_valid=valid, intrinsic_cv=intrinsic
        )
    return cameras


# ----------------------------------------------------------------------------- camera poses
def _base_pose_dataset(traj: Trajectory) -> str | None:
    """The env-state rows whose root pose, with the virtual base joints of `obs/agent/qpos`,
    give the base pose of each row; None when the recording lacks either (MS-HAB's datasets)."""
    qpos = traj.group.get("obs/agent/qpos")
    if not isinstance(qpos, h5py.Dataset) or qpos.ndim != 2 or qpos.shape[1] != fetch.DOF:
        return None
    try:
        return f"env_states/articulations/{traj.robot_state_key(fetch.DOF)}"
    except H5ConvertError:
        return None


def camera_poses_recorded(traj: Trajectory, options: H5ConvertOptions) -> bool:
    """Whether each mapped camera's pose in the base frame follows from the recording: its
    `obs/sensor_param/<uid>/extrinsic_cv` (world to camera) and the robot's base pose."""
    return _base_pose_dataset(traj) is not None and all(
        isinstance(traj.group.get(f"obs/sensor_param/{uid}/extrinsic_cv"), h5py.Dataset)
        for uid in options.cameras
    )


def _camera_poses(
    traj: Trajectory, n: int, options: H5ConvertOptions
) -> dict[str, np.ndarray] | None:
    """Dataset camera name -> (n, 4, 4) float32 camera-to-base transforms (OpenCV axes)."""
    if not camera_poses_recorded(traj, options):
        return None
    states = traj.group[_base_pose_dataset(traj)]
    root_pose = np.asarray(states[:n, :7], dtype=np.float64)
    qpos_full = np.asarray(traj.group["obs/agent/qpos"][:n], dtype=np.float64)
    base_p, base_q = fetch.base_pose_world(root_pose, qpos_full)
    base = pose_to_matrix(np.concatenate([base_p, base_q], axis=-1))
    poses = {}
    for uid, name in options.cameras.items():
        ext = traj.group[f"obs/sensor_param/{uid}/extrinsic_cv"]
        ext = np.asarray(ext[:n] if ext.ndim == 3 else ext[()], dtype=np.float64)
        poses[name] = camera_pose_wrt_base(ext, base).astype(np.float32)
    return poses
