"""A read recording -> its Episodes: the grid's kept steps split into segments at long gaps
(or rejected, per `gap_policy`), one Episode per segment with PointMaps from the chosen depth
frames (and, with TF, camera poses), and the sync report (window, dropped steps, skews, gaps,
per-stream clocks, TF)."""

from __future__ import annotations

from typing import Any

import numpy as np

from geohat_data.episode import CAMERA_NAMES, CameraFrames, Episode
from geohat_data.geometry import MAX_DEPTH_M, POINTMAP_SCALE, pointmap_from_depth
from geohat_data.sources.bags import align, grid
from geohat_data.sources.bags.align import NS
from geohat_data.sources.bags.decode import CameraInfo
from geohat_data.sources.bags.grid import Grid
from geohat_data.sources.bags.images import ImageStream, intrinsics
from geohat_data.sources.bags.reader import BagError, Recording
from geohat_data.sources.bags.streams import LowDim, RecordingStreams, time_lowdim
from geohat_data.sources.bags.topic_map import BagMap

SOURCE_NAME = "ros_bag"


def build_episodes(
    rec: Recording, bag_map: BagMap, digest: str, streams: RecordingStreams
) -> tuple[list[Episode], dict[str, Any]]:
    """Episodes (one per piece between long gaps) and the sync report."""
    spec = bag_map.spec
    images, lowdim, infos = streams.images.streams, streams.lowdim, streams.infos
    time_lowdim(rec.path, bag_map, lowdim)
    cam_k = intrinsics(rec.path, images, infos, streams.info_topics)
    required = [lowdim["arm.state"], lowdim["gripper.state"]]
    if "base.state" in lowdim and spec["base"]["state"].get("required", False):
        required.append(lowdim["base.state"])
    period_ns = bag_map.grid_period_ns
    g = grid.make_grid(rec.path, images, required, period_ns)
    rgb, depth, chosen = grid.images_on_grid(rec.path, images, g, period_ns)
    follow = grid.followers(spec, lowdim)
    state, state_report = grid.state_on_grid(spec, lowdim, g, follow)
    action, action_report = grid.actions_on_grid(rec.path, bag_map, lowdim, g, follow)
    poses: dict[str, np.ndarray] = {}
    tf_report: dict[str, Any] | None = None
    tf_times: dict[str, np.ndarray] = {}
    if bag_map.camera_poses:
        poses, tf_report, tf_times = grid.camera_poses_on_grid(
            rec.path, bag_map, streams, chosen, g
        )
    n = len(bag_map.joint_names)
    assert state.shape[1] == 2 * n + 3 and action.shape[1] == n + 3
    g.require(
        "non-finite state or action",
        np.all(np.isfinite(state), axis=1) & np.all(np.isfinite(action), axis=1),
    )
    parts, short, gaps = _segments(rec, bag_map, g, images, required, tf_times)
    sync = _sync_report(images, lowdim, chosen, g, parts, short, gaps)
    sync.update(actions=action_report, **state_report)
    if tf_report is not None:
        sync["tf"] = tf_report
    cameras_meta = _cameras_meta(images, infos)
    episodes = []
    for i, part in enumerate(parts):
        cams = _cameras(rgb, depth, cam_k, part, poses)
        meta = {
            "source": SOURCE_NAME,
            "source_file": str(rec.path),
            "source_files": [str(p) for p in rec.paths],
            "source_digest": digest,
            "source_size_bytes": rec.size_bytes(),
            "recording": rec.name,
            "storage": rec.storage,
            "segment": i,
            "segments_total": len(parts),
            "start_time_ns": int(g.times[part[0]]),
            "end_time_ns": int(g.times[part[-1]]),
            # Grid time of every step (steps dropped inside the episode leave holes).
            "step_time_ns": g.times[part].tolist(),
            "grid_hz": bag_map.embodiment.control_hz,
            "topic_map": bag_map.name,
            "topics": {role: (v[0] if v else None) for role, v in streams.roles.items()},
            "cameras": cameras_meta,
            **({"tf": _tf_meta(bag_map, tf_report)} if tf_report is not None else {}),
            "sync": {**sync, "segment_steps": int(part.size)},
        }
        ep = Episode(
            cameras=cams,
            state=np.ascontiguousarray(state[part], dtype=np.float32),
            action=np.ascontiguousarray(action[part], dtype=np.float32),
            meta=meta,
        )
        ep.check(image_size=bag_map.image_size)
        episodes.append(ep)
    return episodes, sync


def _cameras_meta(
    images: dict[str, ImageStream], infos: dict[str, list[tuple[int, CameraInfo]]]
) -> dict[str, dict[str, Any]]:
    return {
        cam: {
            **images[f"{cam}.color"].resampler.describe(),
            "source_intrinsic_cv": infos[cam][0][1].matrix.tolist(),
            "distortion_model": infos[cam][0][1].distortion_model,
            # PointMaps use the pinhole K: RealSense colour distortion is small.
            "distortion_ignored": bool(np.any(np.abs(infos[cam][0][1].D) > 0)),
        }
        for cam in CAMERA_NAMES
    }


def _tf_meta(bag_map: BagMap, tf_report: dict[str, Any]) -> dict[str, Any]:
    """Where an episode's camera poses come from: frames, topics and each camera's chain."""
    return {
        "base_frame": tf_report["base_frame"],
        "topics": tf_report["topics"],
        "optical_frames": bag_map.optical_frames(),
        "chains": {cam: c["chain"] for cam, c in tf_report["cameras"].items()},
        "max_gap_s": bag_map.tf["max_gap_s"],
    }


def _cameras(
    rgb: dict[str, np.ndarray],
    depth: dict[str, np.ndarray],
    cam_k: dict[str, np.ndarray],
    part: np.ndarray,
    poses: dict[str, np.ndarray],
) -> dict[str, CameraFrames]:
    """Each camera's frames over the grid steps `part`, with PointMaps from its depth and
    its poses where the map has TF."""
    cams = {}
    for cam in CAMERA_NAMES:
        d = depth[cam][part]
        pm, valid = pointmap_from_depth(
            d,
            cam_k[cam],
            scale=POINTMAP_SCALE,
            max_depth_m=MAX_DEPTH_M,
            depth_unit="mm" if np.issubdtype(d.dtype, np.integer) else "m",
        )
        cams[cam] = CameraFrames(
            rgb=np.ascontiguousarray(rgb[cam][part]),
            pointmap=pm,
            pointmap_valid=valid,
            intrinsic_cv=cam_k[cam],
            cam_pose_wrt_base=(
                np.ascontiguousarray(poses[cam][part], dtype=np.float32) if poses else None
            ),
        )
    return cams


def _segments(
    rec: Recording,
    bag_map: BagMap,
    g: Grid,
    images: dict[str, ImageStream],
    required: list[LowDim],
    tf_times: dict[str, np.ndarray],
) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, Any]]:
    """(pieces kept, pieces too short, stream gaps): kept steps split at long gaps."""
    spec = bag_map.spec
    max_gap_ns = int(bag_map.t("max_gap_s", 0.5) * NS)
    min_steps = int(spec["time"]["min_episode_steps"])
    parts = align.segments(g.times, g.keep, max_gap_ns)
    gaps = _gaps(images, required, tf_times, g.start_ns, g.end_ns, max_gap_ns)
    if spec["time"]["gap_policy"] == "reject" and len(parts) > 1:
        where = "; ".join(
            f"{(g.times[a[-1]] - g.start_ns) / NS:.2f}..{(g.times[b[0]] - g.start_ns) / NS:.2f} s"
            for a, b in zip(parts[:-1], parts[1:], strict=True)
        )
        raise BagError(
            rec.path,
            f"gaps longer than max_gap_s {bag_map.t('max_gap_s', 0.5)} s without usable data "
            f"at {where} (gap_policy: reject); stream gaps: {gaps}",
        )
    short = [p for p in parts if p.size < min_steps]
    parts = [p for p in parts if p.size >= min_steps]
    if not parts:
        raise BagError(
            rec.path,
            f"no stretch of at least {min_steps} usable steps ({int(g.keep.sum())} of "
            f"{len(g.times)} grid steps usable; dropped: {g.dropped}; stream gaps: {gaps})",
        )
    return parts, short, gaps


def _gaps(
    images: dict[str, ImageStream],
    required: list[LowDim],
    tf_times: dict[str, np.ndarray],
    start_ns: int,
    end_ns: int,
    max_gap_ns: int,
) -> dict[str, list[dict[str, float]]]:
    """Per required stream (and dynamic TF edge of the camera poses), its intervals without
    messages longer than max_gap_ns."""
    out: dict[str, list[dict[str, float]]] = {}
    streams = [(st.topic, np.asarray(st.times)) for st in images.values()]
    streams += [(ld.topic, ld.times) for ld in required]
    streams += list(tf_times.items())
    for topic, times in streams:
        gaps = align.find_gaps(times, start_ns, end_ns, max_gap_ns)
        if gaps:
            out[topic] = gaps
    return out


def _stats_ms(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {}
    return {
        "mean_abs": round(float(np.mean(np.abs(x))) / 1e6, 3),
        "max_abs": round(float(np.max(np.abs(x))) / 1e6, 3),
    }


def _sync_report(
    images: dict[str, ImageStream],
    lowdim: dict[str, LowDim],
    chosen: dict[str, np.ndarray],
    g: Grid,
    parts: list[np.ndarray],
    short: list[np.ndarray],
    gaps: dict[str, Any],
) -> dict[str, Any]:
    k = g.keep
    streams: dict[str, Any] = {}
    for role, st in images.items():
        fit = st.clock.fit
        streams[role] = {
            "topic": st.topic,
            "messages": st.count,
            "decoded": st.decoded,
            "rate_hz": round(NS / fit.period_ns, 3) if fit.period_ns else None,
            "dropped_frames": align.dropped_frames(np.asarray(st.times), fit.period_ns),
            "clock": fit.to_dict(),
            "time_sources": {
                n: c for n, c in zip(align.TIME_SOURCE_NAMES, st.clock.counts, strict=True) if c
            },
            "grid_error_ms": _stats_ms(chosen[role][k] - g.times[k]),
        }
    for role, ld in lowdim.items():
        streams[role] = {
            "topic": ld.topic,
            "messages": len(ld.bags) + ld.skipped,
            "unusable_messages": ld.skipped,
            "rate_hz": round(NS / ld.fit.period_ns, 3) if ld.fit.period_ns else None,
            "clock": ld.fit.to_dict(),
            "time_sources": align.flag_counts(ld.flags),
        }
    return {
        "window_s": round((g.end_ns - g.start_ns) / NS, 3),
        "grid_steps": int(len(g.times)),
        "kept_steps": int(sum(p.size for p in parts)),
        "dropped_steps": dict(g.dropped),
        "short_pieces_dropped": [int(p.size) for p in short],
        "segments": len(parts),
        # selected head minus wrist colour frame time, over the kept steps
        "camera_skew_ms": _stats_ms(chosen["head.color"][k] - chosen["wrist.color"][k]),
        "color_depth_skew_ms": {
            cam: _stats_ms(chosen[f"{cam}.color"][k] - chosen[f"{cam}.depth"][k])
            for cam in CAMERA_NAMES
        },
        "stream_gaps": gaps,
        "streams": streams,
    }
