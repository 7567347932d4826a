"""A store survives kills in every window of creation and commit, says in one sentence what is
wrong when it cannot be read, and detects corrupted chunks through their crc32c checksums."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from geohat_data.embodiment import Embodiment
from geohat_data.store.integrity import CorruptChunkError, has_checksums
from geohat_data.store.lock import LEGACY_LOCK_NAME, lock_path
from geohat_data.store.reader import StoreError, open_store
from geohat_data.store.validate import validate_store
from geohat_data.store.writer import KILL_AT_ENV, EpisodeWriter, store_exists
from geohat_data.synthetic import synthetic_episode
from tests.helpers.append_forever import CAMERAS, episode_for

REPO = Path(__file__).resolve().parent.parent
HELPER = [sys.executable, str(REPO / "tests" / "helpers" / "append_forever.py")]
CREATION_STEPS = ("create:folder", "create:root", "create:data", "create:meta", "create:renamed")
APPEND_STEPS = ("append:data", "append:meta", "append:resized-ends", "append:committed")


@pytest.fixture(scope="module")
def emb() -> Embodiment:
    return Embodiment.load("fetch_mshab")


def _run_helper(path: Path, limit: int, kill_at: str | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    env.pop(KILL_AT_ENV, None)
    if kill_at:
        env[KILL_AT_ENV] = kill_at
    return subprocess.run(
        [*HELPER, str(path), str(limit)], cwd=REPO, env=env, capture_output=True, text=True
    )


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", *args], capture_output=True, text=True, cwd=REPO
    )


def _assert_episodes(path: Path, n: int, emb: Embodiment) -> None:
    store = open_store(path)
    assert store.num_episodes == n
    for i in range(n):
        ref, got = episode_for(i, emb), store.load_episode(i)
        np.testing.assert_array_equal(got.action, ref.action)
        np.testing.assert_array_equal(got.cameras["head"].rgb, ref.cameras["head"].rgb)


def _one_sentence(text: str) -> None:
    assert "Traceback" not in text and text.strip().count("\n") == 0, text


@pytest.mark.parametrize("step", CREATION_STEPS)
def test_kill_in_each_creation_step_leaves_nothing_or_an_empty_store(
    tmp_path: Path, emb: Embodiment, step: str
) -> None:
    """SIGKILL at each step of creation: the path then holds no store (before the rename) or a
    complete empty one (after it); `validate` says so in one sentence, and the same command run
    again builds the store, removing the temporary sibling the killed writer left."""
    path = tmp_path / "s.zarr"
    killed = _run_helper(path, 2, kill_at=step)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".s.zarr.creating-")]
    if step == "create:renamed":
        assert store_exists(path) and not leftovers
        assert validate_store(path).ok and open_store(path).num_episodes == 0
    else:
        assert not path.exists() and len(leftovers) == 1
        report = validate_store(path)
        assert report.errors == [f"{path}: no such dataset"]
    again = _run_helper(path, 2)
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [".s.zarr.lock", "s.zarr"]
    assert validate_store(path).ok
    _assert_episodes(path, 2, emb)


@pytest.mark.parametrize("step", APPEND_STEPS)
def test_kill_in_each_commit_step_keeps_the_committed_prefix(
    tmp_path: Path, emb: Embodiment, step: str
) -> None:
    """SIGKILL in each window of the commit protocol of the third append: the store validates
    with two episodes (three once the boundary is written), and a rerun completes it."""
    path = tmp_path / "s.zarr"
    killed = _run_helper(path, 4, kill_at=f"{step}@3")
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    report = validate_store(path)
    assert report.ok, report.errors
    assert open_store(path).num_episodes == (3 if step == "append:committed" else 2)
    assert _run_helper(path, 4).returncode == 0
    report = validate_store(path)
    assert report.ok and report.notes == [], (report.errors, report.notes)
    _assert_episodes(path, 4, emb)


def _legacy_interrupted(path: Path, emb: Embodiment) -> None:
    """What a writer from before atomic creation left when killed between the root group and
    data/: the root with its attributes (and the lock file inside), nothing else."""
    assert _run_helper(path, 1).returncode == 0
    shutil.rmtree(path / "data")
    shutil.rmtree(path / "meta")
    (path / LEGACY_LOCK_NAME).write_text("{}")


def test_interrupted_creation_is_explained_and_rebuilt(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "old.zarr"
    _legacy_interrupted(path, emb)
    assert not store_exists(path)
    for command in ("validate", "info"):
        run = _cli(command, str(path))
        assert run.returncode in (1, 2)
        text = (run.stdout + run.stderr).strip().splitlines()[0]
        assert "interrupted creation" in text and "data, meta" in text, text
        assert "Traceback" not in run.stdout + run.stderr
    with pytest.raises(StoreError, match="interrupted creation"):
        open_store(path)
    assert _run_helper(path, 2).returncode == 0  # the same command rebuilds and resumes
    assert validate_store(path).ok
    _assert_episodes(path, 2, emb)
    assert not (path / LEGACY_LOCK_NAME).exists()
    assert not [p for p in tmp_path.iterdir() if ".replaced-" in p.name]


def test_convert_resumes_over_an_interrupted_creation(tmp_path: Path) -> None:
    """The reported case: `convert` into a store whose data/ and meta/ never got made."""
    from tests.helpers.bags import write_bag

    bags = tmp_path / "bags"
    bags.mkdir()
    small = {"width": 160, "height": 120, "fx": 96.0, "fy": 96.0, "cx": 80.0, "cy": 60.0}
    write_bag(bags / "a.bag", duration_s=1.2, **small)
    out = tmp_path / "real.zarr"
    assert (
        _cli("convert", str(bags), "-o", str(out), "--no-progress", "--workers", "1").returncode
        == 0
    )
    shutil.rmtree(out / "data")
    shutil.rmtree(out / "meta")
    run = _cli("convert", str(bags), "-o", str(out), "--no-progress", "--workers", "1")
    assert run.returncode == 0, run.stderr
    assert "1 of 1 recordings converted" in run.stdout
    assert validate_store(out).ok and open_store(out).num_episodes == 1


def test_lock_lives_beside_the_store(tmp_path: Path, emb: Embodiment) -> None:
    """No file inside the store that zarr does not know (zarr warns when listing one)."""
    path = tmp_path / "s.zarr"
    assert _run_helper(path, 1).returncode == 0
    assert lock_path(path) == tmp_path / ".s.zarr.lock" and lock_path(path).is_file()
    assert sorted(p.name for p in path.iterdir()) == ["data", "meta", "zarr.json"]
    names = sorted(n for n, _ in zarr.open_group(str(path), mode="r").members())
    assert names == ["data", "meta"]


def test_existing_folder_that_is_not_a_store_is_refused(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "mine"
    path.mkdir()
    (path / "notes.txt").write_text("keep me")
    with pytest.raises(StoreError, match="exists and is a folder that is not a geohat store"):
        EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="t", source="s")
    assert (path / "notes.txt").read_text() == "keep me"
    empty = tmp_path / "empty.zarr"
    empty.mkdir()
    with EpisodeWriter(empty, embodiment=emb, cameras=CAMERAS, task="t", source="s") as w:
        w.append(episode_for(0, emb))
    assert validate_store(empty).ok


# ------------------------------------------------------------------------------ corruption
@pytest.fixture
def store3(tmp_path: Path, emb: Embodiment) -> Path:
    path = tmp_path / "c.zarr"
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="t", source="s") as w:
        for i in range(3):
            w.append(synthetic_episode(emb, 30, seed=i))  # rows 0-29, 30-59, 60-89
    return path


def _flip_two_bytes(chunk: Path) -> None:
    data = bytearray(chunk.read_bytes())
    mid = len(data) // 2
    data[mid] ^= 0xFF
    data[mid + 1] ^= 0x0F
    chunk.write_bytes(bytes(data))


def test_every_array_of_the_default_layout_is_checksummed(store3: Path) -> None:
    root = zarr.open_group(str(store3), mode="r")
    from geohat_data.store.reader import all_arrays

    arrays = {**all_arrays(root["data"]), **all_arrays(root["meta"])}
    assert len(arrays) > 12 and all(has_checksums(a) for a in arrays.values())
    assert open_store(store3).attrs["geohat_format"]["layout"]["checksum"] == "crc32c"


def test_flipped_bytes_in_an_rgb_chunk_fail_the_read_and_deep_validate(store3: Path) -> None:
    _flip_two_bytes(store3 / "data/head/rgb/c/2/0/0/0")  # rows 32-47: episode 1 only
    store = open_store(store3)
    with pytest.raises(CorruptChunkError, match=r"data/head/rgb chunk 2 \(rows 32-47"):
        store.load_episode(1)
    np.testing.assert_array_equal(  # the other episodes still read
        store.load_episode(0).cameras["head"].rgb, store.read("head/rgb", 0, 30)
    )
    run = _cli("validate", "--deep", "--json", str(store3))
    assert run.returncode == 1
    report = json.loads(run.stdout)
    assert [(c["array"], c["chunk"], c["episodes"]) for c in report["corrupted_chunks"]] == [
        ("data/head/rgb", 2, [1])
    ]
    assert "checksum mismatch" in report["errors"][0]
    text = _cli("validate", "--deep", str(store3)).stdout
    assert "ERROR data/head/rgb chunk 2 (rows 32-47, file data/head/rgb/c/2/0/0/0)" in text
    assert "episode 1" in text


def test_training_load_checks_every_chunk(store3: Path, tmp_path: Path) -> None:
    """GeoHATDataset decodes chunks itself (store/chunks.py ChunkDecoder, not zarr): an intact
    checksummed store loads exactly what zarr reads; two flipped bytes in an RGB chunk fail
    the load, RAM or mmap cache, naming the array, the chunk, its file and the episode."""
    from geohat_data.dataset import GeoHATDataset
    from geohat_data.store import cache
    from geohat_data.store.chunks import ChunkDecoder

    store = open_store(store3)
    for key, arr in store.arrays.items():
        assert has_checksums(arr), key
        dec = ChunkDecoder.for_array(arr)
        if key.endswith("intrinsic_cv"):
            continue
        assert dec is not None and dec.checksum, key
        ref = store.read(key)
        order = cache.held_order(key)
        ref = np.ascontiguousarray(ref.transpose(order) if order else ref)
        out = np.empty_like(ref)
        cache.load_rows([(store, key, 0, store.num_steps, out)], threads=2)
        assert np.array_equal(out.view(np.uint8), ref.view(np.uint8)), key

    _flip_two_bytes(store3 / "data/head/rgb/c/2/0/0/0")  # rows 32-47: episode 1 only
    pattern = (
        r"data/head/rgb chunk 2 \(rows 32-47, file data/head/rgb/c/2/0/0/0\): crc32c checksum "
        r"mismatch.*episode 1\b"
    )
    for kw in ({"cache": "ram"}, {"cache": "mmap", "cache_dir": tmp_path / "cache"}):
        with pytest.raises(CorruptChunkError, match=pattern) as info:
            GeoHATDataset(store3, split="all", progress=False, **kw)
        assert info.value.bad.episodes == [1] and str(store3) in str(info.value)
    assert not list((tmp_path / "cache").rglob("*.npy"))  # no cache file of damaged data
    # the undamaged camera still loads
    assert len(GeoHATDataset(store3, split="all", cameras=["wrist"], progress=False)) == 90


def test_deep_validate_lists_every_damaged_chunk_with_its_episodes(store3: Path) -> None:
    _flip_two_bytes(store3 / "data/wrist/pointmap/c/1/0/0/0")  # rows 16-31: episodes 0 and 1
    _flip_two_bytes(store3 / "data/state/c/0/0")  # rows 0-89: every episode
    _flip_two_bytes(store3 / "meta/episodes/c/0")
    report = validate_store(store3, deep=True)
    found = {(c.array, c.chunk): c.episodes for c in report.corrupted_chunks}
    assert found == {
        ("data/wrist/pointmap", 1): [0, 1],
        ("data/state", 0): [0, 1, 2],
        ("meta/episodes", 0): [0, 1, 2],
    }
    plain = validate_store(store3)  # the default checks stop at the first damaged chunk
    assert not plain.ok and "--deep" in plain.errors[-1]


def test_episode_ends_chunk_damage_is_one_sentence(store3: Path) -> None:
    _flip_two_bytes(store3 / "meta/episode_ends/c/0")
    for command in ("validate", "info"):
        run = _cli(command, str(store3))
        assert run.returncode != 0
        out = (run.stderr if command == "info" else run.stdout).strip().splitlines()[0]
        assert "meta/episode_ends chunk 0" in out and "checksum mismatch" in out, out
        assert "Traceback" not in run.stdout + run.stderr


@pytest.mark.parametrize(
    "meta_file,damage",
    [
        ("zarr.json", "truncate"),
        ("data/head/rgb/zarr.json", "garbage"),
        ("meta/episode_ends/zarr.json", "truncate"),
        ("data/zarr.json", "empty"),
        ("meta/zarr.json", "json-list"),
    ],
)
def test_unreadable_metadata_is_one_sentence_naming_the_file(
    store3: Path, meta_file: str, damage: str
) -> None:
    target = store3 / meta_file
    text = target.read_bytes()
    target.write_bytes(
        {
            "truncate": text[: len(text) // 2],
            "garbage": b"\x00\xff" + text[2:],
            "empty": b"",
            "json-list": b"[1, 2]",
        }[damage]
    )
    for command in ("validate", "info"):
        run = _cli(command, str(store3))
        assert run.returncode != 0
        message = run.stderr if command == "info" else run.stdout
        first = message.strip().splitlines()[0]
        assert f"the metadata file {meta_file}" in first, message
        assert "Traceback" not in run.stdout + run.stderr
    with pytest.raises(StoreError, match=f"metadata file {meta_file}"):
        open_store(store3)


def test_unchecksummed_layout_still_finds_chunks_that_do_not_decode(
    tmp_path: Path, emb: Embodiment
) -> None:
    path = tmp_path / "v1.zarr"
    with EpisodeWriter(
        path, embodiment=emb, cameras=CAMERAS, task="t", source="s", layout="geohat_v1"
    ) as w:
        w.append(synthetic_episode(emb, 20, seed=0))
    assert not has_checksums(zarr.open_array(str(path / "data/head/rgb"), mode="r"))
    chunk = path / "data/head/rgb/c/0/0/0/0"
    chunk.write_bytes(chunk.read_bytes()[:40])  # truncated: blosc cannot decode it
    report = validate_store(path, deep=True)
    assert [(c.array, c.chunk) for c in report.corrupted_chunks] == [("data/head/rgb", 0)]
    assert "does not decode" in report.corrupted_chunks[0].reason
    assert any("store no checksums" in n for n in report.notes)
