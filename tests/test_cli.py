"""The geohat-data command line: --help everywhere, convert end to end, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from geohat_data.cli import main

REPO = Path(__file__).resolve().parent.parent


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", *args], capture_output=True, text=True, cwd=REPO
    )


@pytest.mark.parametrize(
    "command",
    [
        [],
        ["info"],
        ["validate"],
        ["convert"],
        ["demo"],
        ["view"],
        ["merge"],
        ["tasks"],
        ["collect"],
        ["train-expert"],
        ["inspect-bag"],
        ["train"],
        ["evaluate"],
        ["export"],
    ],
)
def test_every_command_has_help(command: list[str]) -> None:
    result = CliRunner().invoke(main, [*command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output and len(result.output.splitlines()) > 4


def test_convert_cli_end_to_end_and_resume(maniskill_recording: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo.zarr"
    first = _cli(
        "convert",
        str(maniskill_recording),
        "-o",
        str(out),
        "--keep-failed",
        "--no-progress",
        "--task",
        "demo",
    )
    assert first.returncode == 0, first.stderr
    info = json.loads(_cli("info", str(out), "--json").stdout)
    assert (
        info["episodes"] == 3
        and info["task"] == "demo"
        and info["action_dim"] == 13
        and info["state_dim"] == 31
    )
    again = _cli(
        "convert",
        str(maniskill_recording),
        "-o",
        str(out),
        "--keep-failed",
        "--no-progress",
        "--task",
        "demo",
    )
    assert again.returncode == 0, again.stderr
    assert (
        json.loads(_cli("info", str(out), "--json").stdout)["episodes"] == 3
    )  # nothing converted twice
    assert _cli("validate", str(out)).returncode == 0


def test_convert_cli_errors_name_the_file(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.txt"
    bogus.write_text("x")
    result = _cli("convert", str(bogus), "-o", str(tmp_path / "o.zarr"))
    assert result.returncode == 2 and "notes.txt" in result.stderr
    fake = tmp_path / "broken.h5"
    fake.write_bytes(b"not hdf5")
    result = _cli("convert", str(fake), "-o", str(tmp_path / "o.zarr"))
    assert result.returncode == 1 and "broken.h5" in result.stderr
    assert not (tmp_path / "o.zarr" / "zarr.json").exists()  # nothing half-written
    result = _cli("info", str(tmp_path))
    assert result.returncode == 2 and "not a zarr store" in result.stderr
