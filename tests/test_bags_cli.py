"""`geohat-data convert` on ROS bags and `geohat-data inspect-bag`, run as the installed command
line would be (a subprocess), on bags written with rosbags."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from geohat_data.cli import main
from tests.helpers.bags import write_bag

REPO = Path(__file__).resolve().parent.parent
SMALL = {"width": 320, "height": 240, "fx": 193.0, "fy": 192.5, "cx": 160.7, "cy": 119.1}


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", *args], capture_output=True, text=True, cwd=REPO
    )


@pytest.fixture(scope="module")
def real_bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cli") / "real_bags"
    root.mkdir()
    write_bag(root / "ep_a.bag", duration_s=1.8, **SMALL)
    write_bag(
        root / "ep_b",
        fmt="mcap",
        compression="storage",
        duration_s=1.8,
        seed=4,
        start_s=1_700_000_050.0,
        **SMALL,
    )
    return root


def test_inspect_bag_has_help() -> None:
    result = CliRunner().invoke(main, ["inspect-bag", "--help"])
    assert result.exit_code == 0 and "topic map" in result.output


def test_convert_folder_validates_and_loads_as_9_dim(real_bags: Path, tmp_path: Path) -> None:
    out = tmp_path / "real.zarr"
    run = _cli("convert", str(real_bags), "-o", str(out), "--no-progress", "--workers", "1")
    assert run.returncode == 0, run.stderr
    assert "2 of 2 recordings converted" in run.stdout and "0 failed" in run.stdout
    assert _cli("validate", str(out)).returncode == 0
    info = json.loads(_cli("info", str(out), "--json").stdout)
    assert info["action_dim"] == 9 and info["state_dim"] == 15 and info["episodes"] == 2
    assert info["task"] == "real_bags"
    again = _cli("convert", str(real_bags), "-o", str(out), "--no-progress")
    assert again.returncode == 0 and "2 already in the dataset" in again.stdout


def test_convert_exit_code_and_summary_count_failures(real_bags: Path, tmp_path: Path) -> None:
    folder = tmp_path / "some_bad"
    folder.mkdir()
    write_bag(folder / "good.bag", duration_s=1.6, **SMALL)
    write_bag(folder / "nodepth.bag", duration_s=1.6, omit=frozenset({"head_depth"}), **SMALL)
    out = tmp_path / "partial.zarr"
    run = _cli("convert", str(folder), "-o", str(out), "--no-progress", "--workers", "1")
    assert run.returncode == 1
    assert "1 of 2 recordings converted" in run.stdout and "1 failed" in run.stdout
    assert "FAILED" in run.stdout and "nodepth.bag" in run.stdout and "head.depth" in run.stdout
    assert _cli("validate", str(out)).returncode == 0  # the good one is there, whole


def test_convert_refuses_what_bags_cannot_do(real_bags: Path, tmp_path: Path) -> None:
    run = _cli("convert", str(real_bags), "-o", str(tmp_path / "x.zarr"), "--keep-failed")
    assert run.returncode == 2 and "--keep-failed: only for .h5 recordings" in run.stderr
    empty = tmp_path / "nothing"
    empty.mkdir()
    run = _cli("convert", str(empty), "-o", str(tmp_path / "x.zarr"))
    assert run.returncode == 2 and "no recordings found" in run.stderr
    assert not (tmp_path / "x.zarr").exists()
    run = _cli("convert", str(real_bags), "-o", str(tmp_path / "x.zarr"), "--config", "nope")
    assert run.returncode == 2 and "no real definition named 'nope'" in run.stderr


def test_inspect_bag_lists_topics_rates_and_gaps(real_bags: Path, tmp_path: Path) -> None:
    run = _cli("inspect-bag", str(real_bags / "ep_a.bag"))
    assert run.returncode == 0, run.stderr
    assert "/head_camera/color/image_raw" in run.stdout and "sensor_msgs/msg/Image" in run.stdout
    data = json.loads(_cli("inspect-bag", str(real_bags), "--json").stdout)
    assert [d["name"] for d in data] == ["ep_a", "ep_b"]
    topics = {t["topic"]: t for t in data[0]["topics"]}
    head = topics["/head_camera/color/image_raw"]
    assert head["time_source"] == "header" and 28 < head["rate_hz"] < 31
    assert head["missing_estimate"] == 2  # frames 10 and 11 of the head camera are dropped
    joints = topics["/airbot_play/joint_states"]
    assert 145 < joints["rate_hz"] < 155 and not joints["gaps"]
    cmd = topics["/cmd_vel"]  # bursty: two bursts at 20 Hz, the pause between them a silence
    assert cmd["time_source"] == "bag" and len(cmd["gaps"]) == 1
    assert cmd["bursts"] == 2 and cmd["missing_estimate"] == 0  # a silence is not missing
    assert 19.9 < cmd["rate_hz"] < 20.1 and 0.4 < cmd["silent_s"] < 0.5
    assert head["bursts"] == 1 and not head["gaps"]
    line = next(x for x in run.stdout.splitlines() if "/cmd_vel" in x)
    assert re.search(
        r"2 bursts, 1 silence > 0.25 s \(0.45 s in all, longest 0.45 s at 0.65\d* s\)", line
    )
    assert topics["/airbot_play/gripper/position"]["time_source"] == "bag"
    gap_bag = tmp_path / "gap.bag"
    write_bag(gap_bag, duration_s=3.0, camera_gap_s=(1.0, 0.8), **SMALL)
    gaps = {
        t["topic"]: t["gaps"]
        for t in json.loads(_cli("inspect-bag", str(gap_bag), "--json").stdout)[0]["topics"]
    }
    assert len(gaps["/wrist_camera/color/image_raw"]) == 1
    assert 0.75 < gaps["/wrist_camera/color/image_raw"][0]["length_s"] < 0.9
