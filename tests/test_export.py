"""Export machinery shared by every format: selection, atomic creation, refusal, the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from geohat_data.cli import EXPORT_FORMATS, main
from geohat_data.export import (
    ExportError,
    ExportFormat,
    export_store,
    format_names,
    parse_episodes,
    register_format,
)
from tests.helpers.small_store import LENGTHS, small_store


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("export") / "s.zarr")


def _npz_write(plan, where: Path, report) -> None:
    """A toy folder format: one .npz of states per episode; fails on request."""
    for pos, index, ep in plan.iter_episodes("npz"):
        if plan.options.get("fail_at") == pos:
            raise RuntimeError("disk full (simulated)")
        np.savez(where / f"ep{pos}.npz", state=ep.state, index=index)
    report.add_key("state", (plan.steps, plan.store.embodiment.state_dim), np.float32)


register_format(ExportFormat("toy_npz", _npz_write, is_dir=True, suffix=""))


def test_parse_episodes() -> None:
    assert parse_episodes("0,2-4", 6) == [0, 2, 3, 4]
    assert parse_episodes(" 5 , 1 ", 6) == [5, 1]
    assert parse_episodes(None, 6) is None
    with pytest.raises(ExportError, match="out of range.*0..5"):
        parse_episodes("2-6", 6)
    with pytest.raises(ExportError, match="'x' is not an episode index"):
        parse_episodes("1,x", 6)
    with pytest.raises(ExportError, match="selected twice"):
        parse_episodes("1,0-2", 6)


def test_export_selects_and_reports(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "toy"
    report = export_store(store, "toy_npz", out, episodes="3,0", cameras=["wrist"], progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["ep0.npz", "ep1.npz"]
    assert int(np.load(out / "ep0.npz")["index"]) == 3
    assert report.episodes == [3, 0] and report.steps == LENGTHS[3] + LENGTHS[0]
    assert report.cameras == ["wrist"] and report.bytes > 0
    assert ("camera head", "not selected (--cameras)") in report.left_out
    assert "state" in report.summary() and "camera head: not selected" in report.summary()
    assert json.loads(json.dumps(report.to_dict()))["keys"]["state"]["dtype"] == "float32"


def test_existing_out_is_refused(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "toy"
    out.mkdir()
    with pytest.raises(ExportError, match="toy: already exists.*never overwrites"):
        export_store(store, "toy_npz", out, progress=False)
    with pytest.raises(ExportError, match="no camera 'side'.*head, wrist"):
        export_store(store, "toy_npz", tmp_path / "x", cameras="side", progress=False)
    with pytest.raises(ExportError, match="unknown export format 'parquet'"):
        export_store(store, "parquet", tmp_path / "x", progress=False)


def test_interrupted_export_leaves_nothing_that_looks_complete(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "toy"
    with pytest.raises(RuntimeError, match="disk full"):
        export_store(store, "toy_npz", out, progress=False, options={"fail_at": 2})
    assert list(tmp_path.iterdir()) == []  # neither OUT nor the temporary sibling
    # A killed export (its process gone) leaves only a hidden sibling; the next one removes it.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".toy.exporting-{dead.pid}-deadbeef"
    stale.mkdir()
    (stale / "ep0.npz").write_bytes(b"partial")
    alive = tmp_path / f".toy.exporting-{os.getpid()}-0000live"  # a running export's: kept
    alive.mkdir()
    export_store(store, "toy_npz", out, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == [alive.name, "toy"]


def test_cli_formats_match_registry() -> None:
    assert sorted(EXPORT_FORMATS) == [f for f in format_names() if f != "toy_npz"]


def test_cli_exports_and_errors_name_the_store(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.zarr"
    args = ["export", str(store), "--format", "diffusion_policy", "-o", str(out)]
    result = CliRunner().invoke(main, [*args, "--episodes", "0,9"])
    assert result.exit_code == 2
    assert f"{store}: episode 9 out of range" in result.output
    result = CliRunner().invoke(main, [*args, "--cameras", "wrist", "--episodes", "1-2"])
    assert result.exit_code == 0, result.output
    assert "2 episodes" in result.output and "data/wrist_rgb" in result.output
    assert "intrinsics: diffusion_policy has no field for them" in result.output
    result = CliRunner().invoke(main, [*args, "--no-progress"])
    assert result.exit_code == 2 and "o.zarr: already exists" in result.output


def test_cli_robomimic_json(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.hdf5"
    args = ["export", str(store), "--format", "robomimic", "-o", str(out), "--json"]
    result = CliRunner().invoke(main, [*args, "--val-fraction", "0.4", "--episodes", "0-3"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["episodes"] == [0, 1, 2, 3] and report["keys"]["mask/valid"]["shape"] == [2]
    assert out.is_file() and report["bytes"] == out.stat().st_size


def test_failed_file_export_leaves_nothing(store: Path, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="robomimic: compression must be"):
        export_store(
            store, "robomimic", tmp_path / "o.hdf5", progress=False, options={"compression": "x"}
        )
    assert list(tmp_path.iterdir()) == []
