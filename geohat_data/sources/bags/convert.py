"""ROS bag recordings -> Episodes (one pass per bag) and a folder of recordings -> a dataset
(parallel over recordings, resumable by content hash, with a summary).

One recording is read once, in bag order. Low-dimensional topics are deserialized whole (a few
MB). Image messages are never held whole: after a one-second bootstrap that fits each camera
stream's clock and frame rate, a streaming selector keeps only the best candidate frame per 10 Hz
grid time and decodes it (crop, resize) when no later frame can be nearer, so only the frames the
grid needs are deserialized. Alignment rules: `align`; encodings and resampling: `decode`.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.config import ConfigError, load_file, resolve_pipeline
from geohat_data.embodiment import Embodiment
from geohat_data.episode import CAMERA_NAMES, CameraFrames, Episode
from geohat_data.geometry import MAX_DEPTH_M, POINTMAP_SCALE, pointmap_from_depth
from geohat_data.sources.bags import align
from geohat_data.sources.bags.decode import (
    CameraInfo,
    DecodeError,
    Resampler,
    camera_info,
    decode_color_native,
    decode_depth,
    header_stamp_ns,
    stamp_from_raw,
)
from geohat_data.sources.bags.lowdim import parse_lowdim
from geohat_data.sources.bags.reader import (
    BagError,
    LazyBlob,
    Recording,
    check_counts,
    find_recordings,
    has_header,
    is_ros1,
    iter_raw,
    open_reader,
    recording_digest,
    resolve_topic,
    topic_table,
)

SOURCE_NAME = "ros_bag"
DEFAULT_MAP = "airbot_woosh"
MAP_SCHEMA = "bag_map"
NS = align.NS
_BOOTSTRAP_NS = NS  # first second of each image stream: fit its clock and frame period
_FOREIGN_WAIT_NS = 3 * NS  # longest a foreign-clock stream waits for its siblings' fits
_MIN_POOL_RECORDINGS = 3  # fewer to convert: the default works in one process

_IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
_JOINT_TYPES = ("sensor_msgs/msg/JointState",)
_ARRAY_TYPES = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
_SCALAR_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32")
_TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
_ODOM_TYPES = ("nav_msgs/msg/Odometry", *_TWIST_TYPES)
_DEPTH_ENCODING_OF_FORMAT = {"16UC1": "16UC1", "mono16": "mono16", "32FC1": "32FC1"}


class BagConvertError(ValueError):
    """The inputs or the map cannot give a dataset at all (e.g. no recordings found)."""


# ---------------------------------------------------------------------------------- the map
@dataclass(frozen=True)
class BagMap:
    """A validated topic map (`pipelines/real/*.yaml`, schema `bag_map`) with its embodiment."""

    spec: dict[str, Any]
    path: str
    embodiment: Embodiment

    @property
    def name(self) -> str:
        return str(self.spec["name"])

    @property
    def joint_names(self) -> list[str]:
        return list(self.spec["arm"]["joint_names"])

    @property
    def image_size(self) -> tuple[int, int]:
        h, w = self.spec["image"]["size"]
        return int(h), int(w)

    @property
    def grid_period_ns(self) -> int:
        return int(round(NS / self.embodiment.control_hz))

    def t(self, key: str, default: float) -> float:
        return float(self.spec.get("time", {}).get(key, default))

    def camera_sizes(self) -> dict[str, dict[str, Any]]:
        h, w = self.image_size
        return {cam: {"height": h, "width": w} for cam in CAMERA_NAMES}


_TIME_DEFAULTS = {
    "stamps": "header",
    "image_tolerance": 0.5,
    "max_clock_offset_s": 0.5,
    "max_stamp_jump_s": 1.0,
    "max_gap_s": 0.5,
    "gap_policy": "split",
    "min_episode_steps": 10,
}


def load_bag_map(config: str | Path | dict[str, Any] | None = None) -> BagMap:
    """A topic map by name under `pipelines/real/`, a path, or an already loaded dict (default
    `airbot_woosh`), validated against `schemas/bag_map.schema.json`, with its embodiment checked
    to have the layout this converter writes: state = n joint positions, gripper, n joint
    velocities, 2 base velocities; action = n joint targets, gripper, 2 base velocities with the
    arm subspace the first n + 1 dims."""
    from geohat_data.config import validate_against

    if isinstance(config, dict):
        source = f"topic map '{config.get('name', '?')}'"
        validate_against(config, MAP_SCHEMA, source)
        spec = dict(config)
    else:
        path = resolve_pipeline("real", config or DEFAULT_MAP)
        source = str(path)
        spec = load_file(path, MAP_SCHEMA)
    spec = {**spec, "time": {**_TIME_DEFAULTS, **spec.get("time", {})}}
    try:
        embodiment = Embodiment.load(spec["embodiment"])
    except ConfigError as exc:
        raise ConfigError(f"{source}: at embodiment: {exc}") from exc
    n = len(spec["arm"]["joint_names"])
    if embodiment.action_dim != n + 3 or embodiment.state_dim != 2 * n + 3:
        raise ConfigError(
            f"{source}: at arm/joint_names: {n} joints give a {2 * n + 3}-dim state and a "
            f"{n + 3}-dim action, embodiment '{embodiment.name}' has {embodiment.state_dim} and "
            f"{embodiment.action_dim}"
        )
    if embodiment.arm_dims != list(range(n + 1)) or embodiment.base_dims != [n + 1, n + 2]:
        raise ConfigError(
            f"{source}: at embodiment: '{embodiment.name}' must have arm subspace 0..{n} (joints "
            f"+ gripper) and base [{n + 1}, {n + 2}]; has {embodiment.arm_dims} / "
            f"{embodiment.base_dims}"
        )
    for part in ("state", "command"):
        g = spec["gripper"].get(part)
        if g and g["range"][0] == g["range"][1]:
            raise ConfigError(f"{source}: at gripper/{part}/range: closed and open are equal")
    return BagMap(spec=spec, path=source, embodiment=embodiment)


# ----------------------------------------------------------------------------- low-dim data
@dataclass
class _LowDim:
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


def _joint_extractor(
    names: list[str], topic: str, msgtype: str
) -> Callable[[Any], tuple[Any, Any]]:
    """(positions (n,), velocities (n,) or NaN) in `names` order from a JointState or array."""
    n = len(names)
    cache: dict[tuple[str, ...], np.ndarray | None] = {}

    if msgtype in _ARRAY_TYPES:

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


def _scalar_extractor(joint: str | None, msgtype: str) -> Callable[[Any], float | None]:
    if msgtype in _SCALAR_TYPES:
        return lambda msg: float(msg.data)
    if msgtype in _ARRAY_TYPES:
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


def _twist_extractor(msgtype: str) -> Callable[[Any], tuple[float, float]]:
    if msgtype == "nav_msgs/msg/Odometry":
        return lambda m: (float(m.twist.twist.linear.x), float(m.twist.twist.angular.z))
    if msgtype == "geometry_msgs/msg/TwistStamped":
        return lambda m: (float(m.twist.linear.x), float(m.twist.angular.z))
    return lambda m: (float(m.linear.x), float(m.angular.z))


# ------------------------------------------------------------------------------ image streams
@dataclass
class _ImageStream:
    """One colour or depth stream: bootstrap buffer, clock, streaming frame selection."""

    camera: str
    kind: str  # color | depth
    topic: str
    msgtype: str
    has_header: bool
    boot: list[tuple[int, int, Any]] = field(default_factory=list)  # (stamp, bag, raw)
    clock: align.StreamClock | None = None
    selector: align.NearestSelector | None = None
    frames: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)  # k -> (time, img)
    resampler: Resampler | None = None
    src_size: tuple[int, int] | None = None
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    times: list[int] = field(default_factory=list)  # every message's corrected time
    encodings: set[str] = field(default_factory=set)
    decoded: int = 0

    @property
    def fitted(self) -> bool:
        return self.clock is not None

    @property
    def role(self) -> str:
        return f"{self.camera}.{self.kind}"


@dataclass
class _Grid:
    """Grid times and which steps still have every required value (with the reasons)."""

    times: np.ndarray
    start_ns: int
    end_ns: int
    keep: np.ndarray = field(init=False)
    dropped: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keep = np.ones(len(self.times), dtype=bool)

    def require(self, reason: str, ok: np.ndarray) -> None:
        """Drop the steps where `ok` is False, counting each dropped step once (first reason)."""
        miss = self.keep & ~np.asarray(ok, dtype=bool)
        if miss.any():
            self.dropped[reason] = self.dropped.get(reason, 0) + int(miss.sum())
        self.keep &= ~miss


@dataclass
class _Follower:
    """A follower stream (arm joints or gripper) with its values in dataset units."""

    stream: _LowDim
    values: np.ndarray
    max_age_s: float
    velocities: np.ndarray | None = None
    velocity_source: str = ""


def _normalize_gripper(raw: np.ndarray, rng: list[float]) -> np.ndarray:
    """Raw gripper values -> 0 (closed) .. 1 (open) from the map's [closed, open] range."""
    closed, opened = float(rng[0]), float(rng[1])
    return np.clip((raw - closed) / (opened - closed), 0.0, 1.0)


class _RecordingConverter:
    """Reads one recording and builds its Episodes; every failure is a BagError."""

    def __init__(self, recording: Recording, bag_map: BagMap, digest: str) -> None:
        self.rec = recording
        self.map = bag_map
        self.digest = digest
        self.spec = bag_map.spec
        self.period_ns = bag_map.grid_period_ns
        self.use_header = self.spec["time"]["stamps"] == "header"
        self.max_offset_ns = int(self.map.t("max_clock_offset_s", 0.5) * NS)
        self.max_jump_ns = int(self.map.t("max_stamp_jump_s", 1.0) * NS)

    # ------------------------------------------------------------------ roles and topics
    def _resolve(self, reader: Any) -> dict[str, tuple[str, str] | None]:
        table = topic_table(reader)
        if not table:
            raise BagError(self.rec.path, "the bag holds no topics (empty recording)")
        if sum(n for _, n in table.values()) == 0:
            raise BagError(self.rec.path, "the bag holds no messages (empty recording)")
        spec = self.spec
        wanted: dict[str, tuple[Any, bool, tuple[str, ...]]] = {}
        for cam in CAMERA_NAMES:
            c = spec["cameras"][cam]
            wanted[f"{cam}.color"] = (c["color"], True, _IMAGE_TYPES)
            wanted[f"{cam}.depth"] = (c["depth"], True, _IMAGE_TYPES)
            wanted[f"{cam}.camera_info"] = (c["camera_info"], True, ("sensor_msgs/msg/CameraInfo",))
        wanted["arm.state"] = (spec["arm"]["state"]["topic"], True, _JOINT_TYPES)
        cmd = spec["arm"].get("command")
        if cmd:
            wanted["arm.command"] = (cmd["topic"], False, (*_JOINT_TYPES, *_ARRAY_TYPES))
        grip_types = (*_SCALAR_TYPES, *_ARRAY_TYPES, *_JOINT_TYPES)
        wanted["gripper.state"] = (spec["gripper"]["state"]["topic"], True, grip_types)
        if spec["gripper"].get("command"):
            wanted["gripper.command"] = (spec["gripper"]["command"]["topic"], False, grip_types)
        base = spec["base"]
        if base.get("command"):
            wanted["base.command"] = (
                base["command"]["topic"],
                bool(base["command"].get("required", False)),
                _TWIST_TYPES,
            )
        if base.get("state"):
            wanted["base.state"] = (
                base["state"]["topic"],
                bool(base["state"].get("required", False)),
                _ODOM_TYPES,
            )
        roles: dict[str, tuple[str, str] | None] = {}
        for role, (candidates, required, types) in wanted.items():
            topic = resolve_topic(table, candidates)
            names = [candidates] if isinstance(candidates, str) else list(candidates)
            if topic is None or table[topic][1] == 0:
                if required:
                    have = sorted(table)
                    raise BagError(
                        self.rec.path,
                        f"missing ({role}); none of {names} is recorded with messages. The bag "
                        f"has: {have}. Map the topic in a copy of {self.map.path} and pass it "
                        "with --config",
                        names[0] if len(names) == 1 else "/".join(names),
                    )
                roles[role] = None
                continue
            msgtype = table[topic][0]
            if msgtype not in types:
                raise BagError(
                    self.rec.path,
                    f"message type {msgtype} is not supported for {role} (expected one of "
                    f"{list(types)})",
                    topic,
                )
            roles[role] = (topic, msgtype)
        return roles

    # -------------------------------------------------------------------------- reading
    def run(self) -> tuple[list[Episode], dict[str, Any]]:
        t0 = time.perf_counter()
        with open_reader(self.rec) as reader:
            roles = self._resolve(reader)
            ros1 = is_ros1(reader)
            self.reader = reader
            table = topic_table(reader)
            images: dict[str, _ImageStream] = {}
            lowdim: dict[str, _LowDim] = {}
            infos: dict[str, list[tuple[int, CameraInfo]]] = {cam: [] for cam in CAMERA_NAMES}
            info_topics: dict[str, str] = {}
            by_topic: dict[str, list[tuple[str, Any]]] = {}
            for role, found in roles.items():
                if found is None:
                    continue
                topic, msgtype = found
                hdr = self.use_header and has_header(reader, msgtype)
                cam, _, kind = role.partition(".")
                if kind in ("color", "depth"):
                    target: Any = _ImageStream(cam, kind, topic, msgtype, hdr)
                    images[role] = target
                elif kind == "camera_info":
                    target = cam
                    info_topics[cam] = topic
                else:
                    target = _LowDim(topic, msgtype, hdr)
                    lowdim[role] = target
                by_topic.setdefault(topic, []).append((role, target))
            extract = self._extractors(roles)
            counts: dict[str, int] = {}
            info_body: dict[str, bytes] = {}
            lazy = [st.topic for st in images.values()]
            for topic, bag_ns, raw in iter_raw(reader, self.rec, list(by_topic), lazy=lazy):
                counts[topic] = counts.get(topic, 0) + 1
                for role, target in by_topic[topic]:
                    if isinstance(target, _ImageStream):
                        self._image_message(target, images, raw, bag_ns, ros1)
                    elif isinstance(target, str):
                        # Camera info repeats at the frame rate; only the header changes, so
                        # only a message whose body differs from the previous one is parsed.
                        body = bytes(raw[12:]) if ros1 else bytes(raw[:4]) + bytes(raw[12:])
                        if body != info_body.get(target):
                            info_body[target] = body
                            msg = self._deserialize(raw, topic, roles[role][1])
                            infos[target].append((bag_ns, camera_info(msg, topic)))
                    else:
                        msg = parse_lowdim(raw, target.msgtype, ros1)
                        if msg is None:  # another type, or malformed: rosbags says what is wrong
                            msg = self._deserialize(raw, topic, target.msgtype)
                        self._lowdim_message(target, role, msg, bag_ns, extract[role])
            check_counts(self.rec, {t: table[t][1] for t in by_topic}, counts)
            self._finish_images(images)
            read_s = time.perf_counter() - t0
            episodes, report = self._build(roles, images, lowdim, infos, info_topics)
        report["timing_s"] = {
            "read_decode": round(read_s, 3),
            "total": round(time.perf_counter() - t0, 3),
        }
        return episodes, report

    def _deserialize(self, raw: bytes, topic: str, msgtype: str) -> Any:
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as exc:
            raise BagError(self.rec.path, f"cannot deserialize a {msgtype} ({exc})", topic) from exc

    def _extractors(self, roles: dict[str, tuple[str, str] | None]) -> dict[str, Callable]:
        out: dict[str, Callable] = {}
        for role, found in roles.items():
            if found is None:
                continue
            topic, msgtype = found
            if role in ("arm.state", "arm.command"):
                out[role] = _joint_extractor(self.map.joint_names, topic, msgtype)
            elif role.startswith("gripper."):
                part = role.split(".")[1]
                out[role] = _scalar_extractor(self.spec["gripper"][part].get("joint"), msgtype)
            elif role.startswith("base."):
                out[role] = _twist_extractor(msgtype)
        return out

    def _lowdim_message(self, ld: _LowDim, role: str, msg: Any, bag_ns: int, fn: Callable) -> None:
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

    # ---------------------------------------------------------------------- image flow
    def _image_message(
        self, st: _ImageStream, images: dict[str, _ImageStream], raw: bytes, bag_ns: int, ros1: bool
    ) -> None:
        st.count += 1
        head = raw.head if isinstance(raw, LazyBlob) else raw
        stamp = stamp_from_raw(head, ros1) if st.has_header else 0
        if st.clock is None:
            st.boot.append((stamp, bag_ns, raw))
            span = bag_ns - st.boot[0][1]
            if span >= _BOOTSTRAP_NS:
                self._fit(st)
            self._release_waiting(images, bag_ns)
            return
        if st.selector is None:  # fitted, waiting for the reference latency
            st.boot.append((stamp, bag_ns, raw))
            self._release_waiting(images, bag_ns)
            return
        self._select(st, stamp, bag_ns, raw)

    def _fit(self, st: _ImageStream) -> None:
        stamps = np.array([s for s, _, _ in st.boot], dtype=np.int64)
        bags = np.array([b for _, b, _ in st.boot], dtype=np.int64)
        fit = align.fit_clock(
            stamps,
            bags,
            has_header=st.has_header,
            max_clock_offset_ns=self.max_offset_ns,
            max_jump_ns=self.max_jump_ns,
            window_ns=_BOOTSTRAP_NS,
        )
        st.clock = align.StreamClock(fit)

    def _release_waiting(
        self, images: dict[str, _ImageStream], now_ns: int, final: bool = False
    ) -> None:
        """Start selection on fitted streams: synced ones at once, foreign ones once every image
        stream is fitted (their correction needs the synced streams' latency)."""
        pending = [s for s in images.values() if s.clock is not None and s.selector is None]
        if not pending:
            return
        all_fitted = all(s.fitted for s in images.values())
        for st in pending:
            fit = st.clock.fit
            waited = now_ns - st.boot[0][1] if st.boot else 0
            if fit.foreign and not (all_fitted or final or waited > _FOREIGN_WAIT_NS):
                continue
            if fit.foreign:
                fits = [s.clock.fit for s in images.values() if s.fitted]
                align.set_reference_latency([fit], align.reference_latency(fits))
            period = fit.period_ns or int(NS / 30)
            tol = int(self.map.t("image_tolerance", 0.5) * period)
            st.selector = align.NearestSelector(self.period_ns, tol)
            buffered, st.boot = st.boot, []
            for stamp, bag, raw in buffered:
                self._select(st, stamp, bag, raw)

    def _select(self, st: _ImageStream, stamp: int, bag_ns: int, raw: bytes) -> None:
        t = st.clock.time(stamp, bag_ns)
        st.times.append(t)
        st.first_ns = t if st.first_ns is None else min(st.first_ns, t)
        st.last_ns = t if st.last_ns is None else max(st.last_ns, t)
        for k, chosen_ns, item in align.NearestSelector.unwrap(st.selector.offer(t, raw)):
            st.frames[k] = (chosen_ns, self._decode(st, item))

    def _finish_images(self, images: dict[str, _ImageStream]) -> None:
        for st in images.values():
            if st.clock is None and st.boot:
                self._fit(st)
        self._release_waiting(images, 0, final=True)
        for st in images.values():
            if st.selector is not None:
                for k, chosen_ns, item in align.NearestSelector.unwrap(st.selector.flush()):
                    st.frames[k] = (chosen_ns, self._decode(st, item))

    def _decode(self, st: _ImageStream, raw: bytes | LazyBlob) -> np.ndarray:
        if isinstance(raw, LazyBlob):
            try:
                raw = raw.load()
            except Exception as exc:
                raise BagError(self.rec.path, f"reading failed ({exc})", st.topic) from exc
        msg = self._deserialize(raw, st.topic, st.msgtype)
        st.decoded += 1
        cam_spec = self.spec["cameras"][st.camera]
        try:
            if st.kind == "color":
                pix, bgr = decode_color_native(msg, st.msgtype, st.topic)
            else:
                pix = decode_depth(
                    msg, st.msgtype, st.topic, float(cam_spec.get("depth_scale_m", 0.001))
                )
                self._check_depth_encoding(st, msg, cam_spec)
                bgr = False
            size = (int(pix.shape[1]), int(pix.shape[0]))
            if st.resampler is None:
                img = self.spec["image"]
                st.src_size = size
                st.resampler = Resampler.build(
                    size,
                    (self.map.image_size[1], self.map.image_size[0]),
                    img.get("crop", "center"),
                    img.get("depth_resize", "nearest"),
                )
            elif size != st.src_size:
                raise DecodeError(
                    f"topic {st.topic}: frame is {size[0]}x{size[1]}, earlier frames are "
                    f"{st.src_size[0]}x{st.src_size[1]}"
                )
            if st.kind == "color":
                return st.resampler.color(pix, bgr)
            return st.resampler.depth(pix)
        except (DecodeError, ValueError) as exc:
            raise BagError(
                self.rec.path, str(exc).removeprefix(f"topic {st.topic}: "), st.topic
            ) from exc

    def _check_depth_encoding(self, st: _ImageStream, msg: Any, cam_spec: dict[str, Any]) -> None:
        want = cam_spec.get("depth_encoding", "auto")
        if st.msgtype.endswith("CompressedImage"):
            have = "compressedDepth" if "compresseddepth" in str(msg.format).lower() else "png"
        else:
            have = str(msg.encoding)
        st.encodings.add(have)
        if want != "auto" and have != want:
            raise DecodeError(
                f"topic {st.topic}: depth encoding is '{have}', the map requires '{want}'"
            )

    # --------------------------------------------------------------------------- building
    def _lowdim_times(self, lowdim: dict[str, _LowDim]) -> None:
        """Fit every low-dimensional stream's clock and put its messages on the recorder clock."""
        for role, ld in lowdim.items():
            if not ld.bags:
                part = role.split(".")[1]
                wanted = (
                    self.map.joint_names
                    if role.startswith("arm")
                    else self.spec["gripper"].get(part, {}).get("joint")
                )
                raise BagError(
                    self.rec.path,
                    f"no usable message for {role} ({ld.skipped} messages lack {wanted})",
                    ld.topic,
                )
            stamps, bags = ld.arrays()
            ld.fit = align.fit_clock(
                stamps,
                bags,
                has_header=ld.has_header,
                max_clock_offset_ns=self.max_offset_ns,
                max_jump_ns=self.max_jump_ns,
            )
        synced = [ld.fit for ld in lowdim.values() if ld.fit.has_header and not ld.fit.foreign]
        ref = align.reference_latency(synced)
        for ld in lowdim.values():
            if ld.fit.foreign:
                align.set_reference_latency([ld.fit], ref)
            ld.times, ld.flags = align.corrected_times(*ld.arrays(), ld.fit)

    def _intrinsics(
        self,
        images: dict[str, _ImageStream],
        infos: dict[str, list[tuple[int, CameraInfo]]],
        info_topics: dict[str, str],
    ) -> dict[str, np.ndarray]:
        """Per camera the output K, from one CameraInfo that stays the same over the recording
        and describes the images' size."""
        out: dict[str, np.ndarray] = {}
        for cam in CAMERA_NAMES:
            topic = info_topics[cam]
            if not infos[cam]:
                raise BagError(self.rec.path, "no CameraInfo message", topic)
            first = infos[cam][0][1]
            for _, info in infos[cam][1:]:
                if not info.same_as(first):
                    raise BagError(
                        self.rec.path,
                        f"inconsistent camera info: K {np.round(first.matrix, 3).tolist()} "
                        f"{first.width}x{first.height} changes to "
                        f"{np.round(info.matrix, 3).tolist()} {info.width}x{info.height} within "
                        "the recording",
                        topic,
                    )
            for kind in ("color", "depth"):
                st = images[f"{cam}.{kind}"]
                if st.src_size is not None and st.src_size != (first.width, first.height):
                    raise BagError(
                        self.rec.path,
                        f"inconsistent camera info: it describes {first.width}x{first.height} "
                        f"images, {st.topic} holds {st.src_size[0]}x{st.src_size[1]}"
                        + (" (is the depth aligned to colour?)" if kind == "depth" else ""),
                        topic,
                    )
            color = images[f"{cam}.color"]
            if color.resampler is None:
                raise BagError(self.rec.path, "no colour frame near any grid time", color.topic)
            out[cam] = color.resampler.intrinsics(first.matrix)
        return out

    def _grid(self, images: dict[str, _ImageStream], required: list[_LowDim]) -> _Grid:
        """The grid over the window every required stream covers."""
        firsts, lasts = [], []
        for st in images.values():
            if st.first_ns is None:
                raise BagError(self.rec.path, f"no frame of {st.role} could be timed", st.topic)
            firsts.append(st.first_ns)
            lasts.append(st.last_ns)
        for ld in required:
            firsts.append(int(ld.times.min()))
            lasts.append(int(ld.times.max()))
        start_ns, end_ns = max(firsts), min(lasts)
        grid = align.make_grid(start_ns, end_ns, self.period_ns)
        if grid.size == 0:
            spans = ", ".join(
                f"{s.role} {(s.first_ns - start_ns) / NS:+.2f}..{(s.last_ns - start_ns) / NS:+.2f} s"
                for s in images.values()
            )
            raise BagError(
                self.rec.path,
                f"the required streams never overlap in time (no common window): {spans}",
            )
        return _Grid(grid, start_ns, end_ns)

    def _images_on_grid(
        self, images: dict[str, _ImageStream], g: _Grid
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(rgb per camera, small depth per camera, chosen frame time per stream) on the grid."""
        ks = (g.times // self.period_ns).tolist()
        rgb: dict[str, np.ndarray] = {}
        depth: dict[str, np.ndarray] = {}
        chosen: dict[str, np.ndarray] = {}
        for role, st in images.items():
            if not st.frames:
                raise BagError(self.rec.path, f"no {role} frame near any grid time", st.topic)
            hits = [st.frames.get(k) for k in ks]
            g.require(f"no {role} frame within tolerance", np.array([h is not None for h in hits]))
            chosen[role] = np.array([h[0] if h else 0 for h in hits], dtype=np.int64)
            sample = next(iter(st.frames.values()))[1]
            arr = np.zeros((len(ks), *sample.shape), dtype=sample.dtype)
            for i, hit in enumerate(hits):
                if hit is not None:
                    arr[i] = hit[1]
            (rgb if st.kind == "color" else depth)[st.camera] = arr
        return rgb, depth, chosen

    @staticmethod
    def _asof_values(
        ld: _LowDim, values: np.ndarray, times: np.ndarray, max_age_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(values as-of `times`, 0 where missing; found mask)."""
        i = align.asof(ld.times, times, int(float(max_age_s) * NS))
        ok = i >= 0
        out = np.zeros((len(times), *values.shape[1:]))
        out[ok] = values[i[ok]]
        return out, ok

    def _followers(self, lowdim: dict[str, _LowDim]) -> dict[str, _Follower]:
        """The follower's arm and gripper streams with their values (state and fallbacks)."""
        spec = self.spec
        js = lowdim["arm.state"]
        q_all = np.asarray(js.values, dtype=np.float64)
        dq_all = np.asarray(js.extra, dtype=np.float64)
        vel_source = "recorded"
        if not np.all(np.isfinite(dq_all)):
            # The driver left JointState.velocity empty: differentiate the positions.
            vel_source = "differentiated"
            order = np.argsort(js.times, kind="stable")
            t_s = js.times[order] / NS
            dq_sorted = np.zeros_like(q_all)
            if len(t_s) >= 2 and np.all(np.diff(t_s) > 0):
                dq_sorted = np.gradient(q_all[order], t_s, axis=0)
            dq_all = np.empty_like(dq_sorted)
            dq_all[order] = dq_sorted
        grip_spec = spec["gripper"]["state"]
        gs = lowdim["gripper.state"]
        g_all = _normalize_gripper(np.asarray(gs.values, np.float64)[:, 0], grip_spec["range"])
        return {
            "arm": _Follower(
                js, q_all, spec["arm"]["state"].get("max_age_s", 0.05), dq_all, vel_source
            ),
            "gripper": _Follower(gs, g_all, grip_spec.get("max_age_s", 0.2)),
        }

    def _state_on_grid(
        self, lowdim: dict[str, _LowDim], g: _Grid, followers: dict[str, _Follower]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """(state (G, 2n + 3): joint positions, gripper, joint velocities, base velocity;
        report)."""
        arm, grip_f = followers["arm"], followers["gripper"]
        q, ok = self._asof_values(arm.stream, arm.values, g.times, arm.max_age_s)
        g.require("arm state older than max_age_s", ok)
        dq, _ = self._asof_values(arm.stream, arm.velocities, g.times, arm.max_age_s)
        grip, ok = self._asof_values(grip_f.stream, grip_f.values, g.times, grip_f.max_age_s)
        g.require("gripper state older than max_age_s", ok)

        base_state, source = np.zeros((len(g.times), 2)), "none (zeros)"
        if "base.state" in lowdim:
            bs = lowdim["base.state"]
            age = self.spec["base"]["state"].get("max_age_s", 0.2)
            base_state, ok = self._asof_values(bs, np.asarray(bs.values, np.float64), g.times, age)
            g.require("base state older than max_age_s", ok)
            source = bs.topic
        state = np.concatenate([q, grip[:, None], dq, base_state], axis=1)
        return state, {"base_state": source, "joint_velocity": arm.velocity_source}

    def _actions_on_grid(
        self, lowdim: dict[str, _LowDim], g: _Grid, followers: dict[str, _Follower]
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """(action (G, n + 3): joint targets, gripper target, base velocity; report)."""
        spec = self.spec
        nxt_times = g.times + self.period_ns
        report: dict[str, Any] = {}
        parts = []
        for part in ("arm", "gripper"):
            f = followers[part]
            nxt, nxt_ok = self._asof_values(f.stream, f.values, nxt_times, f.max_age_s)
            cmd_spec = spec[part].get("command") or {}
            ld = lowdim.get(f"{part}.command")
            if spec["actions"][part] == "next_state" or ld is None:
                why = "configured" if ld is not None else "no command topic in the bag"
                action, ok = nxt, nxt_ok
                report[part] = {"source": f"next_state ({why})", "fallback_steps": int(ok.sum())}
            else:
                values = np.asarray(ld.values, dtype=np.float64)
                if part == "gripper":
                    values = _normalize_gripper(values[:, 0], cmd_spec["range"])
                action, fresh = self._asof_values(
                    ld, values, g.times, cmd_spec.get("max_age_s", 0.2)
                )
                # A stale command: the follower's state one step later is what was reached.
                use_next = ~fresh & nxt_ok
                action[use_next] = nxt[use_next]
                ok = fresh | nxt_ok
                report[part] = {"source": ld.topic, "fallback_steps": int(use_next.sum())}
            g.require(f"no {part} action (command stale and no next state)", ok)
            parts.append(action.reshape(len(g.times), -1))

        base = spec["base"]
        limits = np.array([base["max_linear_mps"], base["max_angular_radps"]])
        if spec["actions"]["base"] == "next_state":
            if "base.state" not in lowdim:
                raise BagError(
                    self.rec.path, "actions.base is next_state but the bag has no base state topic"
                )
            bs = lowdim["base.state"]
            raw, ok = self._asof_values(
                bs,
                np.asarray(bs.values, np.float64),
                nxt_times,
                base["state"].get("max_age_s", 0.2),
            )
            g.require("no base action (no next base state)", ok)
            clipped = int(np.count_nonzero(np.abs(raw) > limits))
            base_action = np.clip(raw, -limits, limits)
            report["base"] = {"source": f"next_state ({bs.topic})", "clipped_values": clipped}
        elif "base.command" in lowdim:
            bc = lowdim["base.command"]
            timeout_ns = int(float(base["command"].get("timeout_s", 0.5)) * NS)
            base_action, live, clipped = align.held(
                bc.times, np.asarray(bc.values, dtype=np.float64), g.times, timeout_ns, limits
            )
            report["base"] = {
                "source": bc.topic,
                "held_steps": int((live & g.keep).sum()),
                "zero_after_timeout_steps": int((~live & g.keep).sum()),
                "clipped_values": clipped,
            }
        else:
            base_action = np.zeros((len(g.times), 2))
            report["base"] = {
                "source": "none (zeros): no base command topic in the bag",
                "clipped_values": 0,
            }
        return np.concatenate([*parts, base_action], axis=1), report

    def _segments(
        self, g: _Grid, images: dict[str, _ImageStream], required: list[_LowDim]
    ) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, Any]]:
        """(pieces kept, pieces too short, stream gaps): kept steps split at long gaps."""
        max_gap_ns = int(self.map.t("max_gap_s", 0.5) * NS)
        min_steps = int(self.spec["time"]["min_episode_steps"])
        parts = align.segments(g.times, g.keep, max_gap_ns)
        gaps = self._gaps(images, required, g.start_ns, g.end_ns, max_gap_ns)
        if self.spec["time"]["gap_policy"] == "reject" and len(parts) > 1:
            where = "; ".join(
                f"{(g.times[a[-1]] - g.start_ns) / NS:.2f}..{(g.times[b[0]] - g.start_ns) / NS:.2f} s"
                for a, b in zip(parts[:-1], parts[1:], strict=True)
            )
            raise BagError(
                self.rec.path,
                f"gaps longer than max_gap_s {self.map.t('max_gap_s', 0.5)} s without usable data "
                f"at {where} (gap_policy: reject); stream gaps: {gaps}",
            )
        short = [p for p in parts if p.size < min_steps]
        parts = [p for p in parts if p.size >= min_steps]
        if not parts:
            raise BagError(
                self.rec.path,
                f"no stretch of at least {min_steps} usable steps ({int(g.keep.sum())} of "
                f"{len(g.times)} grid steps usable; dropped: {g.dropped}; stream gaps: {gaps})",
            )
        return parts, short, gaps

    def _build(
        self,
        roles: dict[str, tuple[str, str] | None],
        images: dict[str, _ImageStream],
        lowdim: dict[str, _LowDim],
        infos: dict[str, list[tuple[int, CameraInfo]]],
        info_topics: dict[str, str],
    ) -> tuple[list[Episode], dict[str, Any]]:
        """Episodes (one per piece between long gaps) and the sync report."""
        self._lowdim_times(lowdim)
        intrinsics = self._intrinsics(images, infos, info_topics)
        required = [lowdim["arm.state"], lowdim["gripper.state"]]
        if "base.state" in lowdim and self.spec["base"]["state"].get("required", False):
            required.append(lowdim["base.state"])
        g = self._grid(images, required)
        rgb, depth, chosen = self._images_on_grid(images, g)
        followers = self._followers(lowdim)
        state, state_report = self._state_on_grid(lowdim, g, followers)
        action, action_report = self._actions_on_grid(lowdim, g, followers)
        n = len(self.map.joint_names)
        assert state.shape[1] == 2 * n + 3 and action.shape[1] == n + 3
        g.require(
            "non-finite state or action",
            np.all(np.isfinite(state), axis=1) & np.all(np.isfinite(action), axis=1),
        )
        parts, short, gaps = self._segments(g, images, required)
        sync = self._sync_report(images, lowdim, chosen, g, parts, short, gaps)
        sync.update(actions=action_report, **state_report)
        cameras_meta = {
            cam: {
                **images[f"{cam}.color"].resampler.describe(),
                "source_intrinsic_cv": infos[cam][0][1].matrix.tolist(),
                "distortion_model": infos[cam][0][1].distortion_model,
                # PointMaps use the pinhole K: RealSense colour distortion is small.
                "distortion_ignored": bool(np.any(np.abs(infos[cam][0][1].D) > 0)),
            }
            for cam in CAMERA_NAMES
        }
        episodes = []
        for i, part in enumerate(parts):
            cams = {}
            for cam in CAMERA_NAMES:
                d = depth[cam][part]
                pm, valid = pointmap_from_depth(
                    d,
                    intrinsics[cam],
                    scale=POINTMAP_SCALE,
                    max_depth_m=MAX_DEPTH_M,
                    depth_unit="mm" if np.issubdtype(d.dtype, np.integer) else "m",
                )
                cams[cam] = CameraFrames(
                    rgb=np.ascontiguousarray(rgb[cam][part]),
                    pointmap=pm,
                    pointmap_valid=valid,
                    intrinsic_cv=intrinsics[cam],
                )
            meta = {
                "source": SOURCE_NAME,
                "source_file": str(self.rec.path),
                "source_files": [str(p) for p in self.rec.paths],
                "source_digest": self.digest,
                "source_size_bytes": self.rec.size_bytes(),
                "recording": self.rec.name,
                "storage": self.rec.storage,
                "segment": i,
                "segments_total": len(parts),
                "start_time_ns": int(g.times[part[0]]),
                "end_time_ns": int(g.times[part[-1]]),
                # Grid time of every step (steps dropped inside the episode leave holes).
                "step_time_ns": g.times[part].tolist(),
                "grid_hz": self.map.embodiment.control_hz,
                "topic_map": self.map.name,
                "topics": {role: (v[0] if v else None) for role, v in roles.items()},
                "cameras": cameras_meta,
                "sync": {**sync, "segment_steps": int(part.size)},
            }
            ep = Episode(
                cameras=cams,
                state=np.ascontiguousarray(state[part], dtype=np.float32),
                action=np.ascontiguousarray(action[part], dtype=np.float32),
                meta=meta,
            )
            ep.check(image_size=self.map.image_size)
            episodes.append(ep)
        return episodes, sync

    def _gaps(
        self,
        images: dict[str, _ImageStream],
        required: list[_LowDim],
        start_ns: int,
        end_ns: int,
        max_gap_ns: int,
    ) -> dict[str, list[dict[str, float]]]:
        """Per required stream, its intervals without messages longer than max_gap_ns."""
        out: dict[str, list[dict[str, float]]] = {}
        streams = [(st.topic, np.asarray(st.times)) for st in images.values()]
        streams += [(ld.topic, ld.times) for ld in required]
        for topic, times in streams:
            gaps = align.find_gaps(times, start_ns, end_ns, max_gap_ns)
            if gaps:
                out[topic] = gaps
        return out

    def _sync_report(
        self,
        images: dict[str, _ImageStream],
        lowdim: dict[str, _LowDim],
        chosen: dict[str, np.ndarray],
        g: _Grid,
        parts: list[np.ndarray],
        short: list[np.ndarray],
        gaps: dict[str, Any],
    ) -> dict[str, Any]:
        def stats_ms(x: np.ndarray) -> dict[str, float]:
            if x.size == 0:
                return {}
            return {
                "mean_abs": round(float(np.mean(np.abs(x))) / 1e6, 3),
                "max_abs": round(float(np.max(np.abs(x))) / 1e6, 3),
            }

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
                "grid_error_ms": stats_ms(chosen[role][k] - g.times[k]),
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
            "camera_skew_ms": stats_ms(chosen["head.color"][k] - chosen["wrist.color"][k]),
            "color_depth_skew_ms": {
                cam: stats_ms(chosen[f"{cam}.color"][k] - chosen[f"{cam}.depth"][k])
                for cam in CAMERA_NAMES
            },
            "stream_gaps": gaps,
            "streams": streams,
        }


# ------------------------------------------------------------------------------- one recording
@dataclass
class RecordingResult:
    """What converting one recording gave: its episodes, or the error that stopped it."""

    recording: Recording
    digest: str
    episodes: list[Episode] = field(default_factory=list)
    sync: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def convert_recording(
    recording: Recording, bag_map: BagMap | None = None, *, digest: str | None = None
) -> RecordingResult:
    """Read one recording into its Episodes (more than one where gaps split it); a bad
    recording gives a result with `error` set (naming file and topic), never a raise."""
    bag_map = bag_map or load_bag_map()
    t0 = time.perf_counter()
    digest = digest or recording_digest(recording)
    try:
        episodes, sync = _RecordingConverter(recording, bag_map, digest).run()
    except BagError as exc:
        return RecordingResult(recording, digest, error=str(exc), seconds=time.perf_counter() - t0)
    except MemoryError:
        raise
    except Exception as exc:  # an unforeseen failure inside one bag must not stop the others
        return RecordingResult(
            recording,
            digest,
            error=f"{recording.path}: unexpected {type(exc).__name__}: {exc}",
            seconds=time.perf_counter() - t0,
        )
    return RecordingResult(recording, digest, episodes, sync, seconds=time.perf_counter() - t0)


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from geohat_data.sources.bags import decode

    if decode._CV2 is not None:
        decode._CV2.setNumThreads(1)  # one process per core: no nested thread pools


def _worker(recording: Recording, spec: dict[str, Any], digest: str) -> RecordingResult:
    return convert_recording(recording, load_bag_map(spec), digest=digest)


# ------------------------------------------------------------------------------- the folder
@dataclass
class BagConvertReport:
    """What happened to every recording of one `convert_bags` run."""

    out_path: str
    recordings: int = 0
    converted: int = 0
    skipped_existing: int = 0
    failed: int = 0
    episodes: int = 0
    steps: int = 0
    recorded_s: float = 0.0
    wall_s: float = 0.0
    lines: list[str] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    syncs: dict[str, dict[str, Any]] = field(default_factory=dict)
    store_created: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "out_path": self.out_path,
            "recordings": self.recordings,
            "converted": self.converted,
            "skipped_existing": self.skipped_existing,
            "failed": self.failed,
            "episodes": self.episodes,
            "steps": self.steps,
            "recorded_s": round(self.recorded_s, 3),
            "wall_s": round(self.wall_s, 3),
            "failures": list(self.failures),
            "skipped": list(self.skipped),
        }

    def summary(self) -> str:
        head = (
            f"{self.out_path}: {self.converted} of {self.recordings} recordings converted "
            f"({self.episodes} episodes, {self.steps} steps, {self.recorded_s:.1f} s recorded, "
            f"{self.wall_s:.1f} s wall); {self.skipped_existing} already in the dataset, "
            f"{self.failed} failed"
        )
        out = [head, *self.lines]
        for f in self.failures:
            out.append(f"  FAILED {f['error']}")
        return "\n".join(out)


def _sync_line(name: str, sync: dict[str, Any], n_eps: int) -> str:
    skew = sync.get("camera_skew_ms", {})
    dropped_frames = ", ".join(
        f"{cam} {sync['streams'][f'{cam}.color']['dropped_frames']}" for cam in CAMERA_NAMES
    )
    foreign = [r for r, s in sync["streams"].items() if s["clock"].get("foreign_clock")]
    parts = [
        f"  {name}: {n_eps} episode(s), {sync['kept_steps']} of {sync['grid_steps']} steps kept",
        f"head-wrist skew max {skew.get('max_abs', '-')} ms",
        f"colour frames missing in the bag: {dropped_frames}",
    ]
    if sync["dropped_steps"]:
        parts.append(
            "steps dropped: " + ", ".join(f"{v} {k}" for k, v in sync["dropped_steps"].items())
        )
    if sync["stream_gaps"]:
        parts.append(f"gaps in {sorted(sync['stream_gaps'])}")
    if foreign:
        parts.append(f"re-based foreign clocks: {foreign}")
    base = sync["actions"]["base"]["source"]
    if base.startswith("none"):
        parts.append("no base command topic: base actions are 0")
    return "; ".join(parts)


def _existing_segments(meta: Iterable[dict[str, Any]]) -> dict[str, tuple[set[int], int]]:
    done: dict[str, tuple[set[int], int]] = {}
    for m in meta:
        if m.get("source") != SOURCE_NAME or not m.get("source_digest"):
            continue
        segs, total = done.get(m["source_digest"], (set(), int(m.get("segments_total", 1))))
        segs.add(int(m.get("segment", 0)))
        done[m["source_digest"]] = (segs, total)
    return done


def convert_bags(
    inputs: str | Path | Sequence[str | Path],
    out_path: str | Path,
    *,
    config: str | Path | dict[str, Any] | None = None,
    task: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    full_hash: bool = False,
) -> BagConvertReport:
    """Convert every recording under `inputs` into the dataset at `out_path` (created on the
    first converted episode, or appended to).

    Recordings already in the dataset (same content digest, every segment present) are skipped,
    so a rerun after a crash or with new bags converts only what is missing. A bad recording is
    reported (file, topic, reason) and skipped; the others still convert. `workers` spawned
    processes decode and align while this process writes (default: one per core but one, at
    least one, once there are 3 or more recordings to convert; 1: everything in this process,
    no pool).
    `task` defaults to the existing dataset's task, else to the input folder's name.
    """
    from tqdm import tqdm

    from geohat_data.store.writer import EpisodeWriter

    t_start = time.perf_counter()
    bag_map = load_bag_map(config)
    paths = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    recordings, problems = find_recordings(paths)
    report = BagConvertReport(out_path=str(out_path))
    for p in problems:
        report.failed += 1
        report.failures.append({"recording": p.path, "error": str(p)})
    if not recordings:
        looked = ", ".join(str(p) for p in paths)
        raise BagConvertError(
            f"{looked}: no recordings found (looked for .bag files, ROS2 bag folders with "
            "metadata.yaml, .db3 and .mcap files)"
            + (f"; problems: {'; '.join(str(p) for p in problems)}" if problems else "")
        )
    out = Path(out_path)
    if task is None and (out / "zarr.json").is_file():
        from geohat_data.store.reader import open_store

        task = str(open_store(out).attrs.get("task"))  # appending: keep the dataset's task
    if task is None:
        first = Path(paths[0]).expanduser().resolve()
        task = (
            first.name
            if len(paths) == 1 and first.is_dir() and not (first / "metadata.yaml").is_file()
            else bag_map.name
        )
    report.recordings = len(recordings) + len(problems)

    writer: EpisodeWriter | None = None
    done: dict[str, tuple[set[int], int]] = {}
    if (out / "zarr.json").is_file():
        writer = EpisodeWriter(
            out, embodiment=bag_map.embodiment, cameras=bag_map.camera_sizes(), task=task
        )
        done = _existing_segments(writer.episode_meta())

    try:
        todo: list[tuple[Recording, str]] = []
        seen: dict[str, str] = {}
        for rec in recordings:
            digest = recording_digest(rec, full=full_hash)
            segs = done.get(digest)
            if segs is not None and len(segs[0]) >= segs[1]:
                report.skipped_existing += 1
                report.skipped.append(
                    {"recording": str(rec.path), "reason": "already in the dataset"}
                )
                continue
            if digest in seen:
                report.skipped_existing += 1
                report.skipped.append(
                    {"recording": str(rec.path), "reason": f"same content as {seen[digest]}"}
                )
                continue
            seen[digest] = str(rec.path)
            todo.append((rec, digest))

        cores = os.cpu_count() or 1
        # By default the writer keeps one core: decoding on the others overlaps with writing.
        # For a few recordings one process is faster: starting workers and filling the
        # pipeline costs about one recording's decode (bench/bench_bags.py: 2 recordings
        # 0.8x, 6 recordings 1.2x, 8 recordings 1.55x on 2 cores).
        in_process = (
            workers == 1
            or (workers is None and (cores == 1 or len(todo) < _MIN_POOL_RECORDINGS))
            or len(todo) <= 1
        )
        n_workers = max(1, min(workers or cores - 1, len(todo) or 1))
        bar = tqdm(total=len(todo), desc="bags", unit="rec", disable=not progress)

        def consume(result: RecordingResult) -> None:
            nonlocal writer
            bar.update(1)
            name = result.recording.name
            if not result.ok:
                report.failed += 1
                report.failures.append(
                    {"recording": str(result.recording.path), "error": result.error}
                )
                bar.set_postfix(ok=report.converted, failed=report.failed, refresh=False)
                return
            have = done.get(result.digest, (set(), 0))[0]
            if writer is None:
                writer = EpisodeWriter(
                    out,
                    embodiment=bag_map.embodiment,
                    cameras={
                        cam: {**info, "crop_resize": result.episodes[0].meta["cameras"][cam]}
                        for cam, info in bag_map.camera_sizes().items()
                    },
                    task=task,
                    source=SOURCE_NAME,
                    attrs={"conversion": {SOURCE_NAME: bag_map.spec}},
                )
                report.store_created = True
            written = 0
            for ep in result.episodes:
                if int(ep.meta["segment"]) in have:
                    continue
                ep.meta["task"] = task
                writer.append(ep)
                written += 1
                report.steps += ep.length
                report.recorded_s += ep.length / bag_map.embodiment.control_hz
            report.converted += 1
            report.episodes += written
            report.syncs[str(result.recording.path)] = result.sync
            report.lines.append(_sync_line(name, result.sync, len(result.episodes)))
            bar.set_postfix(ok=report.converted, failed=report.failed, refresh=False)

        if in_process:
            _worker_init()
            for rec, digest in todo:
                consume(convert_recording(rec, bag_map, digest=digest))
        else:
            _run_pool(todo, bag_map, n_workers, consume)
        bar.close()
    finally:
        if writer is not None:
            writer.close()
    report.wall_s = time.perf_counter() - t_start
    return report


def _run_pool(
    todo: list[tuple[Recording, str]],
    bag_map: BagMap,
    n_workers: int,
    consume: Callable[[RecordingResult], None],
) -> None:
    """Spawned workers decode and align; results are written in input order (a deterministic
    dataset) with at most n_workers + 1 recordings in flight (bounded memory)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=n_workers, mp_context=ctx, initializer=_worker_init
    ) as pool:
        queue: deque = deque()
        items = iter(todo)
        try:
            for rec, digest in items:
                queue.append(pool.submit(_worker, rec, bag_map.spec, digest))
                if len(queue) > n_workers:
                    consume(queue.popleft().result())
            while queue:
                consume(queue.popleft().result())
        except BaseException:
            for fut in queue:
                fut.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
