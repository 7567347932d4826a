"""Camera poses from TF: the TF buffer (chains, inversion, interpolation, gaps, missing frames),
the TFMessage byte parser, and ROS bags with /tf and /tf_static converted into
data/<cam>/cam_pose_wrt_base, checked against the transforms the bag helper wrote (scipy's
rotations and Slerp as the independent reference)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation, Slerp

from geohat_data.config import ConfigError
from geohat_data.pose import quat_slerp
from geohat_data.sources.bags import (
    BagConvertError,
    convert_bags,
    convert_recording,
    find_recordings,
    load_bag_map,
)
from geohat_data.sources.bags.lowdim import parse_lowdim
from geohat_data.sources.bags.reader import open_reader
from geohat_data.sources.bags.streams import read_streams
from geohat_data.sources.bags.tf import TFError, TransformBuffer
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store
from tests.helpers.bags import TF_OPTICAL, BagTruth, static_transforms, write_bag

NS = 1_000_000_000
MS = 1_000_000
SMALL = {"width": 320, "height": 240, "fx": 193.0, "fy": 192.5, "cx": 160.7, "cy": 119.1}
REPO = Path(__file__).resolve().parents[1]


def _matrix(xyz: Any, xyzw: Any) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(xyzw).as_matrix()
    m[:3, 3] = xyz
    return m


def _pose(xyz: Any, xyzw: Any) -> np.ndarray:
    """(7,) x, y, z, qw, qx, qy, qz as the buffer takes it."""
    x, y, z, w = xyzw
    return np.array([*xyz, w, x, y, z], dtype=np.float64)


def _tf_map(**changes: Any) -> dict[str, Any]:
    spec = json.loads(json.dumps(load_bag_map().spec))
    spec["tf"] = {"base_frame": "base_link"}
    for cam, frame in TF_OPTICAL.items():
        spec["cameras"][cam]["optical_frame"] = frame
    for key, value in changes.items():
        spec[key] = value
    return spec


# ------------------------------------------------------------------------------ the buffer
def test_chains_compose_static_edges_and_invert_edges_walked_upwards() -> None:
    rng = np.random.default_rng(0)
    q = Rotation.random(3, random_state=1).as_quat()
    t = rng.normal(size=(3, 3))
    buf = TransformBuffer()
    buf.add_static("base", "mast", _pose(t[0], q[0]))
    buf.add_static("/mast", "cam", _pose(t[1], q[1]))  # ROS1's leading slash is dropped
    buf.add_static("base", "arm", _pose(t[2], q[2]))
    m_mast, m_cam, m_arm = (_matrix(t[i], q[i]) for i in range(3))
    assert np.allclose(buf.lookup("base", "cam", [0])[0], m_mast @ m_cam, atol=1e-12)
    assert np.allclose(buf.lookup("cam", "base", [5])[0], np.linalg.inv(m_mast @ m_cam))
    # up from the camera to the base, down to the arm
    want = np.linalg.inv(m_mast @ m_cam) @ m_arm
    assert np.allclose(buf.lookup("cam", "arm", [0, 10**18]), want, atol=1e-12)
    assert [(e.label, fwd) for e, fwd in buf.chain("cam", "arm")] == [
        ("mast -> cam", False),
        ("base -> mast", False),
        ("base -> arm", True),
    ]
    # the same tree with the mast edge recorded the other way round gives the same poses
    rev = TransformBuffer()
    inv = np.linalg.inv(m_mast)
    rev.add_static("mast", "base", _pose(inv[:3, 3], Rotation.from_matrix(inv[:3, :3]).as_quat()))
    rev.add_static("mast", "cam", _pose(t[1], q[1]))
    assert np.allclose(rev.lookup("base", "cam", [0])[0], m_mast @ m_cam, atol=1e-12)


def test_dynamic_edges_interpolate_translation_linearly_and_rotation_by_slerp() -> None:
    buf = TransformBuffer(max_gap_s=0.1)
    q90 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    # the second sample as -q: the same rotation, interpolated along the shorter arc
    buf.add_dynamic(
        "base",
        "link",
        [100 * MS, 0],
        [_pose([1.0, 0.0, 0.0], -q90), _pose([0.0, 0.0, 0.0], [0, 0, 0, 1])],
    )
    mats = buf.lookup("base", "link", [0, 25 * MS, 50 * MS, 100 * MS])
    assert np.allclose(mats[:, 0, 3], [0.0, 0.25, 0.5, 1.0])
    angles = Rotation.from_matrix(mats[:, :3, :3]).as_rotvec()
    # slerp turns at a constant rate: 22.5 deg at a quarter (normalized lerp: 19.5 deg)
    assert np.allclose(np.degrees(angles[:, 2]), [0.0, 22.5, 45.0, 90.0], atol=1e-9)
    assert np.allclose(angles[:, :2], 0.0)
    # exactly at a stamp: the recorded transform
    assert np.allclose(mats[3], _matrix([1, 0, 0], q90), atol=1e-12)


def test_quat_slerp_matches_scipy() -> None:
    r = Rotation.random(20, random_state=3)
    a, b = r[:10], r[10:]
    w = np.linspace(0.0, 1.0, 10)
    wxyz = quat_slerp(
        np.roll(a.as_quat(), 1, axis=1), np.roll(b.as_quat(), 1, axis=1), w
    )  # pose.py is w first
    for i in range(10):
        ref = Slerp([0.0, 1.0], Rotation.concatenate([a[i], b[i]]))([w[i]])
        got = Rotation.from_quat(np.roll(wxyz[i], -1))
        assert (got * ref.inv()).magnitude()[0] < 1e-9


def test_outside_the_span_or_across_a_gap_there_is_no_transform() -> None:
    stamps = np.r_[np.arange(0, 201, 20), 600] * MS  # 20 ms apart, then 400 ms silent
    poses = np.tile(_pose([0, 0, 0], [0, 0, 0, 1]), (len(stamps), 1))
    buf = TransformBuffer(max_gap_s=0.1)
    buf.add_dynamic("base_link", "arm_link6", stamps, poses)
    query = np.array([-10, -30, 100, 210, 400, 610, 650]) * MS
    _, ok, why = buf.try_lookup("base_link", "arm_link6", query)
    # an end value is held for one message period (20 ms), no longer
    assert ok.tolist() == [True, False, True, False, False, True, False]
    assert why is not None and "TF base_link -> arm_link6" in why and "-0.030 s" in why
    assert "outside its recorded span 0.000 s..0.600 s" in why
    with pytest.raises(TFError, match=r"base_link -> arm_link6.*0\.400 s, inside a gap of 0\.400"):
        buf.lookup("base_link", "arm_link6", [400 * MS])


def test_missing_frames_disconnected_trees_and_two_parents_are_errors() -> None:
    buf = TransformBuffer()
    buf.add_static("base_link", "head", _pose([0, 0, 1], [0, 0, 0, 1]))
    buf.add_static("odom", "map_marker", _pose([0, 0, 1], [0, 0, 0, 1]))
    with pytest.raises(TFError, match=r"frame wrist_optical is not in .*\['base_link', 'head'"):
        buf.lookup("base_link", "wrist_optical", [0])
    with pytest.raises(TFError, match=r"base_link and map_marker are not connected"):
        buf.chain("base_link", "map_marker")
    with pytest.raises(TFError, match=r"frame head has two parents: base_link .* and odom"):
        buf.add_static("odom", "head", _pose([0, 0, 1], [0, 0, 0, 1]))
    with pytest.raises(TFError, match=r"frame head has two parents: base_link \(static\) and "):
        buf.add_dynamic("base_link", "head", [0], _pose([0, 0, 1], [0, 0, 0, 1])[None])


@pytest.mark.parametrize("enc", ["ros1", "cdr-le", "cdr-be"])
def test_tf_messages_parse_from_bytes_like_rosbags(enc: str) -> None:
    ros1 = enc == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        ts.register(
            get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
            )
        )
    t = ts.types
    msgs = []
    for i, (parent, child) in enumerate([("odom", "base_link"), ("/base_link", "arm_link6_x")]):
        stamp = t["builtin_interfaces/msg/Time"](sec=1_700_000_000 + i, nanosec=123 + i)
        header = t["std_msgs/msg/Header"](
            stamp=stamp, frame_id=parent, **({"seq": i} if ros1 else {})
        )
        tr = t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=0.1 * i, y=-2.0, z=3.5),
            rotation=t["geometry_msgs/msg/Quaternion"](x=0.1, y=0.2, z=0.3, w=0.927 + i),
        )
        msgs.append(
            t["geometry_msgs/msg/TransformStamped"](
                header=header, child_frame_id=child, transform=tr
            )
        )
    msg = t["tf2_msgs/msg/TFMessage"](transforms=msgs)
    mt = "tf2_msgs/msg/TFMessage"
    raw = bytes(
        ts.serialize_ros1(msg, mt)
        if ros1
        else ts.serialize_cdr(msg, mt, little_endian=enc == "cdr-le")
    )
    got = parse_lowdim(memoryview(raw), mt, ros1)
    assert got is not None and len(got.transforms) == 2
    for a, b in zip(msg.transforms, got.transforms, strict=True):
        assert (b.header.stamp.sec, b.header.stamp.nanosec) == (
            a.header.stamp.sec,
            a.header.stamp.nanosec,
        )
        assert (b.header.frame_id, b.child_frame_id) == (a.header.frame_id, a.child_frame_id)
        for part, names in (("translation", "xyz"), ("rotation", "xyzw")):
            for n in names:
                assert getattr(getattr(b.transform, part), n) == getattr(
                    getattr(a.transform, part), n
                )
    assert parse_lowdim(raw[:-3], mt, ros1) is None  # cut short: left to rosbags


# ------------------------------------------------------------------------------ bags
@pytest.fixture(scope="module")
def tf_bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("tf") / "bags"
    root.mkdir()
    truths = {
        "ros1": write_bag(root / "ros1.bag", fmt="ros1", tf=True, duration_s=1.6, **SMALL),
        # MCAP, the head chain recorded child -> parent
        "mcap": write_bag(
            root / "mcap",
            fmt="mcap",
            tf=True,
            tf_reversed=True,
            duration_s=1.6,
            start_s=1_700_000_100.0,
            seed=4,
            **SMALL,
        ),
    }
    out = root.parent / "poses.zarr"
    report = convert_bags(root, out, config=_tf_map(), workers=1, progress=False)
    return {"root": root, "truths": truths, "out": out, "report": report}


def _static(parent: str) -> np.ndarray:
    """The product of the static chain from `parent` down to its camera's optical frame."""
    m = np.eye(4)
    chain = {p: (c, xyz, q) for p, c, xyz, q in static_transforms()}
    frame = parent
    while frame in chain:
        frame, xyz, q = chain[frame]
        m = m @ _matrix(xyz, q)
    return m


def _arm_at(truth: BagTruth, t_ns: np.ndarray) -> np.ndarray:
    """base_link -> arm_link6 interpolated between the published samples (scipy's Slerp)."""
    stamps = truth.stamps_ns["tf"].astype(np.float64)
    values = truth.values["tf"]
    slerp = Slerp(stamps, Rotation.from_quat(values[:, 3:]))
    out = np.tile(np.eye(4), (len(t_ns), 1, 1))
    out[:, :3, :3] = slerp(t_ns.astype(np.float64)).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(t_ns, stamps, values[:, k])
    return out


def test_bags_with_tf_store_each_cameras_pose_at_its_frame_time(tf_bags: dict[str, Any]) -> None:
    report = tf_bags["report"]
    assert report.converted == 2 and report.failed == 0, report.failures
    result = validate_store(tf_bags["out"])
    assert result.ok, result.errors
    store = open_store(tf_bags["out"])
    assert store.has_camera_poses
    head_want = _static("base_link")
    for i, meta in enumerate(store.all_episode_meta()):
        name = meta["recording"]
        truth: BagTruth = tf_bags["truths"][name]
        a = int(store.episode_starts[i])
        b = a + int(store.episode_lengths[i])
        head = np.asarray(store.arrays["head/cam_pose_wrt_base"][a:b])
        wrist = np.asarray(store.arrays["wrist/cam_pose_wrt_base"][a:b])
        rgb = np.asarray(store.arrays["wrist/rgb"][a:b])
        assert np.allclose(head, head_want, atol=2e-6), name
        # the wrist frame each step took (red = frame index), and its stamp: the pose's time
        red = np.rint(np.median(rgb[..., 0].reshape(b - a, -1), axis=1)).astype(int)
        pos = [int(np.flatnonzero(truth.frame_index["wrist"] % 256 == r)[0]) for r in red]
        frame_ns = truth.stamps_ns["wrist_color"][pos]
        want = _arm_at(truth, frame_ns) @ _static("arm_link6")
        assert np.abs(wrist - want).max() < 3e-6, name
        # what would be stored at the grid times instead, or holding the last sample
        grid = np.asarray(meta["step_time_ns"], dtype=np.int64)
        at_grid = _arm_at(truth, grid) @ _static("arm_link6")
        assert np.abs(at_grid - want)[:, :3, 3].max() > 3e-4  # 100x the tolerance above
        tf_t = truth.stamps_ns["tf"]
        held = _arm_at(truth, tf_t[np.searchsorted(tf_t, frame_ns, side="right") - 1])
        assert np.abs(held @ _static("arm_link6") - want)[:, :3, 3].max() > 3e-4
        # provenance in the episode's metadata
        chains = meta["tf"]["chains"]
        assert chains["wrist"] == [
            "base_link -> arm_link6",
            "arm_link6 -> wrist_camera_link",
            "wrist_camera_link -> wrist_camera_color_optical_frame",
        ]
        inverted = [c.endswith("(inverted)") for c in chains["head"]]
        assert inverted == ([True, True] if name == "mcap" else [False, False]), chains["head"]
        assert meta["sync"]["tf"]["cameras"]["wrist"]["missing_steps"] == 0


def test_the_read_transforms_are_exactly_the_recorded_ones_at_their_stamps(
    tf_bags: dict[str, Any],
) -> None:
    truth: BagTruth = tf_bags["truths"]["ros1"]
    bag_map = load_bag_map(_tf_map())
    rec = find_recordings([truth.path])[0][0]
    with open_reader(rec) as reader:
        streams = read_streams(reader, rec, bag_map)
    buf, _ = streams.tf.buffer(
        use_header_stamps=True,
        max_clock_offset_ns=NS // 2,
        max_jump_ns=NS,
        reference_latency_ns=0,
        max_gap_s=0.1,
    )
    stamps = truth.stamps_ns["tf"]
    got = buf.lookup("base_link", "arm_link6", stamps)
    values = truth.values["tf"]
    want = np.stack([_matrix(v[:3], v[3:]) for v in values])
    assert np.abs(got - want).max() < 1e-12


def test_a_map_without_tf_stores_no_poses_and_the_two_do_not_mix(
    tf_bags: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "plain.zarr"
    report = convert_bags(tf_bags["root"], out, workers=1, progress=False)
    assert report.converted == 2
    store = open_store(out)
    assert not store.has_camera_poses
    assert not any(key.endswith("cam_pose_wrt_base") for key in store.arrays)
    assert "tf" not in store.all_episode_meta()[0]
    with pytest.raises(BagConvertError, match=r"dataset has no camera poses .* has tf section"):
        convert_bags(tf_bags["root"], out, config=_tf_map(), workers=1, progress=False)
    with pytest.raises(BagConvertError, match=r"dataset has camera poses .* has no tf section"):
        convert_bags(tf_bags["root"], tf_bags["out"], workers=1, progress=False)


def test_tf_errors_name_the_frames_and_topics(tmp_path: Path) -> None:
    bag = tmp_path / "plain.bag"
    write_bag(bag, tf=False, duration_s=1.6, **SMALL)
    rec = find_recordings([bag])[0][0]
    error = convert_recording(rec, load_bag_map(_tf_map())).error
    assert "missing (tf)" in error and "['/tf', '/tf_static']" in error, error
    tf_bag = tmp_path / "tf.bag"
    write_bag(tf_bag, tf=True, duration_s=1.6, **SMALL)
    rec = find_recordings([tf_bag])[0][0]
    spec = _tf_map()
    spec["cameras"]["wrist"]["optical_frame"] = "wrist_camera_depth_optical_frame"
    error = convert_recording(rec, load_bag_map(spec)).error
    assert re.search(
        r"no pose of the wrist camera: TF frame wrist_camera_depth_optical_frame is not in the "
        r"recording's TF tree \(frames: \[.*'wrist_camera_color_optical_frame'",
        error,
    ), error
    spec = _tf_map()
    del spec["cameras"]["head"]["optical_frame"]
    with pytest.raises(ConfigError, match=r"at cameras/head/optical_frame: required with the tf"):
        load_bag_map(spec)


def test_a_tf_gap_drops_the_steps_it_covers_or_rejects_the_recording(tmp_path: Path) -> None:
    bag = tmp_path / "gap.bag"
    write_bag(bag, tf=True, tf_gap_s=(0.5, 0.6), duration_s=1.6, **SMALL)
    rec = find_recordings([bag])[0][0]
    time = {**load_bag_map().spec["time"], "min_episode_steps": 3}
    res = convert_recording(rec, load_bag_map(_tf_map(time=time)))
    assert res.ok, res.error
    reason = "no wrist camera pose from TF (base_link -> wrist_camera_color_optical_frame)"
    assert res.sync["dropped_steps"][reason] >= 2
    assert len(res.episodes) == 2
    why = res.sync["tf"]["cameras"]["wrist"]["first_missing"]
    assert "TF base_link -> arm_link6" in why and "inside a gap of 0.6" in why, why
    assert res.sync["tf"]["cameras"]["head"]["missing_steps"] == 0  # static: any time
    res = convert_recording(rec, load_bag_map(_tf_map(time={**time, "gap_policy": "reject"})))
    assert not res.ok and "gap_policy: reject" in res.error
    assert "'tf base_link -> arm_link6': [{'at_s'" in res.error, res.error


def test_the_shipped_map_s_commented_tf_section_is_valid() -> None:
    text = (REPO / "pipelines/real/airbot_woosh.yaml").read_text()
    assert load_bag_map().tf is None  # the default converts bags without TF
    enabled = re.sub(
        r"^(\s*)# ((optical_frame|tf|  topics|  static_topics|  base_frame|  max_gap_s):)",
        r"\1\2",
        text,
        flags=re.M,
    )
    import yaml

    bag_map = load_bag_map(yaml.safe_load(enabled))
    assert bag_map.tf is not None and bag_map.tf["base_frame"] == "base_link"
    assert bag_map.optical_frames() == TF_OPTICAL


def test_inspect_bag_lists_the_tf_frames(tf_bags: dict[str, Any]) -> None:
    from geohat_data.sources.bags import format_inspect, inspect_recording

    info = inspect_recording(find_recordings([tf_bags["truths"]["ros1"].path])[0][0])
    edges = {(e["parent"], e["child"]): e for e in info["tf"]}
    assert {k for k, e in edges.items() if e["static"]} == {
        (p, c) for p, c, _, _ in static_transforms()
    }
    arm = edges[("base_link", "arm_link6")]
    assert not arm["static"] and arm["topic"] == "/tf" and arm["messages"] == 80
    assert arm["rate_hz"] == pytest.approx(50.0)
    text = format_inspect(info)
    assert "base_link -> arm_link6  (/tf, dynamic, 50.0 Hz, 80 stamps" in text
    assert "base_link -> head_camera_link  (/tf_static, static)" in text
