"""One pass over a recording's bag: every mapped topic's messages into its stream, in bag order.

Low-dimensional topics (arm joints, gripper, base twist) are kept whole as values in the map's
joint order, then timed on the recorder clock (`time_lowdim`); camera infos are parsed only
when their body changes; image messages go to `images.ImageStreams`, which keeps only the
frames the grid needs; TF messages (a map with a tf section) go to `tf.TFRecords`."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.episode import CAMERA_NAMES
from geohat_data.sources.bags import align
from geohat_data.sources.bags.decode import CameraInfo, camera_info, header_stamp_ns
from geohat_data.sources.bags.images import ImageStream, ImageStreams
from geohat_data.sources.bags.lowdim import parse_lowdim
from geohat_data.sources.bags.reader import (
    BagError,
    Recording,
    check_counts,
    has_header,
    is_ros1,
    iter_raw,
    topic_table,
)
from geohat_data.sources.bags.tf import TFRecords
from geohat_data.sources.bags.topic_map import (
    ARRAY_TYPES,
    SCALAR_TYPES,
    BagMap,
    Roles,
    resolve_roles,
    resolve_tf,
)


@dataclass
class LowDim:
    """All messages of one low-dimensional topic: stamps, bag times, values (N, D)."""

    topic: str
    msgtype: str
    has_header: bool
    stamps: list[int] = field(default_factory=list)
    bags: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)
    extra: list[np.ndarray] = field(default_factory=list)  # joint velocities
    skipped: int = 0
    times: np.ndarray | None = None
    flags: np.ndarray | None = None
    fit: align.ClockFit | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.stamps, np.int64), np.asarray(self.bags, np.int64)


@dataclass
class RecordingStreams:
    """What the read pass gathered: the resolved roles and each role's stream."""

    roles: Roles
    images: ImageStreams
    lowdim: dict[str, LowDim]
    infos: dict[str, list[tuple[int, CameraInfo]]]  # camera -> (bag time, distinct infos)
    info_topics: dict[str, str]
    tf: TFRecords | None = None  # the map has a tf section
    tf_topics: list[tuple[str, str, bool]] = field(default_factory=list)  # (topic, type, static)
    start_ns: int = 0  # the recording's first bag time


# ------------------------------------------------------------------------------ extractors
def joint_extractor(names: list[str], topic: str, msgtype: str) -> Callable[[Any], tuple[Any, Any]]:
    """(positions (n,), velocities (n,) or NaN) in `names` order from a JointState or array."""
    n = len(names)
    cache: dict[tuple[str, ...], np.ndarray | None] = {}

    if msgtype in ARRAY_TYPES:

        def from_array(msg: Any) -> tuple[Any, Any]:
            data = np.asarray(msg.data, dtype=np.float64)
            if data.size < n:
                return None, None
            return data[:n], np.full(n, np.nan)

        return from_array

    def from_joint_state(msg: Any) -> tuple[Any, Any]:
        key = tuple(msg.name)
        idx = cache.get(key)
        if key not in cache:
            if not key:
                idx = np.arange(n) if len(msg.position) >= n else None
            else:
                lookup = {name: i for i, name in enumerate(key)}
                idx = (
                    np.array([lookup[j] for j in names])
                    if all(j in lookup for j in names)
                    else None
                )
            cache[key] = idx
        if idx is None:
            return None, None
        pos = np.asarray(msg.position, dtype=np.float64)
        vel = np.asarray(msg.velocity, dtype=np.float64)
        if pos.size <= int(idx.max()):
            return None, None
        v = vel[idx] if vel.size > int(idx.max()) else np.full(n, np.nan)
        return pos[idx], v

    return from_joint_state


def scalar_extractor(joint: str | None, msgtype: str) -> Callable[[Any], float | None]:
    """One value (e.g. the gripper's) from a scalar, an array's first value or a named joint."""
    if msgtype in SCALAR_TYPES:
        return lambda msg: float(msg.data)
    if msgtype in ARRAY_TYPES:
        return lambda msg: float(msg.data[0]) if len(msg.data) else None

    def from_joint_state(msg: Any) -> float | None:
        names = list(msg.name)
        if joint is not None:
            if joint not in names:
                return None
            i = names.index(joint)
        else:
            i = 0
        return float(msg.position[i]) if len(msg.position) > i else None

    return from_joint_state


def twist_extractor(msgtype: str) -> Callable[[Any], tuple[float, float]]:
    """(forward velocity, yaw rate) from an Odometry, TwistStamped or Twist."""
    if msgtype == "nav_msgs/msg/Odometry":
        return lambda m: (float(m.twist.twist.linear.x), float(m.twist.twist.angular.z))
    if msgtype == "geometry_msgs/msg/TwistStamped":
        return lambda m: (float(m.twist.linear.x), float(m.twist.angular.z))
    return lambda m: (float(m.linear.x), float(m.angular.z))


def _extractors(roles: Roles, bag_map: BagMap) -> dict[str, Callable]:
    out: dict[str, Callable] = {}
    for role, found in roles.items():
        if found is None:
            continue
        topic, msgtype = found
        if role in ("arm.state", "arm.command"):
            out[role] = joint_extractor(bag_map.joint_names, topic, msgtype)
        elif role.startswith("gripper."):
            part = role.split(".")[1]
            out[role] = scalar_extractor(bag_map.spec["gripper"][part].get("joint"), msgtype)
        elif role.startswith("base."):
            out[role] = twist_extractor(msgtype)
    return out


def _lowdim_message(ld: LowDim, role: str, msg: Any, bag_ns: int, fn: Callable) -> None:
    if role.startswith("arm."):
        pos, vel = fn(msg)
        if pos is None:
            ld.skipped += 1
            return
        ld.values.append(pos)
        ld.extra.append(vel)
    elif role.startswith("gripper."):
        value = fn(msg)
        if value is None or not math.isfinite(value):
            ld.skipped += 1
            return
        ld.values.append(np.array([value]))
    else:
        ld.values.append(np.asarray(fn(msg), dtype=np.float64))
    ld.stamps.append(header_stamp_ns(msg) if ld.has_header else 0)
    ld.bags.append(bag_ns)


# ------------------------------------------------------------------------------ the pass
def read_streams(reader: Any, rec: Recording, bag_map: BagMap) -> RecordingStreams:
    """Resolve the map's roles in the open bag `reader` and read every message of their topics
    once; image streams come back finished (every chosen frame decoded)."""
    table = topic_table(reader)
    roles = resolve_roles(table, bag_map, rec.path)
    tf_topics = resolve_tf(table, bag_map, rec.path)
    ros1 = is_ros1(reader)

    def deserialize(raw: bytes, topic: str, msgtype: str) -> Any:
        try:
            return reader.deserialize(raw, msgtype)
        except Exception as exc:
            raise BagError(rec.path, f"cannot deserialize a {msgtype} ({exc})", topic) from exc

    images = ImageStreams(rec.path, bag_map, deserialize)
    lowdim: dict[str, LowDim] = {}
    infos: dict[str, list[tuple[int, CameraInfo]]] = {cam: [] for cam in CAMERA_NAMES}
    info_topics: dict[str, str] = {}
    by_topic: dict[str, list[tuple[str, Any]]] = {}
    for role, found in roles.items():
        if found is None:
            continue
        topic, msgtype = found
        hdr = bag_map.use_header_stamps and has_header(reader, msgtype)
        cam, _, kind = role.partition(".")
        if kind in ("color", "depth"):
            target: Any = ImageStream(cam, kind, topic, msgtype, hdr)
            images.streams[role] = target
        elif kind == "camera_info":
            target = cam
            info_topics[cam] = topic
        else:
            target = LowDim(topic, msgtype, hdr)
            lowdim[role] = target
        by_topic.setdefault(topic, []).append((role, target))
    tf = TFRecords() if bag_map.camera_poses else None
    tf_types = {}
    for topic, msgtype, static in tf_topics:
        by_topic.setdefault(topic, []).append(("tf.static" if static else "tf.dynamic", tf))
        tf_types[topic] = msgtype
    extract = _extractors(roles, bag_map)
    counts: dict[str, int] = {}
    info_body: dict[str, bytes] = {}
    lazy = [st.topic for st in images.streams.values()]
    for topic, bag_ns, raw in iter_raw(reader, rec, list(by_topic), lazy=lazy):
        counts[topic] = counts.get(topic, 0) + 1
        for role, target in by_topic[topic]:
            if isinstance(target, ImageStream):
                images.message(target, raw, bag_ns, ros1)
            elif isinstance(target, TFRecords):
                msg = parse_lowdim(raw, tf_types[topic], ros1)
                if msg is None:
                    msg = deserialize(raw, topic, tf_types[topic])
                target.message(msg, bag_ns, static=role == "tf.static")
            elif isinstance(target, str):
                # Camera info repeats at the frame rate; only the header changes, so
                # only a message whose body differs from the previous one is parsed.
                body = bytes(raw[12:]) if ros1 else bytes(raw[:4]) + bytes(raw[12:])
                if body != info_body.get(target):
                    info_body[target] = body
                    msg = deserialize(raw, topic, roles[role][1])
                    infos[target].append((bag_ns, camera_info(msg, topic)))
            else:
                msg = parse_lowdim(raw, target.msgtype, ros1)
                if msg is None:  # another type, or malformed: rosbags says what is wrong
                    msg = deserialize(raw, topic, target.msgtype)
                _lowdim_message(target, role, msg, bag_ns, extract[role])
    check_counts(rec, {t: table[t][1] for t in by_topic}, counts)
    images.finish()
    return RecordingStreams(
        roles, images, lowdim, infos, info_topics, tf, tf_topics, int(reader.start_time)
    )


def time_lowdim(path: Path, bag_map: BagMap, lowdim: dict[str, LowDim]) -> None:
    """Fit every low-dimensional stream's clock and put its messages on the recorder clock."""
    for role, ld in lowdim.items():
        if not ld.bags:
            part = role.split(".")[1]
            wanted = (
                bag_map.joint_names
                if role.startswith("arm")
                else bag_map.spec["gripper"].get(part, {}).get("joint")
            )
            raise BagError(
                path,
                f"no usable message for {role} ({ld.skipped} messages lack {wanted})",
                ld.topic,
            )
        stamps, bags = ld.arrays()
        ld.fit = align.fit_clock(
            stamps,
            bags,
            has_header=ld.has_header,
            max_clock_offset_ns=bag_map.max_clock_offset_ns,
            max_jump_ns=bag_map.max_stamp_jump_ns,
        )
    synced = [ld.fit for ld in lowdim.values() if ld.fit.has_header and not ld.fit.foreign]
    ref = align.reference_latency(synced)
    for ld in lowdim.values():
        if ld.fit.foreign:
            align.set_reference_latency([ld.fit], ref)
        ld.times, ld.flags = align.corrected_times(*ld.arrays(), ld.fit)
