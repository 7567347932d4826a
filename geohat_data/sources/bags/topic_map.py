"""The declarative topic map (`pipelines/real/*.yaml`, schema `bag_map`): loading and validating
it, and resolving its roles (cameras, arm, gripper, base, optional TF) to the topics one bag
records."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geohat_data.config import ConfigError, load_file, resolve_pipeline
from geohat_data.embodiment import Embodiment
from geohat_data.episode import CAMERA_NAMES
from geohat_data.sources.bags.align import NS
from geohat_data.sources.bags.decode import IMAGE_TYPES
from geohat_data.sources.bags.reader import BagError, resolve_topic
from geohat_data.sources.bags.tf import TF_TYPES

DEFAULT_MAP = "airbot_woosh"
MAP_SCHEMA = "bag_map"

# The message types each role accepts.
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
JOINT_TYPES = ("sensor_msgs/msg/JointState",)
ARRAY_TYPES = ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray")
SCALAR_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32")
TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
ODOM_TYPES = ("nav_msgs/msg/Odometry", *TWIST_TYPES)
GRIPPER_TYPES = (*SCALAR_TYPES, *ARRAY_TYPES, *JOINT_TYPES)

TIME_DEFAULTS = {
    "stamps": "header",
    "image_tolerance": 0.5,
    "max_clock_offset_s": 0.5,
    "max_stamp_jump_s": 1.0,
    "max_gap_s": 0.5,
    "gap_policy": "split",
    "min_episode_steps": 10,
}

TF_DEFAULTS = {"topics": ["/tf"], "static_topics": ["/tf_static"], "max_gap_s": 0.1}

# role -> (topic, message type), or None for an optional role the bag does not record
Roles = dict[str, tuple[str, str] | None]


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

    @property
    def use_header_stamps(self) -> bool:
        """Whether message times come from header stamps (else from bag times)."""
        return self.spec["time"]["stamps"] == "header"

    @property
    def max_clock_offset_ns(self) -> int:
        return int(self.t("max_clock_offset_s", 0.5) * NS)

    @property
    def max_stamp_jump_ns(self) -> int:
        return int(self.t("max_stamp_jump_s", 1.0) * NS)

    def t(self, key: str, default: float) -> float:
        return float(self.spec.get("time", {}).get(key, default))

    @property
    def tf(self) -> dict[str, Any] | None:
        """The map's tf section with its defaults, or None: no camera poses."""
        return self.spec.get("tf")

    @property
    def camera_poses(self) -> bool:
        """Whether the dataset stores camera poses (from TF)."""
        return self.tf is not None

    def optical_frames(self) -> dict[str, str]:
        """camera -> its colour optical frame (the map has a tf section)."""
        return {cam: str(self.spec["cameras"][cam]["optical_frame"]) for cam in CAMERA_NAMES}

    def camera_sizes(self) -> dict[str, dict[str, Any]]:
        h, w = self.image_size
        return {cam: {"height": h, "width": w} for cam in CAMERA_NAMES}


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
    spec = {**spec, "time": {**TIME_DEFAULTS, **spec.get("time", {})}}
    if spec.get("tf") is not None:
        spec["tf"] = {**TF_DEFAULTS, **spec["tf"]}
        _check_tf(spec, source)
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


def _check_tf(spec: dict[str, Any], source: str) -> None:
    """With a tf section every camera names its optical frame, and no topic is both static
    and dynamic."""
    for cam in CAMERA_NAMES:
        if not spec["cameras"][cam].get("optical_frame"):
            raise ConfigError(
                f"{source}: at cameras/{cam}/optical_frame: required with the tf section (the "
                f"TF frame of the {cam} colour image with OpenCV axes, e.g. "
                f"{cam}_camera_color_optical_frame)"
            )
    both = sorted(set(spec["tf"]["topics"]) & set(spec["tf"]["static_topics"]))
    if both:
        raise ConfigError(f"{source}: at tf: {both} listed in both topics and static_topics")
    if not spec["tf"]["topics"] and not spec["tf"]["static_topics"]:
        raise ConfigError(f"{source}: at tf: no topics and no static_topics")


def resolve_tf(
    table: dict[str, tuple[str | None, int]], bag_map: BagMap, path: Path
) -> list[tuple[str, str, bool]]:
    """(topic, message type, static) of every TF topic of the map the bag records with
    messages; [] for a map without tf. A map with tf and a bag with none of its topics, or a
    topic of another type, is a BagError."""
    tf = bag_map.tf
    if tf is None:
        return []
    found = []
    for static, topics in ((False, tf["topics"]), (True, tf["static_topics"])):
        for topic in topics:
            if topic not in table or table[topic][1] == 0:
                continue
            msgtype = table[topic][0]
            if msgtype not in TF_TYPES:
                raise BagError(
                    path,
                    f"message type {msgtype} is not supported for TF (expected one of "
                    f"{list(TF_TYPES)})",
                    topic,
                )
            found.append((topic, str(msgtype), static))
    if not found:
        names = [*tf["topics"], *tf["static_topics"]]
        raise BagError(
            path,
            f"missing (tf); the map asks for camera poses from TF but none of {names} is "
            f"recorded with messages. The bag has: {sorted(table)}. A dataset holds camera "
            "poses for every episode or for none: convert bags without TF with a map without "
            "the tf section, into another dataset",
            "/".join(names),
        )
    return found


def _wanted(spec: dict[str, Any]) -> dict[str, tuple[Any, bool, tuple[str, ...]]]:
    """role -> (candidate topics, required, accepted message types), as the map asks."""
    wanted: dict[str, tuple[Any, bool, tuple[str, ...]]] = {}
    for cam in CAMERA_NAMES:
        c = spec["cameras"][cam]
        wanted[f"{cam}.color"] = (c["color"], True, IMAGE_TYPES)
        wanted[f"{cam}.depth"] = (c["depth"], True, IMAGE_TYPES)
        wanted[f"{cam}.camera_info"] = (c["camera_info"], True, CAMERA_INFO_TYPES)
    wanted["arm.state"] = (spec["arm"]["state"]["topic"], True, JOINT_TYPES)
    cmd = spec["arm"].get("command")
    if cmd:
        wanted["arm.command"] = (cmd["topic"], False, (*JOINT_TYPES, *ARRAY_TYPES))
    wanted["gripper.state"] = (spec["gripper"]["state"]["topic"], True, GRIPPER_TYPES)
    if spec["gripper"].get("command"):
        wanted["gripper.command"] = (spec["gripper"]["command"]["topic"], False, GRIPPER_TYPES)
    base = spec["base"]
    if base.get("command"):
        wanted["base.command"] = (
            base["command"]["topic"],
            bool(base["command"].get("required", False)),
            TWIST_TYPES,
        )
    if base.get("state"):
        wanted["base.state"] = (
            base["state"]["topic"],
            bool(base["state"].get("required", False)),
            ODOM_TYPES,
        )
    return wanted


def resolve_roles(table: dict[str, tuple[str | None, int]], bag_map: BagMap, path: Path) -> Roles:
    """Each role of the map -> the bag's (topic, message type) from its topic `table`
    (`reader.topic_table`); a missing required role or an unsupported type is a BagError."""
    if not table:
        raise BagError(path, "the bag holds no topics (empty recording)")
    if sum(n for _, n in table.values()) == 0:
        raise BagError(path, "the bag holds no messages (empty recording)")
    roles: Roles = {}
    for role, (candidates, required, types) in _wanted(bag_map.spec).items():
        topic = resolve_topic(table, candidates)
        names = [candidates] if isinstance(candidates, str) else list(candidates)
        if topic is None or table[topic][1] == 0:
            if required:
                have = sorted(table)
                raise BagError(
                    path,
                    f"missing ({role}); none of {names} is recorded with messages. The bag "
                    f"has: {have}. Map the topic in a copy of {bag_map.path} and pass it "
                    "with --config",
                    names[0] if len(names) == 1 else "/".join(names),
                )
            roles[role] = None
            continue
        msgtype = table[topic][0]
        if msgtype not in types:
            raise BagError(
                path,
                f"message type {msgtype} is not supported for {role} (expected one of "
                f"{list(types)})",
                topic,
            )
        roles[role] = (topic, msgtype)
    return roles
