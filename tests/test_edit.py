"""`geohat-data edit`: each operation's output against its source (arrays, metadata, statistics,
history), bad arguments refused with the source untouched, SIGKILL in every window of building,
publishing and swapping (source untouched; OUT absent, complete or resumable), and the CLI."""

from __future__ import annotations

import hashlib
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from geohat_data.cli import main
from geohat_data.embodiment import Embodiment
from geohat_data.splits import val_mask
from geohat_data.store.edit import (
    NO_EXCHANGE_ENV,
    EditError,
    delete_episodes,
    keep_episodes,
    rename_task,
    split_store,
    trim_episodes,
)
from geohat_data.store.layout import load_layout
from geohat_data.store.reader import DatasetStore, open_store
from geohat_data.store.stats import dataset_stats
from geohat_data.store.validate import validate_store
from geohat_data.store.where import WhereError, compile_where
from geohat_data.store.writer import KILL_AT_ENV, EpisodeWriter
from geohat_data.synthetic import synthetic_episode
from tests.helpers.small_store import LENGTHS, SMALL_CAMERAS, small_store

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """5 episodes of (5, 7, 4, 6, 8) steps; episode 2 without a success step."""
    return small_store(tmp_path_factory.mktemp("src") / "s.zarr")


def _copy(src: Path, where: Path) -> Path:
    where.mkdir(parents=True, exist_ok=True)
    return Path(shutil.copytree(src, where / src.name))


def _snapshot(path: Path) -> dict[str, tuple[int, int, str]]:
    """Every file of a store: size, mtime and content hash (what "untouched" means)."""
    return {
        str(p.relative_to(path)): (
            p.stat().st_size,
            p.stat().st_mtime_ns,
            hashlib.sha256(p.read_bytes()).hexdigest(),
        )
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def _fresh_stats(store: DatasetStore) -> dict[str, Any]:
    return dataset_stats(
        store.read("state"),
        store.read("action"),
        store.pointmap_accumulators(),
        store.num_episodes,
    )


def _assert_stats_equal(a: dict[str, Any], b: dict[str, Any], pointmap_atol: float = 0) -> None:
    """`pointmap_atol`: the source's PointMap accumulators were taken before the store quantized
    the points (2e-4 steps); a copy's are taken from the stored points."""
    for key in ("state", "action"):
        for stat in ("min", "max", "mean", "std"):
            np.testing.assert_allclose(a[key][stat], b[key][stat], rtol=1e-6, atol=1e-7)
    for cam in b["pointmap"]:
        assert a["pointmap"][cam]["count"] == b["pointmap"][cam]["count"]
        for stat in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(
                a["pointmap"][cam][stat], b["pointmap"][cam][stat], rtol=0, atol=pointmap_atol
            )


def _assert_copy(
    out: Path, src: Path, items: list[tuple[int, int, int]], op: str, read_from: Path | None = None
) -> None:
    """`out` holds the source's episode steps `items` [(index, start, end)], every array equal,
    metadata carried, statistics those of exactly these rows, valid, with a history entry."""
    got, ref = open_store(out), open_store(src)
    assert got.num_episodes == len(items)
    assert sorted(got.arrays) == sorted(ref.arrays)
    for j, (i, s, e) in enumerate(items):
        gs, rs = got.episode_slice(j), ref.episode_slice(i)
        assert gs.stop - gs.start == e - s
        for key in ref.arrays:
            np.testing.assert_array_equal(
                got.read(key, gs.start, gs.stop), ref.read(key, rs.start + s, rs.start + e), key
            )
        meta, want = got.episode_meta(j), ref.episode_meta(i)
        assert (meta["index"], meta["start"], meta["length"]) == (j, gs.start, e - s)
        changed = {"index", "start", "length", "success_step", "trimmed", "task"}
        assert {k: v for k, v in meta.items() if k not in changed} == {
            k: v for k, v in want.items() if k not in changed
        }
    # Statistics: the snapshot equals a fresh computation, and that of the selected source rows.
    snap = got.attrs["stats"]
    assert snap["num_episodes"] == len(items) and snap["num_steps"] == got.num_steps
    _assert_stats_equal(snap, _fresh_stats(got))
    rows = np.concatenate(
        [
            np.arange(ref.episode_slice(i).start + s, ref.episode_slice(i).start + e)
            for i, s, e in items
        ]
    )
    whole = [i for i, s, e in items if (s, e) == (0, int(ref.episode_lengths[i]))]
    if len(whole) == len(items):
        acc = {
            cam: {k: v[whole] for k, v in a.items()}
            for cam, a in ref.pointmap_accumulators().items()
        }
        want_stats = dataset_stats(
            ref.read("state")[rows], ref.read("action")[rows], acc, len(items)
        )
        _assert_stats_equal(snap, want_stats, pointmap_atol=1e-4)
    report = validate_store(out)
    assert report.ok and report.notes == [], (report.errors, report.notes)
    entry = got.attrs["history"][-1]
    assert entry["op"] == op and entry["source_episodes"] == [i for i, _, _ in items]
    assert (
        entry["geohat_data"]
        and entry["time"]
        and entry["source"] == str((read_from or src).absolute())
    )
    assert got.attrs["history"][:-1] == (ref.attrs.get("history") or [])
    for key in ("embodiment", "pointmap", "control_hz"):
        assert got.attrs[key] == ref.attrs[key]
    assert got.attrs["geohat_format"]["layout"] == ref.attrs["geohat_format"]["layout"]


def _whole(src: Path, indices: list[int]) -> list[tuple[int, int, int]]:
    return [(i, 0, LENGTHS[i]) for i in indices]


def _leftovers(folder: Path, locks: bool = True) -> list[str]:
    """What edits keep beside a store while they run (with or without their lock files)."""
    return sorted(
        p.name
        for p in folder.iterdir()
        if (".edit-" in p.name or "creating" in p.name) and (locks or not p.name.endswith(".lock"))
    )


# ------------------------------------------------------------------------------- operations
def test_delete_and_keep_copy_the_selected_episodes(source: Path, tmp_path: Path) -> None:
    delete_episodes(source, episodes="1,3", out=tmp_path / "d.zarr", progress=False)
    _assert_copy(tmp_path / "d.zarr", source, _whole(source, [0, 2, 4]), "delete")
    assert open_store(tmp_path / "d.zarr").attrs["history"][-1]["args"] == {"episodes": [1, 3]}
    where = "success_step is not None and length > 4"
    keep_episodes(source, where=where, out=tmp_path / "k.zarr", progress=False)
    _assert_copy(tmp_path / "k.zarr", source, _whole(source, [0, 1, 3, 4]), "keep")
    delete_episodes(source, where="seed in [0, 4]", out=tmp_path / "w.zarr", progress=False)
    _assert_copy(tmp_path / "w.zarr", source, _whole(source, [1, 2, 3]), "delete")
    # Intrinsics varied over episode 1 only: without it they are constant again.
    cams = open_store(tmp_path / "w.zarr").attrs["cameras"]
    assert not cams["head"]["intrinsics_constant"]
    cams = open_store(tmp_path / "d.zarr").attrs["cameras"]
    assert cams["head"]["intrinsics_constant"] and cams["head"]["intrinsic_cv"] is not None
    assert _leftovers(tmp_path) == []


def test_trim_slices_steps_and_keeps_the_success_step_consistent(
    source: Path, tmp_path: Path
) -> None:
    """Episode 0 (5 steps, success 3) keeps steps 1..3: success 2; episode 4 (8 steps, success 6)
    keeps 1..3: its success is cut off, so none; a second trim composes the recorded range."""
    report = trim_episodes(
        source, episodes="0,4", start=1, end=4, out=tmp_path / "t.zarr", progress=False
    )
    items = [(0, 1, 4), (1, 0, 7), (2, 0, 4), (3, 0, 6), (4, 1, 4)]
    _assert_copy(tmp_path / "t.zarr", source, items, "trim")
    metas = open_store(tmp_path / "t.zarr").all_episode_meta()
    assert [m["success_step"] for m in metas] == [2, 5, None, 4, None]
    assert metas[0]["trimmed"] == {
        "start": 1,
        "end": 4,
        "source_length": 5,
        "source_success_step": 3,
    }
    assert metas[4]["trimmed"]["source_success_step"] == 6 and "trimmed" not in metas[1]
    assert report.notes == ["episode 4: its success step 6 is cut off (now none)"]
    trim_episodes(
        tmp_path / "t.zarr", episodes="0", start=1, out=tmp_path / "t2.zarr", progress=False
    )
    again = open_store(tmp_path / "t2.zarr").episode_meta(0)
    assert again["trimmed"] == {"start": 2, "end": 4, "source_length": 5, "source_success_step": 3}
    assert again["success_step"] == 1 and again["length"] == 2
    history = open_store(tmp_path / "t2.zarr").attrs["history"]
    assert [h["op"] for h in history] == ["trim", "trim"]
    assert open_store(tmp_path / "t2.zarr").read("action")[0].tolist() == (
        open_store(source).read("action")[2].tolist()
    )


def test_split_is_geohat_datasets_split(source: Path, tmp_path: Path) -> None:
    split_store(
        source, tmp_path / "tr.zarr", tmp_path / "va.zarr", val_fraction=0.4, progress=False
    )
    val = [int(i) for i in np.flatnonzero(val_mask(5, 0.4, 0))]
    train = [i for i in range(5) if i not in val]
    assert len(val) == 2
    _assert_copy(tmp_path / "tr.zarr", source, _whole(source, train), "split")
    _assert_copy(tmp_path / "va.zarr", source, _whole(source, val), "split")
    assert open_store(tmp_path / "va.zarr").attrs["history"][-1]["role"] == "val"
    split_store(source, tmp_path / "a.zarr", tmp_path / "b.zarr", episodes="4,0", progress=False)
    _assert_copy(tmp_path / "b.zarr", source, _whole(source, [0, 4]), "split")
    _assert_copy(tmp_path / "a.zarr", source, _whole(source, [1, 2, 3]), "split")


def test_rename_task_in_place(source: Path, tmp_path: Path) -> None:
    path = _copy(source, tmp_path)
    report = rename_task(path, "pick_cube", in_place=True, progress=False)
    assert report.outputs[0].path == str(path)
    _assert_copy(path, source, _whole(source, list(range(5))), "rename-task", read_from=path)
    store = open_store(path)
    assert store.attrs["task"] == "pick_cube"
    assert {m["task"] for m in store.all_episode_meta()} == {"pick_cube"}
    assert store.attrs["history"][-1]["args"] == {"task": "pick_cube", "from": "t"}
    assert _leftovers(tmp_path) == []


def test_camera_poses_and_layout_arrays_are_copied(tmp_path: Path) -> None:
    """Per-camera poses (`cam_pose_wrt_base`, format 2) and an array a layout adds beyond the
    Episode record (here a per-step vector): delete and trim copy both, sliced like the rest."""
    src = small_store(tmp_path / "p.zarr", camera_poses=True)
    delete_episodes(src, episodes="0", out=tmp_path / "d.zarr", progress=False)
    _assert_copy(tmp_path / "d.zarr", src, _whole(src, [1, 2, 3, 4]), "delete")
    got = open_store(tmp_path / "d.zarr")
    assert (
        got.has_camera_poses and got.attrs["camera_poses"] == open_store(src).attrs["camera_poses"]
    )
    trim_episodes(src, episodes="1", start=2, end=5, out=tmp_path / "t.zarr", progress=False)
    _assert_copy(
        tmp_path / "t.zarr", src, [(0, 0, 5), (1, 2, 5), (2, 0, 4), (3, 0, 6), (4, 0, 8)], "trim"
    )

    emb = Embodiment.load("fetch_mshab")
    layout = load_layout("geohat_v2")
    layout["step_arrays"]["aux"] = {
        "dtype": "float32",
        "step_shape": [2],
        "chunk_steps": 4096,
        "shard_steps": None,
        "codec": "lowdim",
    }
    custom = tmp_path / "x.zarr"
    with EpisodeWriter(
        custom, embodiment=emb, cameras=SMALL_CAMERAS, task="t", source="sim", layout=layout
    ) as w:
        for i, n in enumerate((4, 6, 5)):
            ep = synthetic_episode(emb, n, seed=i, size=32)
            ep.meta.update(source="sim", task="t", success_step=n - 1)
            aux = np.random.default_rng(i).normal(size=(n, 2)).astype(np.float32)
            w.append(ep, extra={"aux": aux})
    trim_episodes(custom, episodes="1", start=2, end=5, out=tmp_path / "xt.zarr", progress=False)
    np.testing.assert_array_equal(
        open_store(tmp_path / "xt.zarr").read("aux"),
        np.concatenate(
            [open_store(custom).read("aux")[i] for i in (range(0, 4), range(6, 9), range(10, 15))]
        ),
    )
    assert validate_store(tmp_path / "xt.zarr").ok


def test_where_language() -> None:
    meta = {
        "index": 3,
        "length": 120,
        "success_step": None,
        "seed": 7,
        "mshab_label": "ok",
        "source_file": "/d/apple.h5",
        "mshab": {"build_config_name": "sc1"},
    }
    true = [
        "length < 150",
        "success_step is None",
        "seed in [3, 7]",
        "not seed == 8",
        "'apple' in source_file",
        "label == 'ok'",
        "mshab.build_config_name == 'sc1'",
        "100 <= length < 150 or seed > 100",
        "seed != -1",
    ]
    false = [
        "success_step < 50",
        "success_step >= 0",
        "'x' in trajectory",
        "length > 150 and seed == 7",
    ]
    for text in true:
        assert compile_where(text, meta)(meta), text
    for text in false:
        assert not compile_where(text, meta)(meta), text
    for text, match in [
        ("lenght < 3", "unknown field 'lenght'"),
        ("length <", "does not parse"),
        ("__import__('os').system('true')", "not part of the filter language"),
        ("length + 1 > 3", "not part of the filter language"),
        ("seed is 7", "compare with None only"),
        ("", "empty"),
    ]:
        with pytest.raises(WhereError, match=match):
            compile_where(text)
    with pytest.raises(WhereError, match="cannot evaluate"):
        compile_where("source_file < 3")(meta)
    assert compile_where("custom == 1", {"custom"})({"custom": 1})


# ------------------------------------------------------------------------------- refusals
BAD = [
    (delete_episodes, {"episodes": "5"}, "episode 5 out of range"),
    (delete_episodes, {"episodes": "-1"}, "not an episode index"),
    (delete_episodes, {"episodes": "0-4"}, "would delete all 5 episodes"),
    (delete_episodes, {"episodes": "1,1"}, "selected twice"),
    (delete_episodes, {"where": "length > 100"}, "matches no episode"),
    (delete_episodes, {"episodes": "1", "where": "seed == 1"}, "exactly one"),
    (keep_episodes, {"where": "length > 100"}, "nothing would be kept"),
    (keep_episodes, {"where": "lenght < 3"}, "unknown field 'lenght'"),
    (keep_episodes, {"where": "length <"}, "does not parse"),
    (trim_episodes, {"episodes": "0", "start": 3, "end": 3}, "0 <= start < end <= 5"),
    (trim_episodes, {"episodes": "0,1", "end": 6}, "episode 0 has 5 steps"),
    (trim_episodes, {"episodes": "0", "start": -1}, "0 <= start"),
    (trim_episodes, {"episodes": "0", "start": 0}, "keep all 5 steps"),
    (trim_episodes, {"episodes": "0"}, "give --start and/or --end"),
    (trim_episodes, {"episodes": "7", "start": 1}, "episode 7 out of range"),
    (rename_task, {"task": "t"}, "already is 't'"),
]


@pytest.mark.parametrize("in_place", [False, True])
@pytest.mark.parametrize(
    ("fn", "kwargs", "match"), BAD, ids=[f"{f.__name__}-{k}" for f, k, _ in BAD]
)
def test_bad_arguments_touch_nothing(
    source: Path, tmp_path: Path, fn: Any, kwargs: dict[str, Any], match: str, in_place: bool
) -> None:
    path = _copy(source, tmp_path)
    before = _snapshot(path)
    target = {"in_place": True} if in_place else {"out": tmp_path / "o.zarr"}
    with pytest.raises(EditError, match=match):
        fn(path, **kwargs, **target, progress=False)
    assert _snapshot(path) == before
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")) == ["s.zarr"]


def test_bad_targets_touch_nothing(source: Path, tmp_path: Path) -> None:
    path = _copy(source, tmp_path)
    (tmp_path / "exists.zarr").mkdir()
    before = _snapshot(path)
    cases = [
        (lambda: delete_episodes(path, episodes="0", progress=False), "give -o OUT"),
        (lambda: delete_episodes(path, episodes="0", out=path, progress=False), "is the source"),
        (
            lambda: delete_episodes(path, episodes="0", out=tmp_path / "o", in_place=True),
            "not both",
        ),
        (
            lambda: delete_episodes(path, episodes="0", out=tmp_path / "exists.zarr"),
            "already exists",
        ),
        (
            lambda: delete_episodes(path, episodes="0", out=tmp_path / "no" / "o.zarr"),
            "does not exist",
        ),
        (
            lambda: split_store(path, tmp_path / "a", tmp_path / "b", val_fraction=0.0),
            "between 0 and 1",
        ),
        (
            lambda: split_store(path, tmp_path / "a", tmp_path / "b", episodes="0-4"),
            "train store empty",
        ),
        (lambda: split_store(path, tmp_path / "a", tmp_path / "a", episodes="1"), "same path"),
        (lambda: split_store(path, tmp_path / "a", tmp_path / "b"), "exactly one"),
    ]
    for call, match in cases:
        with pytest.raises(EditError, match=match):
            call()
    assert _snapshot(path) == before and not any((tmp_path / "exists.zarr").iterdir())
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".lock")) == [
        "exists.zarr",
        "s.zarr",
    ]


# ------------------------------------------------------------------------------- SIGKILL
def _edit_cli(
    args: list[str], kill_at: str | None = None, no_exchange: bool = False
) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    env.pop(KILL_AT_ENV, None)
    env.pop(NO_EXCHANGE_ENV, None)
    if kill_at:
        env[KILL_AT_ENV] = kill_at
    if no_exchange:
        env[NO_EXCHANGE_ENV] = "1"
    return subprocess.Popen(
        [sys.executable, "-m", "geohat_data.cli", "edit", *args, "--no-progress"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _killed(args: list[str], kill_at: str, no_exchange: bool = False) -> None:
    proc = _edit_cli(args, kill_at, no_exchange)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL, err


def _assert_same_store(got: Path, want: Path) -> None:
    a, b = open_store(got), open_store(want)
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    assert a.all_episode_meta() == b.all_episode_meta()
    for key in b.arrays:
        np.testing.assert_array_equal(a.read(key), b.read(key), key)
    _assert_stats_equal(a.attrs["stats"], b.attrs["stats"])
    strip = [
        {k: v for k, v in h.items() if k not in ("time", "source", "plan_id")}
        for h in b.attrs["history"]
    ]
    assert [
        {k: v for k, v in h.items() if k not in ("time", "source", "plan_id")}
        for h in a.attrs["history"]
    ] == strip
    report = validate_store(got)
    assert report.ok and report.notes == [], (report.errors, report.notes)


@pytest.fixture(scope="module")
def delete_reference(source: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`delete --episodes 1` of the source, uninterrupted."""
    out = tmp_path_factory.mktemp("ref") / "d.zarr"
    delete_episodes(source, episodes="1", out=out, progress=False)
    return out


@pytest.fixture(scope="module")
def trim_reference(source: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`trim --episodes 3 --start 2 --in-place` of a copy of the source, uninterrupted."""
    ref = _copy(source, tmp_path_factory.mktemp("ref"))
    trim_episodes(ref, episodes="3", start=2, in_place=True, progress=False)
    return ref


@pytest.mark.parametrize("step", ["append:committed@2", "edit:built", "edit:published"])
def test_kill_while_writing_a_new_store(
    source: Path, delete_reference: Path, tmp_path: Path, step: str
) -> None:
    """The source stays untouched; OUT is absent until the rename (then complete); the same
    command resumes the build (no episode copied twice) or, once published, has nothing to do."""
    path = _copy(source, tmp_path / "in")
    before = _snapshot(path)
    out = tmp_path / "o.zarr"
    _killed(["delete", str(path), "--episodes", "1", "-o", str(out)], step)
    assert _snapshot(path) == before
    if step == "edit:published":
        assert validate_store(out).ok and open_store(out).num_episodes == 4
    else:
        assert not out.exists() and _leftovers(tmp_path, locks=False) == [".o.zarr.edit-new"]
    report = delete_episodes(path, episodes="1", out=out, progress=False)
    resumed = {"append:committed@2": 2, "edit:built": 4, "edit:published": 0}[step]
    assert report.outputs[0].resumed_episodes == resumed
    assert report.outputs[0].already_done == (step == "edit:published")
    _assert_same_store(out, delete_reference)
    assert _snapshot(path) == before and _leftovers(tmp_path) == []


IN_PLACE_KILLS = [
    ("append:meta@3", False),
    ("edit:built", False),
    ("edit:swapped", False),
    ("edit:moved-aside", True),
    ("edit:swapped", True),
]


@pytest.mark.parametrize(("step", "no_exchange"), IN_PLACE_KILLS)
def test_kill_during_an_in_place_edit(
    source: Path,
    trim_reference: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    step: str,
    no_exchange: bool,
) -> None:
    """Before the swap the store is untouched; after it, complete and new; between the two
    renames of the fallback swap it is absent for that moment, with both stores beside it. The
    same command finishes the edit, and never applies it twice."""
    path = _copy(source, tmp_path)
    before = _snapshot(path)
    args = ["trim", str(path), "--episodes", "3", "--start", "2", "--in-place"]
    _killed(args, step, no_exchange)
    if step == "edit:moved-aside":
        assert not path.exists()
        assert _leftovers(tmp_path, locks=False) == [".s.zarr.edit-new", ".s.zarr.edit-old"]
    elif step == "edit:swapped":
        assert validate_store(path).ok and open_store(path).num_steps == sum(LENGTHS) - 2
    else:
        assert _snapshot(path) == before
    if no_exchange:
        monkeypatch.setenv(NO_EXCHANGE_ENV, "1")
    rerun = trim_episodes(path, episodes="3", start=2, in_place=True, progress=False)
    swapped = step in ("edit:swapped", "edit:moved-aside")
    assert bool(rerun.recovered) == swapped and rerun.already_applied == swapped
    _assert_same_store(path, trim_reference)
    assert [h["op"] for h in open_store(path).attrs["history"]] == ["trim"]
    assert _leftovers(tmp_path) == []


def test_kill_between_the_two_stores_of_a_split(source: Path, tmp_path: Path) -> None:
    tr, va = tmp_path / "tr.zarr", tmp_path / "va.zarr"
    args = ["split", str(source), "-o", str(tr), "--val-out", str(va), "--episodes", "2"]
    _killed(args, "edit:published@1")
    assert validate_store(tr).ok and not va.exists()
    report = split_store(source, tr, va, episodes="2", progress=False)
    assert [o.already_done for o in report.outputs] == [True, False]
    _assert_copy(va, source, _whole(source, [2]), "split")
    _assert_copy(tr, source, _whole(source, [0, 1, 3, 4]), "split")


def test_kill_an_in_place_edit_at_random_moments(source: Path, tmp_path: Path) -> None:
    """SIGKILL the same command after random delays (while it builds, swaps, cleans up, or
    reruns and finds nothing to do): after each kill the store is the old one, untouched, or the
    new one, complete and equal to an uninterrupted edit; a last run finishes it."""
    path = _copy(source, tmp_path)
    before = _snapshot(path)
    ref = _copy(source, tmp_path / "ref")
    delete_episodes(ref, where="length < 6", in_place=True, progress=False)
    args = ["delete", str(path), "--where", "length < 6", "--in-place"]
    rng = random.Random(0)
    outcomes = []
    for k in range(7):  # later and later: the first kills land in the build, the last after it
        proc = _edit_cli(args)
        time.sleep(0.4 + 0.15 * k + rng.uniform(0.0, 0.15))
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=120)
        if open_store(path).num_episodes == 3:
            _assert_same_store(path, ref)
            outcomes.append("new")
        else:
            assert _snapshot(path) == before
            outcomes.append("old")
    print("states after the kills:", outcomes)
    final = _edit_cli(args)
    assert final.wait(timeout=120) == 0
    _assert_same_store(path, ref)
    assert _leftovers(tmp_path) == []


# ------------------------------------------------------------------------------- CLI
def test_cli_edit_and_info_episodes(source: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(main, ["info", str(source), "--episodes"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0].split() == ["index", "length", "success", "step", "seed", "source", "label"]
    assert lines[3].split() == ["2", "4", "-", "2", "sim", "-"]
    out = tmp_path / "k.zarr"
    res = runner.invoke(
        main,
        ["edit", "keep", str(source), "--where", "length >= 6", "-o", str(out), "--no-progress"],
    )
    assert res.exit_code == 0, res.output
    assert "-> " + str(out) + ": 3 episodes, 21 steps; written" in res.output
    res = runner.invoke(
        main, ["edit", "delete", str(source), "--episodes", "9", "-o", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and "episode 9 out of range" in res.output
    res = runner.invoke(
        main, ["edit", "trim", str(out), "--episodes", "0", "--end", "3", "--in-place", "--json"]
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["info", str(out)])
    assert (
        'history: 2 edit(s), the last trim {"episodes": [0], "start": null, "end": 3}' in res.output
    )
    res = runner.invoke(main, ["info", str(out), "--episodes", "--json"])
    assert [r["length"] for r in __import__("json").loads(res.output)] == [3, 6, 8]
    res = runner.invoke(
        main, ["edit", "trim", str(out), "--episodes", "0", "--end", "3", "--in-place"]
    )
    assert res.exit_code == 0 and "nothing to do" in res.output
    res = runner.invoke(main, ["edit", "merge", "--help"])
    assert res.exit_code == 0 and "Merge datasets" in res.output


@pytest.mark.parametrize("command", ["delete", "keep", "split", "trim", "rename-task", "merge"])
def test_every_edit_command_has_help(command: str) -> None:
    result = CliRunner().invoke(main, ["edit", command, "--help"])
    assert result.exit_code == 0 and "Usage:" in result.output, result.output
