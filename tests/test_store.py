"""EpisodeWriter, reader, statistics, validation and crash safety on real zarr stores."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zarr

from geohat_data.config import ConfigError
from geohat_data.embodiment import Embodiment
from geohat_data.store.layout import load_layout
from geohat_data.store.lock import StoreLockedError
from geohat_data.store.reader import DatasetStore, StoreError, open_store
from geohat_data.store.validate import validate_store
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import synthetic_episode
from tests.helpers.append_forever import CAMERAS, episode_for

REPO = Path(__file__).resolve().parent.parent
HELPER = [sys.executable, "-m", "tests.helpers.append_forever"]


@pytest.fixture(scope="module")
def emb() -> Embodiment:
    return Embodiment.load("fetch_mshab")


def _write(path: Path, emb: Embodiment, seeds: list[int], length: int = 12) -> list:
    eps = [synthetic_episode(emb, length + s, seed=s) for s in seeds]
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="t", source="synthetic") as w:
        for ep in eps:
            w.append(ep)
    return eps


def test_round_trip_and_metadata(tmp_path: Path, emb: Embodiment) -> None:
    eps = _write(tmp_path / "s.zarr", emb, [0, 1, 2])
    store = open_store(tmp_path / "s.zarr")
    assert store.num_episodes == 3
    assert store.episode_ends.tolist() == np.cumsum([e.length for e in eps]).tolist()
    for i, ep in enumerate(eps):
        got = store.load_episode(i)
        np.testing.assert_array_equal(got.state, ep.state)
        np.testing.assert_array_equal(got.action, ep.action)
        for cam in CAMERAS:
            np.testing.assert_array_equal(got.cameras[cam].rgb, ep.cameras[cam].rgb)
            np.testing.assert_array_equal(
                got.cameras[cam].pointmap_valid, ep.cameras[cam].pointmap_valid
            )
            # int16 storage in steps of 2e-4 (scaled): at most half a step of error, zeros exact.
            np.testing.assert_allclose(
                got.cameras[cam].pointmap, ep.cameras[cam].pointmap, atol=1.01e-4, rtol=0
            )
            assert np.all(got.cameras[cam].pointmap[~ep.cameras[cam].pointmap_valid] == 0)
        meta = store.episode_meta(i)
        assert meta["seed"] == i and meta["length"] == ep.length and meta["index"] == i
    assert store.attrs["cameras"]["head"]["intrinsics_constant"] is True
    np.testing.assert_allclose(
        store.attrs["cameras"]["head"]["intrinsic_cv"], eps[0].cameras["head"].intrinsic_cv
    )


def test_stats_match_numpy_and_survive_reopen(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "s.zarr"
    eps = _write(path, emb, [3, 4])
    _write(path, emb, [5])  # reopen and append
    eps.append(synthetic_episode(emb, 17, seed=5))
    stats = open_store(path).stats()
    state = np.concatenate([e.state for e in eps]).astype(np.float64)
    assert stats["num_episodes"] == 3 and stats["num_steps"] == state.shape[0]
    np.testing.assert_allclose(stats["state"]["mean"], state.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["state"]["min"], state.min(0))
    np.testing.assert_allclose(
        stats["state"]["quantiles"]["q0.5"], np.quantile(state, 0.5, axis=0), rtol=1e-6
    )
    pts = np.concatenate(
        [e.cameras["head"].pointmap[e.cameras["head"].pointmap_valid] for e in eps]
    ).astype(np.float64)
    pm = stats["pointmap"]["head"]
    assert pm["count"] == pts.shape[0]
    np.testing.assert_allclose(pm["mean"], pts.mean(0), atol=1e-6)
    np.testing.assert_allclose(pm["std"], pts.std(0), atol=1e-5)
    np.testing.assert_allclose(pm["min"], pts.min(0), atol=1e-6)
    # Histogram quantiles are exact to one bin (0.002).
    np.testing.assert_allclose(pm["quantiles"]["q0.5"], np.quantile(pts, 0.5, axis=0), atol=0.0021)


def test_reopen_checks_layout(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "s.zarr"
    _write(path, emb, [0])
    with pytest.raises(StoreError, match="cameras"):
        EpisodeWriter(path, embodiment=emb, cameras={"head": {"height": 64, "width": 64}})
    with pytest.raises(StoreError, match="task"):
        EpisodeWriter(path, task="other")
    spec = dict(emb.spec, name="other", state={"names": [f"s{i}" for i in range(5)]})
    with pytest.raises(StoreError, match="embodiment"):
        EpisodeWriter(path, embodiment=Embodiment(spec))


def test_a_layout_on_a_base_merges_and_a_looping_base_is_refused(tmp_path: Path) -> None:
    v1, v2 = load_layout("geohat_v1"), load_layout("geohat_v2")
    assert set(v1["step_arrays"]) <= set(v2["step_arrays"])
    assert v2["codecs"] == v1["codecs"]

    # A variant by path that changes one codec level; the rest is its base's.
    variant = tmp_path / "variant.yaml"
    codec = "image_planar_delta_u8"
    variant.write_text(
        yaml.safe_dump({"base": "geohat_v2", "codecs": {codec: {"blosc": {"clevel": 1}}}})
    )
    merged = load_layout(str(variant))
    assert merged["codecs"][codec]["blosc"] == dict(v2["codecs"][codec]["blosc"], clevel=1)
    assert merged["codecs"][codec]["delta"] == v2["codecs"][codec]["delta"]
    assert merged["step_arrays"] == v2["step_arrays"]

    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(yaml.safe_dump({"base": str(b)}))
    b.write_text(yaml.safe_dump({"base": str(a)}))
    with pytest.raises(ConfigError, match="base chain loops"):
        load_layout(str(a))
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"base": "no_such_layout"}))
    with pytest.raises(ConfigError) as err:
        load_layout(str(bad))
    assert str(bad) in str(err.value) and "no layouts definition named" in str(err.value)


def test_bad_episodes_are_refused_without_writing(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "s.zarr"
    _write(path, emb, [0])
    ep = synthetic_episode(emb, 10, seed=1)
    ep.cameras["head"].pointmap[0, 0, 0] = (0.1, 0.1, 0.1)
    ep.cameras["head"].pointmap_valid[0, 0, 0] = False
    with EpisodeWriter(path) as w:
        with pytest.raises(ValueError, match="head/pointmap is non-zero at an invalid pixel"):
            w.append(ep)
        bad_state = synthetic_episode(emb, 10, seed=2)
        bad_state.state[3, 4] = np.nan
        with pytest.raises(ValueError, match="state has a non-finite value at step 3, dim 4"):
            w.append(bad_state)
        assert w.num_episodes == 1
    assert validate_store(path).ok


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ("nan", "head/pointmap has non-finite values"),
        ("z_negative", "head/pointmap has a valid point with z <= 0"),
        ("too_far", r"head/pointmap reaches \|7\.000\|, beyond what the layout's quantized"),
        ("too_close", "head/pointmap has a valid point closer than the storage step"),
    ],
)
def test_bad_pointmaps_are_refused(tmp_path: Path, emb: Embodiment, fault: str, message: str):
    path = tmp_path / "s.zarr"
    _write(path, emb, [0])
    ep = synthetic_episode(emb, 20, seed=1)
    pm, valid = ep.cameras["head"].pointmap, ep.cameras["head"].pointmap_valid
    t, v, u = 17, 3, 5  # past the accumulator's first block of pixels
    valid[t, v, u] = True
    pm[t, v, u] = {
        "nan": (np.nan, 0.1, 0.2),
        "z_negative": (0.1, 0.1, -0.2),
        "too_far": (7.0, 0.1, 0.2),
        "too_close": (0.0, 0.0, 5e-5),
    }[fault]
    with EpisodeWriter(path) as w:
        with pytest.raises(ValueError, match=message):
            w.append(ep)
        assert w.num_episodes == 1
    assert validate_store(path).ok


def test_pointmap_accumulator_matches_direct_figures() -> None:
    from geohat_data.store.stats import (
        POINTMAP_HIST_BINS,
        POINTMAP_HIST_RANGE,
        pointmap_accumulator,
    )

    rng = np.random.default_rng(0)
    pm = rng.uniform(-0.7, 0.7, (20, 64, 96, 3)).astype(np.float32)  # several blocks
    pm[..., 2] = np.abs(pm[..., 2]) + 0.01
    pm[0, 0, 0] = (-2.0, 2.0, 0.3)  # outside the histogram range: clipped into the end bins
    valid = rng.random(pm.shape[:3]) > 0.2
    pm[~valid] = 0
    acc = pointmap_accumulator(pm, valid)
    pts = pm[valid].astype(np.float64)
    assert acc["count"] == len(pts) and acc["finite"] and not acc["invalid_nonzero"]
    np.testing.assert_allclose(acc["moments"][:, 0], pts.sum(0), rtol=1e-9)
    np.testing.assert_allclose(acc["moments"][:, 1], (pts**2).sum(0), rtol=1e-9)
    np.testing.assert_array_equal(acc["moments"][:, 2], pts.min(0))
    np.testing.assert_array_equal(acc["moments"][:, 3], pts.max(0))
    lo, hi = POINTMAP_HIST_RANGE
    for axis in range(3):
        clipped = np.clip(pts[:, axis], lo, hi - 1e-9)
        want, _ = np.histogram(clipped, bins=POINTMAP_HIST_BINS, range=(lo, hi))
        # Bin edges are computed in float32 here and float64 by numpy: a point sitting on an
        # edge may land one bin over.
        assert acc["hist"][axis].sum() == len(pts)
        assert np.abs(acc["hist"][axis] - want).sum() <= 2 * 1e-4 * len(pts)
    pm[3, 1, 1] = (0.1, 0.0, 0.0)
    valid[3, 1, 1] = False
    pm[19, 2, 2, 0] = np.inf
    valid[19, 2, 2] = True
    bad = pointmap_accumulator(pm, valid)
    assert bad["invalid_nonzero"] and not bad["finite"]


def test_episode_image_size_is_checked_per_camera(tmp_path: Path, emb: Embodiment) -> None:
    from geohat_data.episode import CameraFrames

    path = tmp_path / "s.zarr"
    _write(path, emb, [0])
    ep = synthetic_episode(emb, 5, seed=1)
    wrist = ep.cameras["wrist"]
    ep.cameras["wrist"] = CameraFrames(
        rgb=wrist.rgb[:, :-2],
        pointmap=wrist.pointmap[:, :-2],
        pointmap_valid=wrist.pointmap_valid[:, :-2],
        intrinsic_cv=wrist.intrinsic_cv,
    )
    h, w = ep.cameras["head"].rgb.shape[1:3]
    with EpisodeWriter(path) as w_:
        with pytest.raises(
            ValueError, match=f"wrist/rgb is {h - 2}x{w}, the dataset stores {h}x{w}"
        ):
            w_.append(ep)
        assert w_.num_episodes == 1


def test_chunk_encoder_writes_the_bytes_zarr_writes(
    tmp_path: Path, emb: Embodiment, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The writer encodes chunks itself (store/chunks.py); a store written that way must hold
    the same files, byte for byte, as one written through zarr alone: whole chunks, chunks
    shared by two episodes (from the remembered tail, and read back after reopening), edge
    chunks, an all-fill chunk (zarr stores none) and a failed append in between."""
    from geohat_data.store import chunks, writer

    eps = [synthetic_episode(emb, n, seed=i) for i, n in enumerate([32, 32, 3, 50, 21])]
    eps[1].cameras["wrist"].pointmap[:] = 0
    eps[1].cameras["wrist"].pointmap_valid[:] = False
    broken = synthetic_episode(emb, 40, seed=9)
    stored = []
    real_store = chunks.ChunkEncoder._store_chunks

    def counting(self, first_chunk, rows, n_chunks):
        stored.append((self.array.path, first_chunk, n_chunks))
        if self.array.path.endswith("wrist/rgb") and len(rows) == 40 + 3:
            raise OSError("disk full")  # fails midway through the arrays of `broken`
        return real_store(self, first_chunk, rows, n_chunks)

    def write_all(path: Path) -> None:
        kw = {"embodiment": emb, "cameras": CAMERAS, "task": "t", "source": "s"}
        with EpisodeWriter(path, **kw) as w:
            for ep in eps[:3]:
                w.append(ep)
            if stored:
                with pytest.raises(OSError, match="disk full"):
                    w.append(broken)
            w.append(eps[3])
        with EpisodeWriter(path) as w:  # reopened: the shared chunk is read back
            w.append(eps[4])

    monkeypatch.setattr(chunks.ChunkEncoder, "_store_chunks", counting)
    write_all(tmp_path / "fast.zarr")
    assert ("data/wrist/pointmap", 2, 2) in stored
    monkeypatch.setattr(
        writer,
        "write_rows",
        lambda arr, enc, start, rows: arr.__setitem__(slice(start, start + len(rows)), rows),
    )
    stored.clear()
    write_all(tmp_path / "zarr.zarr")
    assert stored == []

    def chunk_files(root: Path) -> dict[str, bytes]:
        return {
            f.relative_to(root).as_posix(): f.read_bytes()
            for f in sorted(root.rglob("*"))
            if f.is_file() and "/c/" in f.relative_to(root).as_posix()
        }

    fast, slow = chunk_files(tmp_path / "fast.zarr"), chunk_files(tmp_path / "zarr.zarr")
    assert sorted(fast) == sorted(slow)
    assert "data/wrist/pointmap/c/2/0/0/0" not in fast and "data/head/pointmap/c/2/0/0/0" in fast
    assert [k for k in fast if fast[k] != slow[k]] == []
    assert validate_store(tmp_path / "fast.zarr").ok
    got = open_store(tmp_path / "fast.zarr").load_episode(3)
    np.testing.assert_array_equal(got.cameras["wrist"].rgb, eps[3].cameras["wrist"].rgb)


def test_chunk_encoder_through_another_store() -> None:
    """Stores other than LocalStore get the chunks through the store API (same bytes)."""
    from zarr.storage import MemoryStore

    from geohat_data.store.chunks import ChunkEncoder, write_rows

    rows = np.random.default_rng(0).integers(0, 255, (37, 4, 5, 3), dtype=np.uint8)
    stores = []
    for use_encoder in (True, False):
        store = MemoryStore()
        arr = zarr.create_array(
            store,
            shape=(37, 4, 5, 3),
            chunks=(8, 4, 5, 3),
            dtype="uint8",
            fill_value=0,
            compressors=[zarr.codecs.BloscCodec(cname="zstd", clevel=3)],
        )
        enc = ChunkEncoder.for_array(arr) if use_encoder else None
        assert (enc is not None) == use_encoder
        write_rows(arr, enc, 0, rows[:20])
        write_rows(arr, enc, 20, rows[20:])
        np.testing.assert_array_equal(arr[:], rows)
        stores.append(store)
    chunk_keys = sorted(k for k in stores[1]._store_dict if k.startswith("c/"))
    assert chunk_keys == sorted(k for k in stores[0]._store_dict if k.startswith("c/"))
    for k in chunk_keys:
        assert stores[0]._store_dict[k].to_bytes() == stores[1]._store_dict[k].to_bytes(), k


def test_chunk_decoder_reads_what_zarr_reads(tmp_path: Path, emb: Embodiment) -> None:
    """The training cache decodes chunks itself (store/chunks.py ChunkDecoder, store/cache.py);
    it must give zarr's values bit for bit: every array of a store, whole or from rows that
    split chunks, an all-fill chunk zarr never stored, RGB held channel-first, and arrays whose
    codecs it does not know (read through zarr)."""
    from geohat_data.store import cache
    from geohat_data.store.chunks import ChunkDecoder

    path = tmp_path / "s.zarr"
    _write(path, emb, [0, 1, 2, 3], length=13)
    # an all-invalid camera chunk: zarr stores no file for it
    with EpisodeWriter(path) as w:
        ep = synthetic_episode(emb, 16 * 3, seed=7)
        ep.cameras["wrist"].pointmap[:] = 0
        ep.cameras["wrist"].pointmap_valid[:] = False
        w.append(ep)
    store = open_store(path)
    assert not (path / "data/wrist/pointmap_valid/c/5/0/0").exists()
    keys = [k for k in store.arrays if not k.endswith("intrinsic_cv")]
    for key in keys:  # the default layout ends every chain in crc32c: checked, then decoded
        dec = ChunkDecoder.for_array(store.arrays[key])
        assert dec is not None and dec.checksum, key
    n = store.num_steps
    for a, b in [(0, n), (3, 17), (15, 16), (20, n - 1)]:
        for key in keys:
            ref = store.read(key, a, b)
            order = cache.held_order(key)
            ref = ref.transpose(order) if order else ref
            out = np.full(
                cache.held_layout(key, (b - a, *store.arrays[key].shape[1:])),
                3,
                dtype=store.arrays[key].dtype,
            )
            cache.load_rows([(store, key, a, b, out)], threads=2)
            assert out.dtype == ref.dtype and out.shape == ref.shape, key
            assert np.array_equal(out.view(np.uint8), np.ascontiguousarray(ref).view(np.uint8)), (
                key,
                a,
                b,
            )

    # codecs the decoder does not know: zarr reads them, same result
    group = zarr.open_group(str(tmp_path / "other.zarr"), mode="w", zarr_format=3)
    x = np.random.default_rng(0).normal(size=(40, 5, 3)).astype(np.float32)
    for name, kw in {
        "zstd": {"compressors": [zarr.codecs.ZstdCodec(level=1)]},
        "sharded": {"shards": (16, 5, 3)},
    }.items():
        arr = group.create_array(name, shape=x.shape, chunks=(8, 5, 3), dtype="float32", **kw)
        arr[:] = x
        assert ChunkDecoder.for_array(arr) is None
    other = DatasetStore.__new__(DatasetStore)  # just the arrays and their committed length
    other.path = tmp_path / "other.zarr"
    other.arrays = {"zstd": group["zstd"], "sharded": group["sharded"]}
    other.episode_ends = np.array([40])
    for key in other.arrays:
        out = np.empty_like(x[5:33])
        cache.load_rows([(other, key, 5, 33, out)])
        np.testing.assert_array_equal(out, x[5:33])


def test_fixed_scale_fast_path_is_exact() -> None:
    """The float32 decoding of the PointMap's fixed-scale codec equals numcodecs' float64 one
    for every int16 value, and is used only where that holds."""
    from numcodecs import FixedScaleOffset

    from geohat_data.store.chunks import _fast_fixed_scale

    enc = np.arange(-(2**15), 2**15, dtype=np.int16)
    for scale in (5000, 1000, 3, 0.5, 2**20):
        codec = FixedScaleOffset(offset=0, scale=scale, dtype="<f4", astype="<i2")
        fast = _fast_fixed_scale(codec)
        assert fast is not None
        got = np.divide(enc, fast, dtype=np.float32)
        assert np.array_equal(got.view(np.uint32), codec.decode(enc).view(np.uint32)), scale
    for kw in (
        {"offset": 1, "scale": 5000},
        {"offset": 0, "scale": -5000},
        {"offset": 0, "scale": 0.1},
        {"offset": 0, "scale": 5000, "astype": "<i4"},
    ):
        kw = {"dtype": "<f4", "astype": "<i2", **kw}
        assert _fast_fixed_scale(FixedScaleOffset(**kw)) is None, kw


def test_interrupted_append_is_trimmed(tmp_path: Path, emb: Embodiment) -> None:
    """Replay the writer's steps 1-2 and half of 3 by hand, as a crash would leave them."""
    path = tmp_path / "s.zarr"
    _write(path, emb, [0, 1])
    committed = open_store(path).num_steps
    root = zarr.open_group(str(path), mode="r+")
    for key in ("state", "action", "head/rgb"):
        arr = root[f"data/{key}"]
        arr.resize((committed + 7, *arr.shape[1:]))
        arr[committed:] = 1
    ends = root["meta/episode_ends"]
    ends.resize((3,))  # grown, but the new end never written: reads as 0
    report = validate_store(path)
    assert report.ok, report.errors
    assert any("uncommitted" in n for n in report.notes)
    assert open_store(path).num_episodes == 2
    with EpisodeWriter(path) as w:
        assert w.num_episodes == 2 and w.num_steps == committed
        w.append(synthetic_episode(emb, 5, seed=9))
    store = open_store(path)
    assert store.num_episodes == 3 and store.arrays["head/rgb"].shape[0] == committed + 5
    assert validate_store(path).notes == []


def test_validate_names_the_fault(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "s.zarr"
    _write(path, emb, [0, 1])
    root = zarr.open_group(str(path), mode="r+")
    pm = root["data/wrist/pointmap"]
    valid = np.asarray(root["data/wrist/pointmap_valid"][20])
    frame = np.asarray(pm[20])
    v, u = np.argwhere(~valid)[0]
    frame[v, u] = (0.5, 0.5, 0.5)
    pm[20] = frame
    root["data/state"][4, 2] = np.inf
    report = validate_store(path)
    assert not report.ok
    assert any(
        e.startswith("data/wrist/pointmap[20] (episode 1, step 8): non-zero at 1 invalid")
        for e in report.errors
    ), report.errors
    assert any(e.startswith("data/state[4, 2]: not finite") for e in report.errors)
    attrs = dict(root.attrs)
    del attrs["control_hz"]
    root.attrs.put(attrs)
    report = validate_store(path)
    assert any("control_hz" in e for e in report.errors)


def test_validate_cli_json_and_exit_code(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "s.zarr"
    _write(path, emb, [0])
    ok = subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", "validate", str(path), "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["ok"] is True
    zarr.open_group(str(path), mode="r+")["meta/episode_ends"][0] = 10**6
    bad = subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", "validate", str(path)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert bad.returncode == 1 and "meta/episode_ends[0]" in bad.stdout
    info = subprocess.run(
        [sys.executable, "-m", "geohat_data.cli", "info", str(tmp_path / "s.zarr"), "--json"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert info.returncode == 0 and json.loads(info.stdout)["episodes"] == 0


def _start_helper(path: Path, limit: int, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [*HELPER, str(path), str(limit), *extra],
        cwd=REPO,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_second_writer_is_refused_and_stale_lock_recovered(tmp_path: Path, emb: Embodiment) -> None:
    path = tmp_path / "s.zarr"
    holder = _start_helper(path, 1, "hold")
    try:
        lines = [holder.stdout.readline() for _ in range(3)]
        assert lines[-1].strip() == "finished", (
            lines,
            holder.stderr.read() if holder.poll() is not None else "",
        )
        with pytest.raises(StoreLockedError, match=f"pid {holder.pid}"):
            EpisodeWriter(path)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with EpisodeWriter(path) as w:  # the dead holder's lock is free again
        assert w.num_episodes == 1


def test_sigkill_at_random_points_leaves_a_valid_store(tmp_path: Path, emb: Embodiment) -> None:
    """Kill a writer with SIGKILL at random moments, again and again, resuming the same store."""
    path = tmp_path / "kill.zarr"
    rng = random.Random(1234)
    kills = 0
    total_done = 0
    for _round in range(16):
        proc = _start_helper(path, 10**6)
        opened = proc.stdout.readline().split()
        assert opened and opened[0] == "open", proc.stderr.read()
        start_count = int(opened[1])
        time.sleep(rng.uniform(0.0, 1.5))
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate()
        kills += 1
        done = [int(line.split()[1]) for line in out.splitlines() if line.startswith("done")]
        printed = start_count + len(done)
        report = validate_store(path)
        assert report.ok, (report.errors, _round)
        store = open_store(path)
        # The kill can land after a commit but before its "done" line: at most one more.
        assert store.num_episodes in (printed, printed + 1), (store.num_episodes, printed)
        total_done = store.num_episodes
    assert kills == 16 and total_done >= 3, total_done
    store = open_store(path)
    for i in range(store.num_episodes):
        ref = episode_for(i, emb)
        got = store.load_episode(i)
        assert got.length == ref.length
        np.testing.assert_array_equal(got.action, ref.action)
        np.testing.assert_array_equal(got.cameras["wrist"].rgb, ref.cameras["wrist"].rgb)
    assert store.stats()["num_episodes"] == store.num_episodes
