"""ROS bag inputs beyond the happy path: bad recordings (truncated, empty, missing depth,
unknown or lossy encoding, inconsistent camera info, metadata that disagrees with storage, no
bags at all), single .db3 / .mcap files, missing optional topics, long gaps, custom topic maps
and map errors. Each bad input gives a message naming the file and topic, and no dataset is left
behind for it.

Recordings here are 320x240 (the converter crops and resizes any size) to keep the file fast.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from geohat_data.sources.bags import (
    BagConvertError,
    convert_bags,
    convert_recording,
    find_recordings,
    load_bag_map,
)
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store
from tests.helpers.bags import JOINT_NAMES, BagTruth, truncate, write_bag, write_empty_bag

NS = 1_000_000_000
MS = 1_000_000
PERIOD = 100 * MS
SMALL = {"width": 320, "height": 240, "fx": 193.0, "fy": 192.5, "cx": 160.7, "cy": 119.1}


def _asof(times: np.ndarray, t: int, max_age: int) -> int:
    ok = np.flatnonzero((times <= t) & (t - times <= max_age))
    return int(ok[np.argmax(times[ok])]) if ok.size else -1


def _small_bag(path: Path, **kw: Any) -> BagTruth:
    return write_bag(path, **{**SMALL, "duration_s": 1.6, **kw})


def _bad(tmp: Path, name: str, **kw: Any) -> Path:
    folder = tmp / name
    folder.mkdir()
    fmt = kw.pop("fmt", "ros1")
    _small_bag(folder / (f"{name}.bag" if fmt == "ros1" else name), fmt=fmt, **kw)
    return folder


def _bad_cases(tmp: Path) -> dict[str, tuple[Path, str]]:
    cases: dict[str, tuple[Path, str]] = {}
    f = _bad(tmp, "truncated")
    truncate(next(f.glob("*.bag")))
    cases["truncated"] = (
        f,
        r"truncated\.bag: cannot open .*: truncated\.bag ends at byte \d+, before its index at "
        r"byte \d+: the file looks truncated \(an interrupted recording or copy\)\. `rosbag "
        r"reindex .*truncated\.bag`",
    )
    # an MCAP cut short (compressed chunks): rosbags says "File end magic is invalid"
    f = _bad(tmp, "truncated_mcap", fmt="mcap", compression="storage")
    truncate(f / "truncated_mcap")
    cases["truncated_mcap"] = (
        f,
        r"truncated_mcap: cannot open \(AnyReaderError: File end magic is invalid\.\): "
        r"truncated_mcap\.mcap does not end with the MCAP end magic: the file looks truncated "
        r"\(an interrupted recording or copy\)\. .*`mcap recover .*truncated_mcap\.mcap -o "
        r".*truncated_mcap_recovered\.mcap`; convert that one",
    )
    f = _bad(tmp, "truncated_db3", fmt="sqlite3")
    truncate(f / "truncated_db3")
    cases["truncated_db3"] = (
        f,
        r"truncated_db3: .*truncated_db3\.db3 holds \d+ bytes, not its \d+ pages of \d+ bytes: "
        r"the file looks truncated .*`sqlite3 .*\.recover",
    )
    f = tmp / "empty"
    f.mkdir()
    write_empty_bag(f / "empty.bag")
    cases["empty"] = (f, r"empty\.bag: the bag holds no (topics|messages) \(empty recording\)")
    cases["no_depth"] = (
        _bad(tmp, "no_depth", omit=frozenset({"wrist_depth"})),
        r"no_depth\.bag: topic /wrist_camera/aligned_depth_to_color/image_raw.*missing \(wrist\.depth\)",
    )
    cases["encoding"] = (
        _bad(tmp, "encoding", color_encoding="yuv422_yuy2"),
        r"encoding\.bag: topic /head_camera/color/image_raw: unsupported image encoding 'yuv422_yuy2'",
    )
    cases["jpeg_depth"] = (
        _bad(tmp, "jpeg_depth", depth_encoding="jpeg"),
        r"jpeg_depth\.bag: topic /head_camera/aligned_depth_to_color/image_raw: .*JPEG.*lossy",
    )
    cases["camera_info"] = (
        _bad(tmp, "camera_info", info_k_change_at=20),
        r"camera_info\.bag: topic /head_camera/color/camera_info: inconsistent camera info",
    )
    f = _bad(tmp, "disagree", fmt="sqlite3")
    meta_path = f / "disagree" / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if t["topic_metadata"]["name"].endswith(
            "head_camera/camera/aligned_depth_to_color/image_raw"
        ):
            # QoS profiles that the storage does not have: rosbags then yields no message
            t["topic_metadata"]["offered_qos_profiles"] = [
                {
                    "history": "keep_last",
                    "depth": 5,
                    "reliability": "best_effort",
                    "durability": "volatile",
                    "deadline": {"sec": 0, "nsec": 0},
                    "lifespan": {"sec": 0, "nsec": 0},
                    "liveliness": "automatic",
                    "liveliness_lease_duration": {"sec": 0, "nsec": 0},
                    "avoid_ros_namespace_conventions": False,
                }
            ]
    meta_path.write_text(yaml.safe_dump(meta))
    cases["disagree"] = (
        f,
        r"disagree: topic /head_camera/camera/aligned_depth_to_color/image_raw: the bag's metadata "
        r"lists \d+ messages but its storage yielded 0: metadata and storage disagree",
    )
    return cases


def test_bad_recordings_are_reported_skipped_and_leave_nothing_behind(tmp_path: Path) -> None:
    cases = _bad_cases(tmp_path)
    for name, (folder, pattern) in cases.items():
        out = tmp_path / f"{name}.zarr"
        report = convert_bags(folder, out, workers=1, progress=False)
        assert report.failed == 1 and report.converted == 0, name
        assert not out.exists(), f"{name}: a dataset was created for a failed conversion"
        assert re.search(pattern, report.failures[0]["error"]), (name, report.failures[0]["error"])
        assert "1 failed" in report.summary() and "FAILED" in report.summary()
    # good and bad together: the good one converts, the bad ones are counted
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name in ("no_depth", "encoding", "camera_info"):
        bag = next(cases[name][0].glob("*.bag"))
        shutil.copy(bag, mixed / bag.name)
    _small_bag(mixed / "good.bag", seed=5)
    out = tmp_path / "mixed.zarr"
    report = convert_bags(mixed, out, workers=1, progress=False)
    assert (report.converted, report.failed, report.episodes) == (1, 3, 1)
    assert validate_store(out).ok and open_store(out).num_episodes == 1
    assert open_store(out).all_episode_meta()[0]["recording"] == "good"


def test_a_folder_without_bags_is_an_error_and_creates_nothing(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no bags here")
    with pytest.raises(BagConvertError, match="no recordings found"):
        convert_bags(tmp_path, tmp_path / "x.zarr", progress=False)
    assert not (tmp_path / "x.zarr").exists()
    (tmp_path / "crashed.bag.active").write_bytes(b"#ROSBAG V2.0\n")
    recs, problems = find_recordings([tmp_path])
    assert not recs and "unfinished ROS1 recording" in str(problems[0])


def test_single_db3_and_mcap_files_are_recordings(tmp_path: Path) -> None:
    for fmt, suffix in (("sqlite3", ".db3"), ("mcap", ".mcap")):
        folder = tmp_path / f"bag_{fmt}"
        _small_bag(folder, fmt=fmt)
        storage = next(folder.glob(f"*{suffix}"))
        lone = tmp_path / "lone" / f"episode_{fmt}{suffix}"
        lone.parent.mkdir(exist_ok=True)
        shutil.copy(storage, lone)
    recs, problems = find_recordings([tmp_path / "lone"])
    assert sorted(r.storage for r in recs) == ["ros2-mcap", "ros2-sqlite3"] and not problems
    report = convert_bags(tmp_path / "lone", tmp_path / "lone.zarr", workers=1, progress=False)
    assert report.converted == 2 and report.failed == 0, report.summary()
    assert validate_store(tmp_path / "lone.zarr").ok


def test_command_fallback_and_missing_optional_topics(tmp_path: Path) -> None:
    # No leader commands, no gripper command, no cmd_vel, no odometry: actions come from the
    # follower's next state, the base stands still, and the report says so.
    truth = _small_bag(
        tmp_path / "solo.bag",
        duration_s=2.0,
        omit=frozenset({"arm_command", "gripper_command", "cmd_vel", "odom"}),
    )
    rec = find_recordings([tmp_path])[0][0]
    res = convert_recording(rec, load_bag_map())
    assert res.ok, res.error
    ep = res.episodes[0]
    grid = np.asarray(ep.meta["step_time_ns"], dtype=np.int64)
    js_t = truth.stamps_ns["joints"]
    for step, t in enumerate(grid):
        i = _asof(js_t, int(t) + PERIOD, 50 * MS)
        assert np.allclose(ep.action[step, :6], truth.values["joints"][i], atol=1e-6)
        g = _asof(truth.bag_ns["gripper"], int(t) + PERIOD, 200 * MS)
        assert np.isclose(ep.action[step, 6], truth.values["gripper"][g, 0], atol=1e-6)
    assert np.all(ep.action[:, 7:] == 0) and np.all(ep.state[:, 13:] == 0)
    acts = res.sync["actions"]
    assert acts["arm"]["source"].startswith("next_state") and acts["base"]["source"].startswith(
        "none"
    )
    assert res.sync["base_state"].startswith("none")
    # ... and so does the summary on screen, for every optional topic the bag lacks
    report = convert_bags(tmp_path / "solo.bag", tmp_path / "solo.zarr", workers=1, progress=False)
    assert (
        "not recorded: arm.command (arm actions are the follower's next state), gripper.command "
        "(gripper actions are the gripper's next state), base.command (base actions are 0), "
        "base.state (the state's base velocities are 0)"
    ) in report.summary()


def test_summary_gives_the_steps_kept_and_the_recorded_length(tmp_path: Path) -> None:
    """Kept steps at the grid rate and the recordings' own length are two numbers, both shown."""
    _small_bag(tmp_path / "a.bag", duration_s=2.0, dropped={"head": tuple(range(20, 32))})
    report = convert_bags(tmp_path, tmp_path / "a.zarr", workers=1, progress=False)
    assert report.converted == 1, report.summary()
    # 12 head frames missing: the grid drops steps there, the recording is still 2 s long
    assert report.steps_s == report.steps / 10 and report.steps_s < 1.85
    assert 1.95 < report.recorded_s <= 2.05
    assert (
        f"{report.steps} steps = {report.steps_s:.1f} s at the grid rate, of "
        f"{report.recorded_s:.1f} s recorded"
    ) in report.summary()
    line = report.lines[0]
    assert f"({report.steps_s:.1f} s of {report.recorded_s:.1f} s recorded)" in line


def test_mixed_image_sizes_record_crop_resize_per_episode(tmp_path: Path) -> None:
    """A folder mixing 320x240 and 424x240 cameras: each episode's metadata (and per-step
    intrinsics) has its own crop box; the store's root says "varies" instead of the first."""
    wide = {**SMALL, "width": 424, "cx": 212.3}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _small_bag(tmp_path / "a" / "small.bag", seed=1)
    _small_bag(tmp_path / "b" / "wide.bag", seed=2, start_s=1_700_000_500.0, **wide)
    out = tmp_path / "mixed.zarr"
    assert convert_bags(tmp_path / "a", out, workers=1, progress=False).converted == 1
    root = open_store(out).attrs["cameras"]["head"]["crop_resize"]
    assert root["crop_box_ltwh"] == [40, 0, 240, 240]  # one size so far: the box itself
    assert convert_bags(tmp_path / "b", out, workers=1, progress=False).converted == 1
    store = open_store(out)
    for cam in ("head", "wrist"):
        assert store.attrs["cameras"][cam]["crop_resize"] == "varies"
        assert not store.attrs["cameras"][cam]["intrinsics_constant"]
    boxes = [m["cameras"]["head"]["crop_box_ltwh"] for m in store.all_episode_meta()]
    assert boxes == [[40, 0, 240, 240], [92, 0, 240, 240]]
    assert validate_store(out).ok
    # both in one run: the same
    both = tmp_path / "both.zarr"
    assert convert_bags(tmp_path, both, workers=1, progress=False).converted == 2
    assert open_store(both).attrs["cameras"]["head"]["crop_resize"] == "varies"


def test_a_map_without_a_time_section_takes_the_defaults(tmp_path: Path) -> None:
    spec = json.loads(json.dumps(load_bag_map().spec))
    defaults = spec.pop("time")
    path = tmp_path / "no_time.yaml"
    path.write_text(yaml.safe_dump(spec))
    assert load_bag_map(path).spec["time"] == defaults
    spec["time"] = {"max_gap_s": 0.8}  # one key: the others take their defaults
    assert load_bag_map(spec).spec["time"] == {**defaults, "max_gap_s": 0.8}


def test_long_camera_gap_splits_or_rejects(tmp_path: Path) -> None:
    bag = tmp_path / "gap.bag"
    _small_bag(bag, duration_s=4.0, camera_gap_s=(1.6, 0.9), dropped={})
    rec = find_recordings([bag])[0][0]
    res = convert_recording(rec, load_bag_map())
    assert res.ok and len(res.episodes) == 2, res.error
    first, second = res.episodes
    gap_ns = second.meta["step_time_ns"][0] - first.meta["step_time_ns"][-1]
    assert gap_ns > 500 * MS and first.meta["segments_total"] == 2
    assert [e.meta["segment"] for e in res.episodes] == [0, 1]
    assert "/head_camera/color/image_raw" in res.sync["stream_gaps"]
    # into a dataset: two episodes; a rerun finds both segments and converts nothing
    out = tmp_path / "gap.zarr"
    assert convert_bags(bag, out, workers=1, progress=False).episodes == 2
    again = convert_bags(bag, out, workers=1, progress=False)
    assert again.skipped_existing == 1 and again.episodes == 0
    spec = load_bag_map().spec
    spec = {**spec, "time": {**spec["time"], "gap_policy": "reject"}}
    res = convert_recording(rec, load_bag_map(spec))
    assert (
        not res.ok
        and "gap_policy: reject" in res.error
        and "/head_camera/color/image_raw" in res.error
    )


def test_a_custom_map_renames_every_topic(tmp_path: Path) -> None:
    # Bags from another setup: cameras under /cam_front and /cam_arm, joints elsewhere.
    bag = tmp_path / "custom.bag"
    _small_bag(bag)
    from rosbags.rosbag1 import Reader, Writer

    rename = {
        "/head_camera/": "/cam_front/",
        "/wrist_camera/": "/cam_arm/",
        "/airbot_play/joint_states": "/follower/joints",
    }

    def new_name(topic: str) -> str:
        for a, b in rename.items():
            topic = topic.replace(a, b)
        return topic

    moved = tmp_path / "moved" / "custom.bag"
    moved.parent.mkdir()
    with Reader(bag) as reader, Writer(moved) as writer:
        conns = {
            c.id: writer.add_connection(
                new_name(c.topic), c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest
            )
            for c in reader.connections
        }
        for c, t, raw in reader.messages():
            writer.write(conns[c.id], t, raw)
    rec = find_recordings([moved])[0][0]
    error = convert_recording(rec, load_bag_map()).error
    assert (
        "missing (head.color)" in error and "/cam_front/color/image_raw" in error
    )  # lists what is there
    spec = json.loads(json.dumps(load_bag_map().spec))
    for cam, ns in (("head", "/cam_front"), ("wrist", "/cam_arm")):
        spec["cameras"][cam].update(
            color=f"{ns}/color/image_raw",
            depth=f"{ns}/aligned_depth_to_color/image_raw",
            camera_info=f"{ns}/color/camera_info",
        )
    spec["arm"]["state"]["topic"] = "/follower/joints"
    map_path = tmp_path / "custom_map.yaml"
    map_path.write_text(yaml.safe_dump(spec))
    res = convert_recording(rec, load_bag_map(map_path))
    assert res.ok, res.error
    assert (
        res.episodes[0].length > 10
        and res.episodes[0].meta["topics"]["head.color"] == "/cam_front/color/image_raw"
    )


def test_map_errors_name_the_file_and_key(tmp_path: Path) -> None:
    from geohat_data.config import ConfigError

    spec = json.loads(json.dumps(load_bag_map().spec))
    spec["time"]["gap_policy"] = "ignore"
    path = tmp_path / "bad_map.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ConfigError, match=r"(?s)bad_map\.yaml.*time/gap_policy"):
        load_bag_map(path)
    spec = json.loads(json.dumps(load_bag_map().spec))
    spec["arm"]["joint_names"] = list(JOINT_NAMES[:5])
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ConfigError, match=r"bad_map\.yaml: at arm/joint_names: 5 joints"):
        load_bag_map(path)
    spec = json.loads(json.dumps(load_bag_map().spec))
    spec["cameras"]["head"]["color"] = "head/color"  # not a ROS topic name
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(ConfigError, match=r"(?s)bad_map\.yaml.*cameras/head/color"):
        load_bag_map(path)


def test_a_bag_without_message_definitions_uses_the_standard_types(tmp_path: Path) -> None:
    # rosbag2 before Iron stored no message definitions in its sqlite3 files.
    import apsw

    folder = tmp_path / "humble"
    _small_bag(folder, fmt="sqlite3")
    db = apsw.Connection(str(next(folder.glob("*.db3"))))
    db.execute("DELETE FROM message_definitions")
    db.close()
    from rosbags.highlevel import AnyReader, AnyReaderError

    with pytest.raises(AnyReaderError, match="no type definitions"):
        AnyReader([folder]).open()
    res = convert_recording(find_recordings([folder])[0][0], load_bag_map())
    assert res.ok, res.error
    # the dataset folder next to the bags is not taken for a recording
    convert_bags(tmp_path, tmp_path / "out.zarr", workers=1, progress=False)
    assert [r.name for r in find_recordings([tmp_path])[0]] == ["humble"]


def test_bag_time_everywhere_and_unsupported_message_types(tmp_path: Path) -> None:
    bag = tmp_path / "clock.bag"
    _small_bag(bag, wrist_clock_offset_s=7.0)
    rec = find_recordings([bag])[0][0]
    spec = json.loads(json.dumps(load_bag_map().spec))
    header = convert_recording(rec, load_bag_map(spec))
    assert header.ok and header.sync["streams"]["wrist.color"]["clock"]["foreign_clock"]
    spec["time"]["stamps"] = "bag"
    # Bag time carries the cameras' transport latency jitter (15-35 ms here): within half a
    # frame too many grid steps find no frame, so this map allows a whole frame period.
    spec["time"]["image_tolerance"] = 1.0
    res = convert_recording(rec, load_bag_map(spec))
    assert res.ok, res.error
    assert {s["clock"]["time_source"] for s in res.sync["streams"].values()} == {"bag"}
    assert not res.sync["streams"]["wrist.color"]["clock"]["foreign_clock"]
    assert res.sync["streams"]["head.color"]["grid_error_ms"]["max_abs"] <= 1000 / 30 + 1
    spec["arm"]["state"]["topic"] = "/airbot_play/gripper/position"
    res = convert_recording(rec, load_bag_map(spec))
    assert not res.ok
    assert (
        "topic /airbot_play/gripper/position: message type std_msgs/msg/Float64 is not supported for arm.state"
        in res.error
    )
