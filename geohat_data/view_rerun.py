"""A store -> rerun recordings (the 3D viewer of `geohat-data view --rerun`).

What each recording holds, on the sequence timeline `step`:

    base                          ViewCoordinates FLU (x forward, y left, z up; static)
    base/<cam>                    Transform3D camera -> base (data/<cam>/cam_pose_wrt_base);
                                  ViewCoordinates RDF (OpenCV axes; static)
    base/<cam>/image              Pinhole: K per step, OpenCV axes (RDF)
    base/<cam>/image/rgb          EncodedImage (JPEG)
    base/<cam>/image/valid        SegmentationImage: 1 = valid PointMap pixel, 0 = invalid
    base/<cam>/points             Points3D in metres, camera frame, valid pixels only, RGB colours
    state/<name>, action/<name>   Scalars, one series per embodiment dimension (sent as columns)
    events                        TextLog: each episode's start and first success

One recording holds every selected episode on one timeline (`step` = the store's row index), or
each episode gets its own recording (`step` = the step within the episode). The .rrd is a
viewing artefact made on demand: rerun reads files of one version back only, so never keep one
as data.
"""

from __future__ import annotations

import os
import socket
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.store.reader import DatasetStore, open_store

APP_ID = "geohat_data_view"  # rerun warns on "/" in an app id
TIMELINE = "step"
VIZ_HINT = "pip install 'geohat-data[viz]'"
POSE_KEY = "cam_pose_wrt_base"
JPEG_QUALITY = 90
# Fetch's base frame (and the convention of every embodiment here): x forward, y left, z up.
# The mask overlays the RGB: invalid pixels tinted, valid ones left clear.
VALID_CLASSES = ((0, "invalid", (255, 0, 200, 140)), (1, "valid", (0, 0, 0, 0)))


class RerunViewError(ValueError):
    """A request the viewer cannot serve (missing extra, no viewer to show it in)."""


class CameraPoseWarning(UserWarning):
    """The store has no camera poses: each camera is shown in its own frame."""


def import_rerun() -> Any:
    """The rerun module, or a RerunViewError naming the extra that installs it."""
    try:
        import rerun as rr
    except ImportError as exc:
        raise RerunViewError(
            f"view --rerun needs rerun-sdk, which is not installed: {VIZ_HINT}"
        ) from exc
    return rr


# ---------------------------------------------------------------------------- entity paths
def camera_entity(cam: str) -> str:
    return f"base/{cam}"


def pinhole_entity(cam: str) -> str:
    return f"base/{cam}/image"


def rgb_entity(cam: str) -> str:
    return f"base/{cam}/image/rgb"


def valid_entity(cam: str) -> str:
    return f"base/{cam}/image/valid"


def points_entity(cam: str) -> str:
    return f"base/{cam}/points"


def scalar_entity(group: str, name: str) -> str:
    from rerun import escape_entity_path_part

    return f"{group}/{escape_entity_path_part(name)}"


EVENTS_ENTITY = "events"


# ------------------------------------------------------------------------------- geometry
def valid_points(
    pointmap: np.ndarray, valid: np.ndarray, rgb: np.ndarray, scale: float, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's valid pixels on a `stride` x `stride` pixel grid: ((N, 3) float32 XYZ in
    metres in the camera's OpenCV frame, (N, 3) uint8 colours), in row-major pixel order."""
    if stride < 1:
        raise ValueError(f"point stride must be >= 1, got {stride}")
    keep = valid[::stride, ::stride]
    xyz_m = pointmap[::stride, ::stride][keep] / np.float32(scale)
    return xyz_m.astype(np.float32, copy=False), rgb[::stride, ::stride][keep]


def has_camera_poses(store: DatasetStore) -> bool:
    return all(f"{cam}/{POSE_KEY}" in store.arrays for cam in store.cameras)


# ----------------------------------------------------------------------------- recordings
@dataclass
class RerunView:
    """What `build_view` made: saved files, the web viewer's address, and the live recordings
    (a served recording stops serving when its stream is dropped)."""

    files: list[Path] = field(default_factory=list)
    web_url: str | None = None
    recordings: list[Any] = field(default_factory=list)
    camera_poses: bool = False


class Tee:
    """Logs every call to several recording streams of one recording: those writing a file
    and one streaming to viewers."""

    def __init__(self, file_streams: list[Any], live_streams: list[Any]) -> None:
        self.file_streams = file_streams
        self.streams = [*file_streams, *live_streams]

    def log(self, *args: Any, **kwargs: Any) -> None:
        for s in self.streams:
            s.log(*args, **kwargs)

    def send_columns(self, *args: Any, **kwargs: Any) -> None:
        for s in self.streams:
            s.send_columns(*args, **kwargs)

    def set_time(self, *args: Any, **kwargs: Any) -> None:
        for s in self.streams:
            s.set_time(*args, **kwargs)

    def close_files(self) -> None:
        """Disconnect the file streams: their sinks then write the footer and close."""
        for s in self.file_streams:
            s.flush()
            s.disconnect()
        self.streams = [s for s in self.streams if s not in self.file_streams]
        self.file_streams = []


def blueprint(cameras: list[str], camera_poses: bool) -> Any:
    """3D (one view of the base frame with poses, else one per camera frame), the cameras'
    images with the validity overlay, state / action series and the event log."""
    import rerun.blueprint as rrb

    if camera_poses:
        spatial = [rrb.Spatial3DView(origin="base", name="3D (base frame)")]
    else:
        # Seen from just behind the camera, its cloud looks like its image at first.
        eye = rrb.EyeControls3D(position=(0.0, -0.3, -1.0), look_target=(0.0, 0.0, 1.5))
        spatial = [
            rrb.Spatial3DView(
                origin=camera_entity(c), name=f"3D {c} (camera frame)", eye_controls=eye
            )
            for c in cameras
        ]
    images = [rrb.Spatial2DView(origin=pinhole_entity(c), name=c) for c in cameras]
    series = [
        # 31 state / 13 action names: a legend would hide the plot; hovering names a line.
        rrb.TimeSeriesView(origin="state", name="state", plot_legend=rrb.PlotLegend(visible=False)),
        rrb.TimeSeriesView(
            origin="action", name="action", plot_legend=rrb.PlotLegend(visible=False)
        ),
        rrb.TextLogView(origin=EVENTS_ENTITY, name="events"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*spatial),
            rrb.Vertical(*images),
            rrb.Vertical(*series, row_shares=[3, 3, 1]),
            column_shares=[3, 2, 3],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _log_static(rec: Tee | Any, store: DatasetStore, camera_poses: bool) -> None:
    rr = import_rerun()
    rec.log("base", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for cam in store.cameras:
        rec.log(camera_entity(cam), rr.ViewCoordinates.RDF, static=True)
        rec.log(valid_entity(cam), rr.AnnotationContext(list(VALID_CLASSES)), static=True)
        if not camera_poses:
            # Documented fallback: the camera frame is the base frame (identity).
            rec.log(
                camera_entity(cam),
                rr.Transform3D(translation=np.zeros(3), mat3x3=np.eye(3)),
                static=True,
            )
    emb = store.embodiment
    for group, names in (("state", emb.state_names), ("action", emb.action_names)):
        for name in names:
            rec.log(scalar_entity(group, name), rr.SeriesLines(names=name), static=True)


def log_episode(
    rec: Tee | Any,
    store: DatasetStore,
    index: int,
    *,
    step_offset: int,
    point_stride: int = 1,
    camera_poses: bool = False,
) -> None:
    """Log episode `index` of `store` into `rec`, its step t at `step_offset + t`."""
    rr = import_rerun()
    ep = store.load_episode(index)
    sl = store.episode_slice(index)
    scale = float(store.attrs["pointmap"]["scale"])
    steps = step_offset + np.arange(ep.length, dtype=np.int64)
    time = [rr.TimeColumn(TIMELINE, sequence=steps)]

    for cam, frames in ep.cameras.items():
        h, w = frames.rgb.shape[1:3]
        k = frames.per_step_intrinsics()
        rec.send_columns(
            pinhole_entity(cam),
            indexes=time,
            columns=rr.Pinhole.columns(
                image_from_camera=k,
                resolution=np.tile(np.array([w, h], np.float32), (ep.length, 1)),
                camera_xyz=[rr.ViewCoordinates.RDF] * ep.length,
            ),
        )
        if camera_poses:
            pose = store.read(f"{cam}/{POSE_KEY}", sl.start, sl.stop).astype(np.float32)
            rec.send_columns(
                camera_entity(cam),
                indexes=time,
                columns=rr.Transform3D.columns(translation=pose[:, :3, 3], mat3x3=pose[:, :3, :3]),
            )
        for t in range(ep.length):
            rec.set_time(TIMELINE, sequence=int(steps[t]))
            rec.log(rgb_entity(cam), rr.Image(frames.rgb[t]).compress(jpeg_quality=JPEG_QUALITY))
            rec.log(
                valid_entity(cam), rr.SegmentationImage(frames.pointmap_valid[t].view(np.uint8))
            )
            xyz, colors = valid_points(
                frames.pointmap[t], frames.pointmap_valid[t], frames.rgb[t], scale, point_stride
            )
            rec.log(points_entity(cam), rr.Points3D(xyz, colors=colors))

    emb = store.embodiment
    for group, names, values in (
        ("state", emb.state_names, ep.state),
        ("action", emb.action_names, ep.action),
    ):
        for d, name in enumerate(names):
            rec.send_columns(
                scalar_entity(group, name),
                indexes=time,
                columns=rr.Scalars.columns(scalars=values[:, d].astype(np.float64)),
            )

    success = ep.meta.get("success_step")
    texts = [f"episode {index} ({ep.length} steps)"]
    at = [int(steps[0])]
    levels = ["INFO"]
    if success is not None:
        texts.append(f"episode {index}: first success at step {int(success)}")
        at.append(step_offset + int(success))
        levels.append("WARN")  # drawn in its own colour in the log and the time panel
    rec.send_columns(
        EVENTS_ENTITY,
        indexes=[rr.TimeColumn(TIMELINE, sequence=at)],
        columns=rr.TextLog.columns(text=texts, level=levels),
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def display_available() -> bool:
    """Whether a native viewer window could open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def episode_file(save: Path, index: int) -> Path:
    """The file of episode `index` when each episode is its own recording."""
    return save.with_name(f"{save.stem}_ep{index:04d}{save.suffix or '.rrd'}")


def build_view(
    path: str | Path,
    *,
    episodes: list[int] | None = None,
    save: str | Path | None = None,
    web: bool = False,
    web_port: int | None = None,
    spawn: bool = False,
    point_stride: int = 1,
    recording_per_episode: bool = False,
    progress: bool = True,
) -> RerunView:
    """Log the episodes of the store at `path` (all, or `episodes`) to rerun: into `save` (one
    .rrd, or one per episode beside it with `recording_per_episode`), to a web viewer on
    localhost (`web`) and/or a native viewer (`spawn`). Returns what it made; with `web` the
    caller keeps the returned recordings alive while the viewer is used."""
    rr = import_rerun()
    from tqdm import tqdm

    if not (save or web or spawn):
        raise RerunViewError("nothing to show the recording in: pass --save OUT.rrd or --web")
    if point_stride < 1:
        raise RerunViewError(f"--point-stride must be >= 1, got {point_stride}")
    store = open_store(path)
    selected = list(range(store.num_episodes)) if episodes is None else list(episodes)
    if not selected:
        raise RerunViewError(f"{store.path}: no episodes to show")
    for i in selected:
        store.episode_slice(i)  # IndexError naming the range
    camera_poses = has_camera_poses(store)
    if not camera_poses:
        warnings.warn(
            f"{store.path}: no data/<cam>/{POSE_KEY}; each camera is placed at the base origin "
            "with the base's rotation (its 3D view shows the camera's own frame)",
            CameraPoseWarning,
            stacklevel=2,
        )
    bp = blueprint(store.cameras, camera_poses)
    save = Path(save) if save is not None else None
    out = RerunView(camera_poses=camera_poses)
    grpc_uri: str | None = None
    viewer_uri: str | None = None
    stem = store.path.stem

    def new_recording(rec_id: str, file: Path | None) -> Tee:
        nonlocal grpc_uri, viewer_uri
        # A file gets a stream of its own: a FileSink writes the footer (the chunk manifest
        # readers need) only when its stream disconnects, and a served stream must stay up.
        files: list[Any] = []
        if file is not None:
            file.parent.mkdir(parents=True, exist_ok=True)
            to_file = rr.RecordingStream(APP_ID, recording_id=rec_id)
            to_file.set_sinks(rr.FileSink(file), default_blueprint=bp)
            files.append(to_file)
            out.files.append(file)
        live_sinks: list[Any] = []
        if web:
            if grpc_uri is None:
                server = rr.GrpcServerSink("127.0.0.1", free_port(), server_memory_limit="25%")
                grpc_uri = server.uri
                live_sinks.append(server)
            else:  # later recordings join the first one's server
                live_sinks.append(rr.GrpcSink(grpc_uri))
        if spawn:
            if viewer_uri is None:  # one native viewer for every recording
                port = free_port()
                rr.spawn(port=port, connect=False)
                viewer_uri = f"rerun+http://127.0.0.1:{port}/proxy"
            live_sinks.append(rr.GrpcSink(viewer_uri))
        if live_sinks:
            live = rr.RecordingStream(APP_ID, recording_id=rec_id)
            live.set_sinks(*live_sinks, default_blueprint=bp)
            out.recordings.append(live)
        tee = Tee(files, out.recordings[-1:] if live_sinks else [])
        _log_static(tee, store, camera_poses)
        return tee

    tee = None if recording_per_episode else new_recording(stem, save)
    for i in tqdm(selected, desc="rerun", unit="episode", disable=not progress):
        if recording_per_episode:
            tee = new_recording(
                f"{stem}_ep{i:04d}", None if save is None else episode_file(save, i)
            )
            offset = 0
        else:
            offset = int(store.episode_slice(i).start)
        log_episode(
            tee, store, i, step_offset=offset, point_stride=point_stride, camera_poses=camera_poses
        )
        if recording_per_episode:
            tee.close_files()
    tee.close_files()
    for live in out.recordings:
        live.flush()
    if web:
        from urllib.parse import quote

        port = web_port or free_port()
        rr.serve_web_viewer(web_port=port, open_browser=False, connect_to=grpc_uri)
        out.web_url = f"http://127.0.0.1:{port}/?url={quote(str(grpc_uri), safe='')}"
    return out
