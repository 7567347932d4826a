"""Low-dimensional messages (JointState, Float64/32, Twist, TwistStamped, Odometry, TFMessage)
parsed straight from their serialized bytes, ROS1 and CDR (ROS2, either byte order).

A teleoperation bag holds ~400 low-dimensional messages per second (150 Hz joint states, 100 Hz
commands, gripper and odometry at 50 Hz); rosbags' generic deserializer builds a full message
object for each at ~20-50 us, a quarter of the one-core conversion time. These parsers read
only the fields the converter uses, ~5x faster, and return objects with the same attribute
paths as rosbags' messages (`msg.header.stamp.sec`, `msg.name`, `msg.position`,
`msg.twist.twist.linear.x`, ...), so extraction code sees one kind of message.

`parse_lowdim` returns None for any other type and for bytes that do not parse exactly (wrong
lengths, trailing data): the caller then uses rosbags, whose error names what is wrong.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np


class Stamp(NamedTuple):
    sec: int
    nanosec: int


class Header(NamedTuple):
    stamp: Stamp
    frame_id: str


class JointState(NamedTuple):
    header: Header
    name: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


class Scalar(NamedTuple):
    data: float


class Vector3(NamedTuple):
    x: float
    y: float
    z: float


class Twist(NamedTuple):
    linear: Vector3
    angular: Vector3


class TwistStamped(NamedTuple):
    header: Header
    twist: Twist


class TwistWithCovariance(NamedTuple):
    twist: Twist


class Odometry(NamedTuple):
    header: Header
    child_frame_id: str
    twist: TwistWithCovariance


class Quaternion(NamedTuple):
    x: float
    y: float
    z: float
    w: float


class Transform(NamedTuple):
    translation: Vector3
    rotation: Quaternion


class TransformStamped(NamedTuple):
    header: Header
    child_frame_id: str
    transform: Transform


class TFMessage(NamedTuple):
    transforms: tuple[TransformStamped, ...]


class _Cursor:
    """Reads one message body: ROS1 (packed little endian) or CDR (aligned, either order)."""

    __slots__ = ("buf", "pos", "cdr", "u32", "i32", "f32", "f64", "f64x6", "f64x7", "np_f64")

    def __init__(self, raw: bytes | memoryview, ros1: bool) -> None:
        buf = memoryview(raw)
        little = True
        if not ros1:
            little = bool(buf[1] & 1)  # encapsulation: 0x0000 CDR_BE, 0x0001 CDR_LE
            buf = buf[4:]  # CDR alignment counts from the end of the encapsulation header
        e = "<" if little else ">"
        self.buf, self.pos, self.cdr = buf, 0, not ros1
        self.u32, self.i32, self.f32 = _STRUCTS[e + "I"], _STRUCTS[e + "i"], _STRUCTS[e + "f"]
        self.f64, self.f64x6, self.f64x7 = _STRUCTS[e + "d"], _STRUCTS[e + "6d"], _STRUCTS[e + "7d"]
        self.np_f64 = np.dtype(e + "f8")

    def align(self, n: int) -> None:
        if self.cdr:
            self.pos = (self.pos + n - 1) & -n

    def uint32(self) -> int:
        self.align(4)
        (v,) = self.u32.unpack_from(self.buf, self.pos)
        self.pos += 4
        return v

    def string(self) -> str:
        n = self.uint32()
        start = self.pos
        self.pos += n
        if self.pos > len(self.buf):
            raise ValueError("string past the end")
        # CDR strings carry their NUL terminator in the length; ROS1 strings do not.
        return bytes(self.buf[start : start + n - 1 if self.cdr and n else start + n]).decode()

    def header(self) -> Header:
        if not self.cdr:
            self.pos += 4  # uint32 seq (ROS1 only)
        self.align(4)
        sec = (self.i32 if self.cdr else self.u32).unpack_from(self.buf, self.pos)[0]
        (nsec,) = self.u32.unpack_from(self.buf, self.pos + 4)
        self.pos += 8
        return Header(Stamp(sec, nsec), self.string())

    def float64(self) -> float:
        self.align(8)
        (v,) = self.f64.unpack_from(self.buf, self.pos)
        self.pos += 8
        return v

    def float64_array(self) -> np.ndarray:
        n = self.uint32()
        if n:
            self.align(8)
        out = np.frombuffer(self.buf, dtype=self.np_f64, count=n, offset=self.pos)
        self.pos += 8 * n
        return out

    def twist(self) -> Twist:
        self.align(8)
        v = self.f64x6.unpack_from(self.buf, self.pos)
        self.pos += 48
        return Twist(Vector3(*v[:3]), Vector3(*v[3:]))

    def skip_float64(self, n: int) -> None:
        self.align(8)
        self.pos += 8 * n

    def done(self) -> bool:
        """The whole body was read (CDR may end with up to 7 bytes of alignment padding)."""
        rest = len(self.buf) - self.pos
        return rest == 0 or (self.cdr and 0 <= rest < 8)


_STRUCTS = {e + c: struct.Struct(e + c) for e in "<>" for c in ("I", "i", "d", "f", "6d", "7d")}
# JointState name lists repeat verbatim in every message: decode each distinct one once.
_NAMES: dict[bytes, tuple[str, ...]] = {}
_RECENT_NAMES: list[tuple[int, bytes, tuple[str, ...]]] = []  # (phase, bytes, names), latest first


def _names(c: _Cursor) -> tuple[str, ...]:
    start = c.pos
    # A topic's name list is the same bytes in every message: compare them with the lists
    # seen last before walking the strings (the walk is a third of a JointState's parse).
    # CDR pads to 4 bytes from the body's start: the same bytes parse alike at the same phase.
    phase = start % 4 if c.cdr else 0
    for key_phase, key, names in _RECENT_NAMES:
        end = start + len(key)
        if key_phase == phase and c.buf[start:end] == key:
            c.pos = end
            return names
    names = _walk_names(c)
    _RECENT_NAMES.insert(0, (phase, bytes(c.buf[start : c.pos]), names))
    del _RECENT_NAMES[4:]
    return names


def _walk_names(c: _Cursor) -> tuple[str, ...]:
    start = c.pos
    count = c.uint32()
    for _ in range(count):
        length = c.uint32()  # aligns, then reads: the new position already counts the prefix
        c.pos += length
    if c.pos > len(c.buf):
        raise ValueError("names past the end")
    key = bytes(c.buf[start : c.pos])
    names = _NAMES.get(key)
    if names is None:
        c.pos = start
        names = tuple(c.string() for _ in range(c.uint32()))
        if len(_NAMES) < 1024:
            _NAMES[key] = names
    return names


def _joint_state(c: _Cursor) -> JointState:
    header = c.header()
    names = _names(c)
    return JointState(header, names, c.float64_array(), c.float64_array(), c.float64_array())


def _float64(c: _Cursor) -> Scalar:
    return Scalar(c.float64())


def _float32(c: _Cursor) -> Scalar:
    c.align(4)
    (v,) = c.f32.unpack_from(c.buf, c.pos)
    c.pos += 4
    return Scalar(v)


def _twist_stamped(c: _Cursor) -> TwistStamped:
    return TwistStamped(c.header(), c.twist())


def _odometry(c: _Cursor) -> Odometry:
    header = c.header()
    child = c.string()
    c.skip_float64(3 + 4 + 36)  # pose.pose (position, orientation), pose.covariance
    twist = c.twist()
    c.skip_float64(36)  # twist.covariance
    return Odometry(header, child, TwistWithCovariance(twist))


def _tf_message(c: _Cursor) -> TFMessage:
    out = []
    for _ in range(c.uint32()):
        header = c.header()
        child = c.string()
        c.align(8)
        v = c.f64x7.unpack_from(c.buf, c.pos)  # translation x, y, z; rotation x, y, z, w
        c.pos += 56
        out.append(TransformStamped(header, child, Transform(Vector3(*v[:3]), Quaternion(*v[3:]))))
    return TFMessage(tuple(out))


_PARSERS: dict[str, Callable[[_Cursor], Any]] = {
    "sensor_msgs/msg/JointState": _joint_state,
    "std_msgs/msg/Float64": _float64,
    "std_msgs/msg/Float32": _float32,
    "geometry_msgs/msg/Twist": _Cursor.twist,
    "geometry_msgs/msg/TwistStamped": _twist_stamped,
    "nav_msgs/msg/Odometry": _odometry,
    # a TF topic's transforms (the tf package's ROS1 tfMessage has the same layout)
    "tf2_msgs/msg/TFMessage": _tf_message,
    "tf/msg/tfMessage": _tf_message,
}
PARSED_TYPES = tuple(_PARSERS)


def parse_lowdim(raw: bytes | memoryview, msgtype: str, ros1: bool) -> Any | None:
    """The message with rosbags' attribute layout, or None (other type, or bytes that do not
    parse exactly: let rosbags deserialize it and report)."""
    parser = _PARSERS.get(msgtype)
    if parser is None:
        return None
    try:
        c = _Cursor(raw, ros1)
        msg = parser(c)
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        return None
    return msg if c.done() else None
