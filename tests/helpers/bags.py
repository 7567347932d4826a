"""Write realistic teleoperation recordings as real ROS bags (rosbags writers) with known truth.

A recording holds what the AIRBOT Play + Woosh platform publishes: two RealSense cameras (colour,
aligned depth, camera info) at 30 FPS with stamp jitter, transport latency, dropped frames, a
capture-phase offset and optionally a foreign header clock on the wrist camera; follower joint
states at 150 Hz (names in a shuffled order); leader commands; a separate gripper topic; bursty
`cmd_vel` Twists; odometry; optionally TF (`tf=True`: a static head camera chain on
/tf_static, a moving arm link on /tf that carries the wrist camera). Formats: ROS1 `.bag` (optionally lz4/bz2 chunks, optionally split),
ROS2 sqlite3 and ROS2 mcap (zstd per message or per file; MCAP also zstd or lz4 chunks).

Image content encodes the truth: red = frame index (mod 256), green = camera id, blue = a
left-to-right ramp (so a channel swap is visible); depth is a tilted plane a*Y + Z = z0(t) in
the camera frame with a hole of invalid pixels and a far part beyond 3 m.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

NS = 1_000_000_000

ROS1_TOPICS = {
    "head_color": "/head_camera/color/image_raw",
    "head_depth": "/head_camera/aligned_depth_to_color/image_raw",
    "head_info": "/head_camera/color/camera_info",
    "wrist_color": "/wrist_camera/color/image_raw",
    "wrist_depth": "/wrist_camera/aligned_depth_to_color/image_raw",
    "wrist_info": "/wrist_camera/color/camera_info",
    "joints": "/airbot_play/joint_states",
    "arm_command": "/airbot_play/set_target_joint_q",
    "gripper": "/airbot_play/gripper/position",
    "gripper_command": "/airbot_play/gripper/set_position",
    "cmd_vel": "/cmd_vel",
    "odom": "/odom",
    "tf": "/tf",
    "tf_static": "/tf_static",
}
# realsense-ros 4.x (ROS2) puts the camera under <namespace>/<name>.
ROS2_TOPICS = {
    **ROS1_TOPICS,
    "head_color": "/head_camera/camera/color/image_raw",
    "head_depth": "/head_camera/camera/aligned_depth_to_color/image_raw",
    "head_info": "/head_camera/camera/color/camera_info",
    "wrist_color": "/wrist_camera/camera/color/image_raw",
    "wrist_depth": "/wrist_camera/camera/aligned_depth_to_color/image_raw",
    "wrist_info": "/wrist_camera/camera/color/camera_info",
}
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 7))
CAMERAS = ("head", "wrist")
PLANE_TILT = 0.9  # a in a*Y + Z = z0


@dataclass(frozen=True)
class BagSpec:
    """What to record. Times are seconds; `start_s` is the wall-clock start of the recording."""

    fmt: str = "ros1"  # ros1 | sqlite3 | mcap
    duration_s: float = 2.0
    start_s: float = 1_700_000_000.0
    width: int = 640
    height: int = 480
    fps: float = 30.0
    fx: float = 386.0
    fy: float = 385.0
    cx: float = 321.5
    cy: float = 238.2
    stamp_jitter_ms: float = 1.5
    camera_latency_ms: tuple[float, float] = (15.0, 35.0)
    wrist_phase_ms: float = 11.0
    wrist_clock_offset_s: float = 0.0
    dropped: dict[str, tuple[int, ...]] = field(
        default_factory=lambda: {"head": (10, 11), "wrist": (25,)}
    )
    color_encoding: str = "rgb8"  # rgb8 | bgr8 | jpeg | png | <anything else, written as is>
    depth_encoding: str = "16UC1"  # 16UC1 | 32FC1 | compressedDepth | jpeg | <other>
    depth_bigendian: bool = False
    row_padding: int = 0  # extra bytes at the end of every image row (Image.step > width * bpp)
    joint_hz: float = 150.0
    command_hz: float = 100.0
    command_type: str = "JointState"  # JointState | Float64MultiArray
    command_lead_s: float = 0.1  # the leader arm is this far ahead of the follower
    gripper_hz: float = 50.0
    odom_hz: float = 50.0
    # (start, end, linear m/s, angular rad/s), published at 20 Hz inside each burst
    cmd_bursts: tuple[tuple[float, float, float, float], ...] = (
        (0.3, 0.7, 0.15, 0.1),
        (1.1, 1.3, 0.35, -0.5),
    )
    omit: frozenset[str] = frozenset()  # topic roles (keys of ROS1_TOPICS) not recorded
    zero_stamps: dict[str, tuple[int, ...]] = field(default_factory=dict)  # role -> msg indices
    backwards_stamps: dict[str, tuple[int, ...]] = field(default_factory=dict)
    camera_gap_s: tuple[float, float] | None = None  # (start, duration): both cameras silent
    info_k_change_at: int | None = None  # head camera-info K changes from this message on
    # ros1: lz4 | bz2 chunks; ros2: message | file (zstd), mcap also storage (zstd chunks) | lz4
    compression: str | None = None
    split_parts: int = 1  # ROS1 only: parts named <stem>_<timestamp>_<i>.bag
    noise: bool = False  # sensor noise on colour (realistic compression in benchmarks)
    tf: bool = False  # record /tf and /tf_static (`static_transforms`, `arm_transform`)
    tf_hz: float = 50.0
    # the head chain published child -> parent (inverted): the head optical frame is the root,
    # so odom -> base_link (which would give base_link two parents) is left out
    tf_reversed: bool = False
    tf_gap_s: tuple[float, float] | None = None  # (start, duration): /tf silent
    seed: int = 0


@dataclass
class BagTruth:
    """What was written. Per topic role: arrays of header stamps and bag times (ns)."""

    spec: BagSpec
    path: Path
    topics: dict[str, str]
    stamps_ns: dict[str, np.ndarray] = field(default_factory=dict)
    bag_ns: dict[str, np.ndarray] = field(default_factory=dict)
    frame_index: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> frame indices
    true_ns: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> capture times
    values: dict[str, np.ndarray] = field(default_factory=dict)  # role -> (N, D) as published

    @property
    def start_ns(self) -> int:
        return int(round(self.spec.start_s * NS))

    def K(self) -> np.ndarray:  # noqa: N802 (the usual name of the intrinsics matrix)
        s = self.spec
        return np.array([[s.fx, 0.0, s.cx], [0.0, s.fy, s.cy], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------ signals
def joint_positions(t_s: np.ndarray) -> np.ndarray:
    """(N, 6) follower joint positions in rad at times t_s (s since the recording start)."""
    t = np.asarray(t_s, dtype=np.float64)[:, None]
    i = np.arange(6)[None, :]
    return 0.3 * np.sin(0.7 * (i + 1) * t + 0.4 * i) + 0.05 * i


def joint_velocities(t_s: np.ndarray) -> np.ndarray:
    t = np.asarray(t_s, dtype=np.float64)[:, None]
    i = np.arange(6)[None, :]
    return 0.3 * 0.7 * (i + 1) * np.cos(0.7 * (i + 1) * t + 0.4 * i)


def gripper_position(t_s: np.ndarray) -> np.ndarray:
    """Gripper opening in [0, 1] (AIRBOT's Float64 topic)."""
    return 0.5 + 0.45 * np.sin(1.3 * np.asarray(t_s, dtype=np.float64))


def plane_z0(camera: str, t_s: np.ndarray | float) -> np.ndarray:
    """Plane offset z0(t) in metres of the plane a*Y + Z = z0 seen by a camera."""
    base = 1.4 if camera == "head" else 0.9
    return base + 0.15 * np.sin(2.0 * np.pi * np.asarray(t_s, dtype=np.float64) / 2.0)


def twist_command(spec: BagSpec) -> tuple[np.ndarray, np.ndarray]:
    """(times s since start (N,), values (N, 2) linear, angular) of the cmd_vel messages."""
    times, values = [], []
    for start, end, lin, ang in spec.cmd_bursts:
        for t in np.arange(start, end, 0.05):
            times.append(t)
            values.append((lin, ang))
    return np.array(times, dtype=np.float64), np.array(values, dtype=np.float64).reshape(-1, 2)


# TF of the recording (`BagSpec.tf`): transforms as (parent, child, xyz, quaternion x, y, z, w).
TF_BASE = "base_link"
TF_OPTICAL = {cam: f"{cam}_camera_color_optical_frame" for cam in CAMERAS}
# a camera link (x forward, z up) -> its optical frame (z forward, x right, y down)
OPTICAL_XYZW = (-0.5, 0.5, -0.5, 0.5)


def static_transforms() -> list[tuple[str, str, tuple[float, ...], tuple[float, ...]]]:
    """The head camera on a fixed mast looking 0.5 rad down; the wrist camera on arm_link6."""
    s, c = np.sin(0.25), np.cos(0.25)
    return [
        (TF_BASE, "head_camera_link", (0.12, 0.0, 1.25), (0.0, s, 0.0, c)),
        ("head_camera_link", TF_OPTICAL["head"], (0.0, 0.015, 0.0), OPTICAL_XYZW),
        ("arm_link6", "wrist_camera_link", (0.05, 0.0, 0.03), (0.0, -s, 0.0, c)),
        ("wrist_camera_link", TF_OPTICAL["wrist"], (0.0, 0.015, 0.0), OPTICAL_XYZW),
    ]


def arm_transform(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (N, 3), quaternion x, y, z, w (N, 4)) of arm_link6 in base_link at t_s (s since
    the start): ~0.5 m/s and up to 1.6 rad/s, so a few ms of timing error shows."""
    t = np.asarray(t_s, dtype=np.float64)
    xyz = np.stack([0.4 + 0.2 * np.sin(2.0 * t), 0.1 * np.cos(1.5 * t), 0.8 + 0.1 * t], -1)
    yaw, pitch = 0.8 * np.sin(2.0 * t), 0.3 * t  # q = Rz(yaw) * Ry(pitch)
    cz, sz, cy, sy = np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2)
    xyzw = np.stack([-sz * sy, cz * sy, sz * cy, cz * cy], -1)
    return xyz, xyzw


def odom_transform(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """base_link in odom: the base drives forward and turns (a frame above base_link)."""
    t = np.asarray(t_s, dtype=np.float64)
    xyz = np.stack([0.1 * t, 0.0 * t, 0.0 * t], -1)
    xyzw = np.stack([0.0 * t, 0.0 * t, np.sin(0.05 * t), np.cos(0.05 * t)], -1)
    return xyz, xyzw


# ------------------------------------------------------------------------------ images
class _Frames:
    """Colour and depth content at the source resolution (rays cached)."""

    def __init__(self, spec: BagSpec) -> None:
        self.spec = spec
        v = np.arange(spec.height, dtype=np.float64)[:, None] + 0.5
        self.yn = np.broadcast_to((v - spec.cy) / spec.fy, (spec.height, spec.width))
        self.ramp = np.broadcast_to(
            (np.arange(spec.width) * 255 // max(spec.width - 1, 1)).astype(np.uint8),
            (spec.height, spec.width),
        )
        h, w = spec.height, spec.width
        self.hole = np.zeros((h, w), dtype=bool)
        self.hole[int(0.55 * h) : int(0.65 * h), int(0.40 * w) : int(0.55 * w)] = True
        self.rng = np.random.default_rng(spec.seed + 99)

    def color(self, camera: str, index: int) -> np.ndarray:
        s = self.spec
        rgb = np.empty((s.height, s.width, 3), dtype=np.uint8)
        rgb[..., 0] = index % 256
        rgb[..., 1] = CAMERAS.index(camera) * 100 + 20
        rgb[..., 2] = self.ramp
        if s.noise:
            noise = self.rng.integers(0, 8, size=rgb.shape, dtype=np.uint8)
            rgb = np.maximum(rgb, noise) - noise // 2
        return rgb

    def depth_m(self, camera: str, t_s: float) -> np.ndarray:
        z = plane_z0(camera, t_s) / (1.0 + PLANE_TILT * self.yn)
        z = np.where(self.hole, np.nan, z)
        return z


# ------------------------------------------------------------------------------ writing
class _Out:
    """One ROS1 or ROS2 writer behind one interface."""

    def __init__(self, path: Path, spec: BagSpec) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.spec = spec
        self.ros1 = spec.fmt == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # not in rosbags' ROS1 store
            from rosbags.typesys import get_types_from_msg

            self.ts.register(
                get_types_from_msg(
                    "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
                )
            )
        self.path = path
        self.parts: list[Any] = []
        self.conns: list[dict[str, Any]] = []
        self.part_paths: list[Path] = []
        self._topics: list[tuple[str, str]] = []

    def _new_writer(self, index: int) -> Any:
        spec = self.spec
        if self.ros1:
            from rosbags.rosbag1 import Writer

            if spec.split_parts > 1:
                stamp = "2023-11-14-22-13-20"
                p = self.path.parent / f"{self.path.stem}_{stamp}_{index}.bag"
            else:
                p = self.path
            w = Writer(p)
            if spec.compression:
                w.set_compression(getattr(Writer.CompressionFormat, spec.compression.upper()))
        else:
            from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

            plugin = StoragePlugin.SQLITE3 if spec.fmt == "sqlite3" else StoragePlugin.MCAP
            p = self.path
            w = Writer(p, version=9, storage_plugin=plugin)
            if spec.compression:
                mode = "storage" if spec.compression == "lz4" else spec.compression
                w.set_compression(getattr(CompressionMode, mode.upper()), CompressionFormat.ZSTD)
        w.open()
        if not self.ros1 and spec.compression == "lz4":
            # LZ4 chunks (what the mcap CLI and Foxglove write): rosbags' MCAP writer only
            # writes zstd ones, so its storage's chunk compressor is swapped.
            import lz4.frame

            if spec.fmt != "mcap":
                raise ValueError("lz4 chunks are an MCAP storage option")
            w.storage.compression = "lz4"
            w.storage.compressor = lz4.frame.compress
        self.part_paths.append(p)
        return w

    def open(self, topics: list[tuple[str, str]]) -> None:
        self._topics = topics
        for i in range(max(1, self.spec.split_parts if self.ros1 else 1)):
            w = self._new_writer(i)
            self.parts.append(w)
            self.conns.append(
                {
                    topic: w.add_connection(topic, msgtype, typestore=self.ts)
                    for topic, msgtype in topics
                }
            )

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))

    def write(self, part: int, topic: str, bag_ns: int, raw: bytes) -> None:
        self.parts[part].write(self.conns[part][topic], bag_ns, raw)

    def close(self) -> None:
        for w in self.parts:
            w.close()

    # message constructors ---------------------------------------------------------
    def header(self, stamp_ns: int, frame_id: str = "") -> Any:
        t = self.ts.types["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // NS), nanosec=int(stamp_ns % NS)
        )
        hdr = self.ts.types["std_msgs/msg/Header"]
        return (
            hdr(seq=0, stamp=t, frame_id=frame_id) if self.ros1 else hdr(stamp=t, frame_id=frame_id)
        )


def _image(
    out: _Out, stamp_ns: int, arr: np.ndarray, encoding: str, bigendian: bool, pad: int
) -> Any:
    h, w = arr.shape[:2]
    row = arr.reshape(h, -1).view(np.uint8).reshape(h, -1)
    if bigendian and arr.dtype.itemsize > 1:
        row = arr.astype(arr.dtype.newbyteorder(">")).reshape(h, -1).view(np.uint8).reshape(h, -1)
    if pad:
        row = np.concatenate([row, np.full((h, pad), 0xAB, dtype=np.uint8)], axis=1)
    return out.ts.types["sensor_msgs/msg/Image"](
        header=out.header(stamp_ns, "camera_color_optical_frame"),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=row.shape[1],
        data=np.ascontiguousarray(row).reshape(-1),
    )


def _compressed(out: _Out, stamp_ns: int, fmt: str, data: bytes) -> Any:
    return out.ts.types["sensor_msgs/msg/CompressedImage"](
        header=out.header(stamp_ns, "camera_color_optical_frame"),
        format=fmt,
        data=np.frombuffer(data, dtype=np.uint8),
    )


def compressed_depth_png(depth_mm: np.ndarray) -> bytes:
    """compressed_depth_image_transport's 16UC1 payload: 12-byte ConfigHeader + 16-bit PNG."""
    import cv2

    ok, png = cv2.imencode(".png", depth_mm.astype(np.uint16))
    assert ok
    return struct.pack("<iff", 1, 0.0, 0.0) + png.tobytes()


def compressed_depth_inverse(
    depth_m: np.ndarray, quantization: float = 100.0, max_m: float = 10.0
) -> bytes:
    """compressed_depth_image_transport's 32FC1 payload: inverse-depth quantized 16-bit PNG."""
    import cv2

    quant_a = quantization * (quantization + 1.0)
    quant_b = 1.0 - quant_a / max_m
    valid = np.isfinite(depth_m) & (depth_m > 0) & (depth_m < max_m)
    inv = np.zeros(depth_m.shape, dtype=np.uint16)
    inv[valid] = np.round(quant_a / depth_m[valid] + quant_b).astype(np.uint16)
    ok, png = cv2.imencode(".png", inv)
    assert ok
    return struct.pack("<iff", 0, quant_a, quant_b) + png.tobytes()


def _color_msg(out: _Out, spec: BagSpec, stamp_ns: int, rgb: np.ndarray) -> tuple[str, Any]:
    import cv2

    enc = spec.color_encoding
    if enc == "rgb8":
        return "sensor_msgs/msg/Image", _image(out, stamp_ns, rgb, "rgb8", False, spec.row_padding)
    if enc == "bgr8":
        return "sensor_msgs/msg/Image", _image(
            out, stamp_ns, rgb[..., ::-1].copy(), "bgr8", False, spec.row_padding
        )
    if enc in ("jpeg", "png"):
        ok, buf = cv2.imencode(".jpg" if enc == "jpeg" else ".png", rgb[..., ::-1])
        assert ok
        return "sensor_msgs/msg/CompressedImage", _compressed(
            out, stamp_ns, f"rgb8; {enc} compressed bgr8", buf.tobytes()
        )
    # anything else: a raw Image claiming that encoding (e.g. an unsupported one)
    return "sensor_msgs/msg/Image", _image(out, stamp_ns, rgb, enc, False, spec.row_padding)


def _depth_msg(out: _Out, spec: BagSpec, stamp_ns: int, depth_m: np.ndarray) -> tuple[str, Any]:
    import cv2

    enc = spec.depth_encoding
    mm = np.where(np.isfinite(depth_m), np.clip(np.round(depth_m * 1000.0), 0, 65535), 0).astype(
        np.uint16
    )
    if enc == "16UC1":
        return "sensor_msgs/msg/Image", _image(
            out, stamp_ns, mm, "16UC1", spec.depth_bigendian, spec.row_padding
        )
    if enc == "32FC1":
        return "sensor_msgs/msg/Image", _image(
            out,
            stamp_ns,
            depth_m.astype(np.float32),
            "32FC1",
            spec.depth_bigendian,
            spec.row_padding,
        )
    if enc == "compressedDepth":
        return "sensor_msgs/msg/CompressedImage", _compressed(
            out, stamp_ns, "16UC1; compressedDepth png", compressed_depth_png(mm)
        )
    if enc == "compressedDepth32":
        return "sensor_msgs/msg/CompressedImage", _compressed(
            out, stamp_ns, "32FC1; compressedDepth png", compressed_depth_inverse(depth_m)
        )
    if enc == "jpeg":
        ok, buf = cv2.imencode(".jpg", (mm // 16).astype(np.uint8))
        assert ok
        return "sensor_msgs/msg/CompressedImage", _compressed(
            out, stamp_ns, "16UC1; jpeg compressed mono8", buf.tobytes()
        )
    return "sensor_msgs/msg/Image", _image(out, stamp_ns, mm, enc, False, spec.row_padding)


def _camera_info(out: _Out, spec: BagSpec, stamp_ns: int, k: np.ndarray) -> Any:
    ts = out.ts
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    p = np.zeros((3, 4))
    p[:, :3] = k
    fields = {
        "header": out.header(stamp_ns, "camera_color_optical_frame"),
        "height": spec.height,
        "width": spec.width,
        "distortion_model": "plumb_bob",
        "binning_x": 0,
        "binning_y": 0,
        "roi": roi,
    }
    arrays = {
        "D": np.zeros(5),
        "K": k.reshape(-1).astype(np.float64),
        "R": np.eye(3).reshape(-1),
        "P": p.reshape(-1),
    }
    if not out.ros1:
        arrays = {name.lower(): value for name, value in arrays.items()}
    return ts.types["sensor_msgs/msg/CameraInfo"](**fields, **arrays)


def _times(rng: np.random.Generator, duration: float, hz: float, jitter_s: float) -> np.ndarray:
    n = int(np.floor(duration * hz))
    t = np.arange(n) / hz
    return t + rng.normal(0.0, jitter_s, n) if jitter_s else t


def write_bag(path: str | Path, spec: BagSpec | None = None, **overrides: Any) -> BagTruth:
    """Record `spec` (with keyword overrides) into `path`: a `.bag` file (ROS1; split parts are
    named <stem>_<timestamp>_<i>.bag beside it), or a ROS2 bag folder (sqlite3 / mcap)."""
    spec = replace(spec or BagSpec(), **overrides)
    path = Path(path)
    rng = np.random.default_rng(spec.seed)
    topics = ROS1_TOPICS if spec.fmt == "ros1" else ROS2_TOPICS
    truth = BagTruth(spec=spec, path=path, topics=dict(topics))
    start = truth.start_ns
    out = _Out(path, spec)
    frames = _Frames(spec)
    events: list[tuple[int, int, str, Callable[[], bytes]]] = []  # (bag_ns, order, topic, make)
    order = 0

    def add(
        role: str,
        stamps_ns: np.ndarray,
        bags_ns: np.ndarray,
        make: Callable[[int, int], bytes],
        values: np.ndarray | None = None,
    ) -> None:
        nonlocal order
        if role in spec.omit:
            return
        stamps_ns = stamps_ns.copy()
        for i in spec.zero_stamps.get(role, ()):
            stamps_ns[i] = 0
        for i in spec.backwards_stamps.get(role, ()):
            stamps_ns[i] -= 3 * NS
        truth.stamps_ns[role] = stamps_ns
        truth.bag_ns[role] = bags_ns
        if values is not None:
            truth.values[role] = values
        for i, (st, bg) in enumerate(zip(stamps_ns.tolist(), bags_ns.tolist(), strict=True)):
            events.append((bg, order, topics[role], (lambda i=i, st=st: make(i, st))))
            order += 1

    msgtypes: dict[str, str] = {}
    lat_lo, lat_hi = (x / 1000.0 for x in spec.camera_latency_ms)
    for cam in CAMERAS:
        n = int(np.floor(spec.duration_s * spec.fps))
        idx = np.arange(n)
        phase = spec.wrist_phase_ms / 1000.0 if cam == "wrist" else 0.0
        true_s = 0.02 + phase + idx / spec.fps
        keep = ~np.isin(idx, spec.dropped.get(cam, ()))
        if spec.camera_gap_s is not None:
            g0, gd = spec.camera_gap_s
            keep &= ~((true_s >= g0) & (true_s < g0 + gd))
        idx, true_s = idx[keep], true_s[keep]
        stamp_s = true_s + rng.normal(0.0, spec.stamp_jitter_ms / 1000.0, len(idx))
        if cam == "wrist":
            stamp_s = stamp_s + spec.wrist_clock_offset_s
        latency = rng.uniform(lat_lo, lat_hi, len(idx))
        stamps = start + np.round(stamp_s * NS).astype(np.int64)
        bags = start + np.round((true_s + latency) * NS).astype(np.int64)
        truth.frame_index[cam] = idx
        truth.true_ns[cam] = start + np.round(true_s * NS).astype(np.int64)
        k = truth.K()

        def make_color(i: int, st: int, cam: str = cam, idx: np.ndarray = idx) -> bytes:
            msgtype, msg = _color_msg(out, spec, st, frames.color(cam, int(idx[i])))
            return out.serialize(msg, msgtype)

        def make_depth(i: int, st: int, cam: str = cam, true_s: np.ndarray = true_s) -> bytes:
            msgtype, msg = _depth_msg(out, spec, st, frames.depth_m(cam, float(true_s[i])))
            return out.serialize(msg, msgtype)

        def make_info(i: int, st: int, k: np.ndarray = k, cam: str = cam) -> bytes:
            kk = k.copy()
            if cam == "head" and spec.info_k_change_at is not None and i >= spec.info_k_change_at:
                kk[0, 0] *= 1.05
            return out.serialize(_camera_info(out, spec, st, kk), "sensor_msgs/msg/CameraInfo")

        color_type = _color_msg(out, spec, 0, frames.color(cam, 0))[0]
        depth_type = _depth_msg(out, spec, 0, frames.depth_m(cam, 0.0))[0]
        msgtypes[topics[f"{cam}_color"]] = color_type
        msgtypes[topics[f"{cam}_depth"]] = depth_type
        msgtypes[topics[f"{cam}_info"]] = "sensor_msgs/msg/CameraInfo"
        add(f"{cam}_color", stamps, bags, make_color)
        add(f"{cam}_depth", stamps, bags + 1_000_000, make_depth)
        add(f"{cam}_info", stamps, bags + 100_000, make_info)

    # follower joint states, names in a shuffled order
    t = _times(rng, spec.duration_s, spec.joint_hz, 0.0005)
    order_names = list(JOINT_NAMES)
    rng.shuffle(order_names)
    perm = [JOINT_NAMES.index(nm) for nm in order_names]
    q, dq = joint_positions(t), joint_velocities(t)
    js_type = "sensor_msgs/msg/JointState"

    def make_js(i: int, st: int, q: np.ndarray = q, dq: np.ndarray = dq) -> bytes:
        msg = out.ts.types[js_type](
            header=out.header(st),
            name=order_names,
            position=q[i, perm],
            velocity=dq[i, perm],
            effort=np.zeros(0),
        )
        return out.serialize(msg, js_type)

    stamps = start + np.round(t * NS).astype(np.int64)
    add("joints", stamps, stamps + rng.integers(200_000, 1_500_000, len(t)), make_js, q)
    msgtypes[topics["joints"]] = js_type

    # leader commands
    t = _times(rng, spec.duration_s, spec.command_hz, 0.001)
    lead = joint_positions(t + spec.command_lead_s)
    stamps = start + np.round(t * NS).astype(np.int64)
    bags = stamps + rng.integers(300_000, 2_000_000, len(t))
    if spec.command_type == "JointState":

        def make_cmd(i: int, st: int, lead: np.ndarray = lead) -> bytes:
            msg = out.ts.types[js_type](
                header=out.header(st),
                name=list(JOINT_NAMES),
                position=lead[i],
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )
            return out.serialize(msg, js_type)

        msgtypes[topics["arm_command"]] = js_type
        add("arm_command", stamps, bags, make_cmd, lead)
    else:
        arr_type = "std_msgs/msg/Float64MultiArray"

        def make_cmd(i: int, st: int, lead: np.ndarray = lead) -> bytes:
            layout = out.ts.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
            msg = out.ts.types[arr_type](layout=layout, data=lead[i].astype(np.float64))
            return out.serialize(msg, arr_type)

        msgtypes[topics["arm_command"]] = arr_type
        add("arm_command", np.zeros(len(t), np.int64), bags, make_cmd, lead)

    # gripper state and command (std_msgs/Float64, no header: bag time only)
    f64 = "std_msgs/msg/Float64"
    for role, shift in (("gripper", 0.0), ("gripper_command", spec.command_lead_s)):
        t = _times(rng, spec.duration_s, spec.gripper_hz, 0.002)
        g = gripper_position(t + shift)

        def make_g(i: int, st: int, g: np.ndarray = g) -> bytes:
            return out.serialize(out.ts.types[f64](data=float(g[i])), f64)

        bags = start + np.round(t * NS).astype(np.int64) + rng.integers(200_000, 1_000_000, len(t))
        msgtypes[topics[role]] = f64
        add(role, np.zeros(len(t), np.int64), bags, make_g, g[:, None])

    # bursty base commands (geometry_msgs/Twist, no header)
    tw_t, tw_v = twist_command(spec)
    twist = "geometry_msgs/msg/Twist"

    def make_tw(i: int, st: int) -> bytes:
        v3 = out.ts.types["geometry_msgs/msg/Vector3"]
        msg = out.ts.types[twist](
            linear=v3(x=float(tw_v[i, 0]), y=0.0, z=0.0),
            angular=v3(x=0.0, y=0.0, z=float(tw_v[i, 1])),
        )
        return out.serialize(msg, twist)

    msgtypes[topics["cmd_vel"]] = twist
    add(
        "cmd_vel",
        np.zeros(len(tw_t), np.int64),
        start + np.round(tw_t * NS).astype(np.int64),
        make_tw,
        tw_v,
    )

    # odometry: the executed (clipped) command, 50 ms late
    t = _times(rng, spec.duration_s, spec.odom_hz, 0.0)
    executed = np.zeros((len(t), 2))
    for start_b, end_b, lin, ang in spec.cmd_bursts:
        on = (t - 0.05 >= start_b) & (t - 0.05 < end_b + 0.05)
        executed[on] = (np.clip(lin, -0.2, 0.2), np.clip(ang, -0.3, 0.3))
    odom = "nav_msgs/msg/Odometry"

    def make_odom(i: int, st: int) -> bytes:
        ts = out.ts.types
        v3 = ts["geometry_msgs/msg/Vector3"]
        pose = ts["geometry_msgs/msg/PoseWithCovariance"](
            pose=ts["geometry_msgs/msg/Pose"](
                position=ts["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=ts["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            ),
            covariance=np.zeros(36),
        )
        tw = ts["geometry_msgs/msg/TwistWithCovariance"](
            twist=ts[twist](
                linear=v3(x=float(executed[i, 0]), y=0.0, z=0.0),
                angular=v3(x=0.0, y=0.0, z=float(executed[i, 1])),
            ),
            covariance=np.zeros(36),
        )
        msg = ts[odom](
            header=out.header(st, "odom"), child_frame_id="base_link", pose=pose, twist=tw
        )
        return out.serialize(msg, odom)

    stamps = start + np.round(t * NS).astype(np.int64)
    msgtypes[topics["odom"]] = odom
    add("odom", stamps, stamps + 500_000, make_odom, executed)

    if spec.tf:
        _add_tf(out, spec, rng, start, add, msgtypes, topics)

    used = sorted({(tp, msgtypes[tp]) for _, _, tp, _ in events})
    out.open(used)
    events.sort(key=lambda e: (e[0], e[1]))
    n_parts = len(out.parts)
    bounds = np.linspace(0, len(events), n_parts + 1).astype(int)
    for part in range(n_parts):
        for bag_ns, _, topic, make in events[bounds[part] : bounds[part + 1]]:
            out.write(part, topic, bag_ns, make())
    out.close()
    if out.ros1 and spec.split_parts > 1:
        truth.path = out.part_paths[0]
    return truth


def _tf_message(out: _Out, stamp_ns: int, transforms: list[tuple[str, str, Any, Any]]) -> bytes:
    ts = out.ts.types
    msgs = [
        ts["geometry_msgs/msg/TransformStamped"](
            header=out.header(stamp_ns, parent),
            child_frame_id=child,
            transform=ts["geometry_msgs/msg/Transform"](
                translation=ts["geometry_msgs/msg/Vector3"](*map(float, xyz)),
                rotation=ts["geometry_msgs/msg/Quaternion"](*map(float, xyzw)),
            ),
        )
        for parent, child, xyz, xyzw in transforms
    ]
    return out.serialize(ts["tf2_msgs/msg/TFMessage"](transforms=msgs), "tf2_msgs/msg/TFMessage")


def _inverse(xyz: Any, xyzw: Any) -> tuple[np.ndarray, np.ndarray]:
    """The inverse transform (xyz, quaternion x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    r_inv = Rotation.from_quat(xyzw).inv()
    return -r_inv.apply(xyz), r_inv.as_quat()


def _add_tf(
    out: _Out,
    spec: BagSpec,
    rng: np.random.Generator,
    start: int,
    add: Callable[..., None],
    msgtypes: dict[str, str],
    topics: dict[str, str],
) -> None:
    """/tf_static once at the start (latched), /tf at tf_hz: odom -> base_link and base_link ->
    arm_link6 in one message per tick (as robot_state_publisher does)."""
    statics = static_transforms()
    if spec.tf_reversed:
        statics = [
            (child, parent, *_inverse(xyz, xyzw))
            if parent in (TF_BASE, "head_camera_link")
            else (parent, child, xyz, xyzw)
            for parent, child, xyz, xyzw in statics
        ]
    tf_type = "tf2_msgs/msg/TFMessage"
    msgtypes[topics["tf_static"]] = msgtypes[topics["tf"]] = tf_type
    add(
        "tf_static",
        np.array([start], np.int64),
        np.array([start + 1_000_000], np.int64),
        lambda i, st: _tf_message(out, st, statics),
    )
    t = _times(rng, spec.duration_s, spec.tf_hz, 0.0)
    if spec.tf_gap_s is not None:
        g0, gd = spec.tf_gap_s
        t = t[~((t >= g0) & (t < g0 + gd))]
    arm_xyz, arm_q = arm_transform(t)
    odom_xyz, odom_q = odom_transform(t)

    def make_tf(i: int, st: int) -> bytes:
        odom = [] if spec.tf_reversed else [("odom", TF_BASE, odom_xyz[i], odom_q[i])]
        return _tf_message(out, st, [*odom, (TF_BASE, "arm_link6", arm_xyz[i], arm_q[i])])

    stamps = start + np.round(t * NS).astype(np.int64)
    bags = stamps + rng.integers(500_000, 2_000_000, len(t))
    add("tf", stamps, bags, make_tf, np.concatenate([arm_xyz, arm_q], axis=1))


def truncate(path: Path, keep_fraction: float = 0.6) -> Path:
    """Cut a bag file (or a ROS2 folder's storage file) short, as a crashed recorder leaves it."""
    target = path
    if path.is_dir():
        target = next(p for p in sorted(path.iterdir()) if p.suffix in (".db3", ".mcap"))
    data = target.read_bytes()
    target.write_bytes(data[: int(len(data) * keep_fraction)])
    return target


def write_empty_bag(path: Path, fmt: str = "ros1") -> Path:
    """A bag with no connections and no messages (a recorder stopped before anything arrived)."""
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path):
            pass
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.SQLITE3 if fmt == "sqlite3" else StoragePlugin.MCAP
        with Writer(path, version=9, storage_plugin=plugin):
            pass
    return path
