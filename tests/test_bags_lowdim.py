"""Low-dimensional messages parsed from raw bytes equal rosbags' deserialization (ROS1, CDR in
both byte orders), and anything that does not parse exactly is left to rosbags."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from geohat_data.sources.bags.lowdim import PARSED_TYPES, parse_lowdim

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)


def _messages(ts) -> dict[str, object]:
    t = ts.types
    stamp = t["builtin_interfaces/msg/Time"](sec=1_700_000_123, nanosec=987_654_321)
    kw = {"seq": 42} if ts is ROS1 else {}
    header = t["std_msgs/msg/Header"](stamp=stamp, frame_id="base_link", **kw)
    vec = t["geometry_msgs/msg/Vector3"]
    twist = t["geometry_msgs/msg/Twist"](
        linear=vec(x=0.15, y=-0.01, z=0.0), angular=vec(x=0, y=0, z=-0.27)
    )
    pose = t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.0),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.38, w=0.92),
    )
    cov = np.arange(36, dtype=np.float64)
    return {
        "joint_state": (
            "sensor_msgs/msg/JointState",
            t["sensor_msgs/msg/JointState"](
                header=header,
                name=[f"joint{i}" for i in range(1, 7)] + ["gripper_é"],
                position=np.linspace(-1, 1, 7),
                velocity=np.linspace(0.1, 0.7, 7),
                effort=np.zeros(0),
            ),
        ),
        "joint_state_no_velocity": (
            "sensor_msgs/msg/JointState",
            t["sensor_msgs/msg/JointState"](
                header=header,
                name=["a", "bc"],
                position=np.array([0.5, -0.5]),
                velocity=np.zeros(0),
                effort=np.zeros(0),
            ),
        ),
        "float64": ("std_msgs/msg/Float64", t["std_msgs/msg/Float64"](data=0.0731)),
        "float32": ("std_msgs/msg/Float32", t["std_msgs/msg/Float32"](data=np.float32(0.25))),
        "twist": ("geometry_msgs/msg/Twist", twist),
        "twist_stamped": (
            "geometry_msgs/msg/TwistStamped",
            t["geometry_msgs/msg/TwistStamped"](header=header, twist=twist),
        ),
        "odometry": (
            "nav_msgs/msg/Odometry",
            t["nav_msgs/msg/Odometry"](
                header=header,
                child_frame_id="base_footprint_x",
                pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
            ),
        ),
    }


def _same(a: object, b: object, msgtype: str) -> None:
    if hasattr(a, "header"):
        assert (b.header.stamp.sec, b.header.stamp.nanosec) == (
            a.header.stamp.sec,
            a.header.stamp.nanosec,
        )
        assert b.header.frame_id == a.header.frame_id
    if msgtype.endswith("JointState"):
        assert list(b.name) == list(a.name)
        for field in ("position", "velocity", "effort"):
            np.testing.assert_array_equal(getattr(b, field), getattr(a, field))
    elif msgtype.endswith("Odometry"):
        assert b.child_frame_id == a.child_frame_id
        got, want = b.twist.twist, a.twist.twist
        assert (got.linear.x, got.linear.y, got.angular.z) == (
            want.linear.x,
            want.linear.y,
            want.angular.z,
        )
    elif msgtype.endswith("TwistStamped"):
        assert b.twist.linear.x == a.twist.linear.x and b.twist.angular.z == a.twist.angular.z
    elif msgtype.endswith("Twist"):
        assert (b.linear.x, b.linear.y, b.angular.z) == (a.linear.x, a.linear.y, a.angular.z)
    else:
        assert b.data == a.data


def _encodings():
    for name, (msgtype, msg) in _messages(ROS1).items():
        yield pytest.param(
            msgtype, bytes(ROS1.serialize_ros1(msg, msgtype)), True, ROS1, id=f"ros1-{name}"
        )
    for name, (msgtype, msg) in _messages(ROS2).items():
        for little in (True, False):
            raw = bytes(ROS2.serialize_cdr(msg, msgtype, little_endian=little))
            yield pytest.param(
                msgtype, raw, False, ROS2, id=f"cdr-{'le' if little else 'be'}-{name}"
            )


@pytest.mark.parametrize(("msgtype", "raw", "ros1", "ts"), list(_encodings()))
def test_parsed_fields_equal_rosbags(msgtype: str, raw: bytes, ros1: bool, ts) -> None:
    want = ts.deserialize_ros1(raw, msgtype) if ros1 else ts.deserialize_cdr(raw, msgtype)
    got = parse_lowdim(memoryview(raw), msgtype, ros1)
    assert got is not None
    _same(want, got, msgtype)


@pytest.mark.parametrize("ros1", [True, False])
def test_what_does_not_parse_exactly_is_left_to_rosbags(ros1: bool) -> None:
    ts = ROS1 if ros1 else ROS2
    msgtype, msg = _messages(ts)["joint_state"]
    raw = bytes(ts.serialize_ros1(msg, msgtype) if ros1 else ts.serialize_cdr(msg, msgtype))
    assert parse_lowdim(raw, msgtype, ros1) is not None
    assert parse_lowdim(raw[:-9], msgtype, ros1) is None  # truncated
    assert parse_lowdim(raw + b"\0" * 16, msgtype, ros1) is None  # trailing bytes
    assert parse_lowdim(raw, "std_msgs/msg/Float64MultiArray", ros1) is None  # not handled
    assert "std_msgs/msg/Float64MultiArray" not in PARSED_TYPES


@pytest.mark.parametrize("ros1", [True, False])
def test_repeated_name_lists_parse_like_the_first(ros1: bool) -> None:
    """Name lists remembered from earlier messages are reused only where the bytes and (CDR)
    their alignment match: interleaved topics, frame ids of every length, a list that grows."""
    ts = ROS1 if ros1 else ROS2
    js, header, stamp = (
        ts.types["sensor_msgs/msg/JointState"],
        ts.types["std_msgs/msg/Header"],
        ts.types["builtin_interfaces/msg/Time"],
    )
    lists = [["j1", "j2", "j3"], ["leader_a", "b"], ["j1", "j2", "j3", "j4"], ["j1", "j2"]]
    for i in range(24):
        names = lists[i % len(lists)]
        msg = js(
            header=header(
                stamp=stamp(sec=i, nanosec=7),
                frame_id="f" * (i % 6),
                **({"seq": i} if ros1 else {}),
            ),
            name=names,
            position=np.arange(len(names), dtype=np.float64) + i,
            velocity=np.zeros(len(names)),
            effort=np.zeros(0),
        )
        for little in (True,) if ros1 else (True, False):
            raw = bytes(
                ts.serialize_ros1(msg, js.__msgtype__)
                if ros1
                else ts.serialize_cdr(msg, js.__msgtype__, little_endian=little)
            )
            got = parse_lowdim(raw, js.__msgtype__, ros1)
            assert got is not None and list(got.name) == names
            np.testing.assert_array_equal(got.position, msg.position)
