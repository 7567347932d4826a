"""MCAP for Foxglove (and ROS users), one file written with `foxglove-sdk` (the [viz] extra):

    /<cam>/image_raw     foxglove.RawImage rgb8, lossless, frame_id <cam>_optical_frame
    /<cam>/camera_info   foxglove.CameraCalibration: K of the step, P = [K | 0], R = I, no
                         distortion (plumb_bob, D = 0), width, height
    /<cam>/points        foxglove.PointCloud of the valid PointMap pixels in metres (the store's
                         scale undone), in <cam>_optical_frame (OpenCV axes), identity pose;
                         16 bytes a point: x, y, z float32, red, green, blue, alpha uint8 (the
                         pixel's RGB); options point_stride=N keeps every N-th pixel per axis
    /tf                  foxglove.FrameTransforms base_link -> <cam>_optical_frame per step, from
                         data/<cam>/cam_pose_wrt_base where the store has it
    /joint_states        foxglove.JointStates: every joint with qpos_<j> / qvel_<j> state dims
    /geohat/state        JSON {episode, step, values: {state name: value}}: the whole vector
    /geohat/action       JSON {episode, step, values: {action name: value}}
    /geohat/episode      JSON at each episode's first step: export and store index, length,
                         seed, success step, task, split, start time, the episode metadata

Times (log, publish and header) are the control clock: step t of an episode at
start + t / control_hz, the episodes one after another on one clock from 0 with
`episode_gap_s` (options, default 1 s) between the end of one and the start of the next.
Messages are protobuf (foxglove's schemas) or JSON with a JSON schema; chunks are zstd
(options compression="zstd" | "lz4" | None). The metadata record `geohat_export` holds the
export attributes (one JSON string per key).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.export.common import (
    ExportError,
    ExportFormat,
    ExportPlan,
    ExportReport,
    register_format,
)
from geohat_data.pose import matrix_to_quat

NAME = "mcap"
BASE_FRAME = "base_link"
EPISODE_GAP_S = 1.0
POINT_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("red", "u1"),
        ("green", "u1"),
        ("blue", "u1"),
        ("alpha", "u1"),
    ]
)


def pose_key(cam: str) -> str:
    """The optional per-step camera-to-base transform (T, 4, 4): p_base = R p_cam + t."""
    return f"{cam}/cam_pose_wrt_base"


def optical_frame(cam: str) -> str:
    return f"{cam}_optical_frame"


def _require() -> Any:
    try:
        import foxglove
    except ImportError as exc:
        raise ExportError(
            f"the mcap export needs foxglove-sdk (pip install 'geohat-data[viz]'): {exc}"
        ) from None
    return foxglove


def joint_pairs(state_names: list[str]) -> list[tuple[str, int | None, int | None]]:
    """(joint, qpos index, qvel index) for every joint named by a qpos_<j> or qvel_<j> dim."""
    joints: dict[str, list[int | None]] = {}
    for i, name in enumerate(state_names):
        for prefix, slot in (("qpos_", 0), ("qvel_", 1)):
            if name.startswith(prefix):
                joints.setdefault(name[len(prefix) :], [None, None])[slot] = i
    return [(j, p, v) for j, (p, v) in joints.items()]


def cloud_bytes(
    pointmap_m: np.ndarray, valid: np.ndarray, rgb: np.ndarray, stride: int = 1
) -> tuple[bytes, int]:
    """One frame's valid points (row-major over the pixel grid [::stride, ::stride]) packed as
    POINT_DTYPE, and their count."""
    sel = (slice(None, None, stride), slice(None, None, stride))
    mask = valid[sel]
    pts = np.empty(int(mask.sum()), dtype=POINT_DTYPE)
    xyz = pointmap_m[sel][mask]
    col = rgb[sel][mask]
    pts["x"], pts["y"], pts["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    pts["red"], pts["green"], pts["blue"] = col[:, 0], col[:, 1], col[:, 2]
    pts["alpha"] = 255
    return pts.tobytes(), pts.shape[0]


def _json_channel(foxglove: Any, ctx: Any, topic: str, name: str, schema: dict) -> Any:
    return foxglove.Channel(
        topic,
        schema=foxglove.Schema(
            name=name, encoding="jsonschema", data=json.dumps(schema).encode("utf-8")
        ),
        message_encoding="json",
        context=ctx,
    )


def _vector_schema(title: str, names: list[str]) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {
            "episode": {"type": "integer", "description": "position in the export"},
            "step": {"type": "integer"},
            "values": {
                "type": "object",
                "properties": {n: {"type": "number"} for n in names},
                "required": list(names),
            },
        },
    }


EPISODE_SCHEMA = {
    "title": "geohat.Episode",
    "type": "object",
    "properties": {
        "episode": {"type": "integer", "description": "position in the export"},
        "store_index": {"type": "integer"},
        "length": {"type": "integer", "description": "steps"},
        "start_s": {"type": "number", "description": "log time of step 0, seconds"},
        "seed": {"type": ["integer", "null"]},
        "success_step": {"type": ["integer", "null"]},
        "task": {"type": ["string", "null"]},
        "split": {"type": "string", "enum": ["train", "val"]},
        "meta": {"type": "object"},
    },
}


def _options(plan: ExportPlan) -> tuple[int, float, Any]:
    stride = plan.options.get("point_stride", 1)
    if not isinstance(stride, int) or isinstance(stride, bool) or stride < 1:
        raise ExportError(f"mcap: point_stride must be an integer >= 1, not {stride!r}")
    gap = plan.options.get("episode_gap_s", EPISODE_GAP_S)
    if not isinstance(gap, (int, float)) or gap < 0:
        raise ExportError(f"mcap: episode_gap_s must be a number >= 0, not {gap!r}")
    compression = plan.options.get("compression", "zstd")
    if compression not in ("zstd", "lz4", None):
        raise ExportError(f"mcap: compression must be 'zstd', 'lz4' or None, not {compression!r}")
    return stride, float(gap), compression


def step_times_ns(lengths: np.ndarray, control_hz: float, gap_s: float) -> list[np.ndarray]:
    """Per episode, the log time (ns) of each step: one clock from 0, step t at
    start + t / control_hz, the next episode `gap_s` after the end (last step + one period)."""
    out, start = [], 0
    gap_ns = round(gap_s * 1e9)
    for n in lengths:
        t = start + np.round(np.arange(int(n) + 1) * 1e9 / control_hz).astype(np.int64)
        out.append(t[:-1])
        start = int(t[-1]) + gap_ns
    return out


def write(plan: ExportPlan, where: Path, report: ExportReport) -> None:
    foxglove = _require()
    from foxglove import channels as fc
    from foxglove import messages as fm
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    stride, gap_s, compression = _options(plan)
    emb = plan.store.embodiment
    posed = [c for c in plan.cameras if pose_key(c) in plan.store.arrays]
    pairs = joint_pairs(emb.state_names)
    times = step_times_ns(plan.lengths, emb.control_hz, gap_s)
    is_val = plan.is_val()
    f32 = fm.PackedElementFieldNumericType.Float32
    u8 = fm.PackedElementFieldNumericType.Uint8
    fields = []  # the cloud's field table, read off POINT_DTYPE so the two cannot disagree
    for name in POINT_DTYPE.names:
        kind, offset = POINT_DTYPE.fields[name][:2]
        fields.append(
            fm.PackedElementField(name=name, offset=offset, type=f32 if kind.kind == "f" else u8)
        )
    identity = fm.Pose(position=fm.Vector3(), orientation=fm.Quaternion(w=1.0))
    codec = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, None: None}[compression]
    counts: dict[str, int] = {}
    n_points = dict.fromkeys(plan.cameras, 0)

    # Our own context: channels of the global one would also reach any other open sink.
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(
        where, context=ctx, writer_options=MCAPWriteOptions(compression=codec, profile="")
    )
    with writer:
        images = {c: fc.RawImageChannel(f"/{c}/image_raw", context=ctx) for c in plan.cameras}
        infos = {
            c: fc.CameraCalibrationChannel(f"/{c}/camera_info", context=ctx) for c in plan.cameras
        }
        clouds = {c: fc.PointCloudChannel(f"/{c}/points", context=ctx) for c in plan.cameras}
        tf = fc.FrameTransformsChannel("/tf", context=ctx) if posed else None
        joints = fc.JointStatesChannel("/joint_states", context=ctx) if pairs else None
        state_ch = _json_channel(
            foxglove, ctx, "/geohat/state", "geohat.State", _vector_schema("state", emb.state_names)
        )
        action_ch = _json_channel(
            foxglove,
            ctx,
            "/geohat/action",
            "geohat.Action",
            _vector_schema("action", emb.action_names),
        )
        episode_ch = _json_channel(
            foxglove, ctx, "/geohat/episode", "geohat.Episode", EPISODE_SCHEMA
        )

        def log(channel: Any, topic: str, msg: Any, t_ns: int) -> None:
            channel.log(msg, log_time=t_ns)
            counts[topic] = counts.get(topic, 0) + 1

        for pos, index, ep in plan.iter_episodes(NAME):
            sl = plan.store.episode_slice(index)
            t_ns = times[pos]
            meta = ep.meta
            marker = {
                "episode": pos,
                "store_index": int(index),
                "length": ep.length,
                "start_s": int(t_ns[0]) / 1e9,
                "seed": meta.get("seed"),
                "success_step": meta.get("success_step"),
                "task": meta.get("task") or plan.store.attrs.get("task"),
                "split": "val" if is_val[pos] else "train",
                "meta": json.loads(json.dumps(meta, default=str)),
            }
            log(episode_ch, "/geohat/episode", marker, int(t_ns[0]))
            cams = {}
            for cam, frames in ep.cameras.items():
                cams[cam] = (
                    frames.rgb,
                    plan.metres(frames.pointmap),
                    frames.pointmap_valid,
                    frames.per_step_intrinsics().astype(np.float64),
                )
            poses = {c: plan.store.read(pose_key(c), sl.start, sl.stop) for c in posed}
            quats = {c: matrix_to_quat(p[:, :3, :3]) for c, p in poses.items()}
            for t in range(ep.length):
                now = int(t_ns[t])
                stamp = fm.Timestamp(now // 1_000_000_000, now % 1_000_000_000)
                for cam, (rgb, pm, valid, k) in cams.items():
                    frame = optical_frame(cam)
                    h, w = rgb.shape[1:3]
                    log(
                        images[cam],
                        f"/{cam}/image_raw",
                        fm.RawImage(
                            timestamp=stamp,
                            frame_id=frame,
                            width=w,
                            height=h,
                            encoding="rgb8",
                            step=w * 3,
                            data=np.ascontiguousarray(rgb[t]).tobytes(),
                        ),
                        now,
                    )
                    kk = k[t]
                    log(
                        infos[cam],
                        f"/{cam}/camera_info",
                        fm.CameraCalibration(
                            timestamp=stamp,
                            frame_id=frame,
                            width=w,
                            height=h,
                            distortion_model="plumb_bob",
                            D=[0.0] * 5,
                            K=kk.reshape(-1).tolist(),
                            R=np.eye(3).reshape(-1).tolist(),
                            P=np.hstack([kk, np.zeros((3, 1))]).reshape(-1).tolist(),
                        ),
                        now,
                    )
                    data, n = cloud_bytes(pm[t], valid[t], rgb[t], stride)
                    n_points[cam] += n
                    log(
                        clouds[cam],
                        f"/{cam}/points",
                        fm.PointCloud(
                            timestamp=stamp,
                            frame_id=frame,
                            pose=identity,
                            point_stride=POINT_DTYPE.itemsize,
                            fields=fields,
                            data=data,
                        ),
                        now,
                    )
                if tf is not None:
                    transforms = []
                    for cam in posed:
                        tr, q = poses[cam][t, :3, 3].astype(np.float64), quats[cam][t]
                        transforms.append(
                            fm.FrameTransform(
                                timestamp=stamp,
                                parent_frame_id=BASE_FRAME,
                                child_frame_id=optical_frame(cam),
                                translation=fm.Vector3(x=tr[0], y=tr[1], z=tr[2]),
                                rotation=fm.Quaternion(w=q[0], x=q[1], y=q[2], z=q[3]),
                            )
                        )
                    log(tf, "/tf", fm.FrameTransforms(transforms=transforms), now)
                state = ep.state[t].astype(np.float64)
                if joints is not None:
                    msg = fm.JointStates(
                        timestamp=stamp,
                        joints=[
                            fm.JointState(
                                name=j,
                                position=None if p is None else float(state[p]),
                                velocity=None if v is None else float(state[v]),
                            )
                            for j, p, v in pairs
                        ],
                    )
                    log(joints, "/joint_states", msg, now)
                for ch, topic, names, vec in (
                    (state_ch, "/geohat/state", emb.state_names, state),
                    (action_ch, "/geohat/action", emb.action_names, ep.action[t]),
                ):
                    values = dict(zip(names, vec.astype(np.float64).tolist(), strict=True))
                    log(ch, topic, {"episode": pos, "step": t, "values": values}, now)
        attrs = plan.export_attrs(NAME)
        attrs.update(
            clock={"origin_s": 0.0, "control_hz": emb.control_hz, "episode_gap_s": gap_s},
            point_stride=stride,
            camera_poses={c: pose_key(c) in plan.store.arrays for c in plan.cameras},
            base_frame=BASE_FRAME,
        )
        writer.write_metadata("geohat_export", {k: json.dumps(v) for k, v in attrs.items()})

    _report(plan, report, counts, n_points, stride, posed, pairs)


def _report(
    plan: ExportPlan,
    report: ExportReport,
    counts: dict[str, int],
    n_points: dict[str, int],
    stride: int,
    posed: list[str],
    pairs: list[tuple[str, int | None, int | None]],
) -> None:
    emb = plan.store.embodiment
    steps = plan.steps
    for cam in plan.cameras:
        h, w = plan.camera_size(cam)
        report.add_key(f"/{cam}/image_raw", (steps, h, w, 3), np.uint8, 0, "foxglove.RawImage rgb8")
        report.add_key(
            f"/{cam}/camera_info", (steps, 3, 3), np.float64, 0, "foxglove.CameraCalibration K"
        )
        note = f"foxglove.PointCloud, valid points in metres, frame {optical_frame(cam)}"
        if stride > 1:
            note += f", one pixel in {stride} per axis"
        report.add_key(f"/{cam}/points", (n_points[cam], 3), np.float32, 0, note)
    if posed:
        report.add_key(
            "/tf",
            (counts.get("/tf", 0), len(posed), 7),
            np.float64,
            0,
            f"foxglove.FrameTransforms {BASE_FRAME} -> " + ", ".join(map(optical_frame, posed)),
        )
    if pairs:
        report.add_key(
            "/joint_states", (steps, len(pairs)), np.float64, 0, "foxglove.JointStates (qpos, qvel)"
        )
    report.add_key("/geohat/state", (steps, emb.state_dim), np.float64, 0, "JSON, named")
    report.add_key("/geohat/action", (steps, emb.action_dim), np.float64, 0, "JSON, named")
    report.add_key("/geohat/episode", (len(plan.episodes),), None, 0, "JSON episode markers")
    for cam in plan.cameras:
        if cam not in posed:
            report.leave_out(
                f"camera pose of {cam}",
                f"the store has no data/{pose_key(cam)}: /{cam}/points is in "
                f"{optical_frame(cam)} with no transform to {BASE_FRAME} (no /tf for it)",
            )
    report.leave_out(
        "invalid PointMap pixels",
        "point clouds hold the valid points only (the H x W grid is not kept); the image and "
        "camera_info keep the pixel geometry",
    )
    if stride > 1:
        report.leave_out(
            "PointMap resolution", f"point_stride {stride}: one pixel in {stride} per axis"
        )
    joint_dims = {i for _, p, v in pairs for i in (p, v) if i is not None}
    other = [n for i, n in enumerate(emb.state_names) if i not in joint_dims]
    if other:
        report.leave_out(
            "state dims that are not joints",
            f"{', '.join(other)}: only on /geohat/state (with every state dim), not /joint_states",
        )
    report.leave_out(
        "robot base pose",
        f"the store holds none; {BASE_FRAME} is the root frame (no odom / world frame)",
    )
    report.leave_out(
        "statistics",
        "not written; the train/val split is in each /geohat/episode marker (split)",
    )


FORMAT = register_format(
    ExportFormat(
        NAME,
        write,
        is_dir=False,
        suffix=".mcap",
        description="MCAP for Foxglove: images, camera info, point clouds, /tf, joint states, "
        "actions on the control clock",
    )
)
