"""The diffusion_policy export, read back with a zarr-format-2 reader and compared with the store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from geohat_data.export import export_store
from geohat_data.splits import val_mask
from geohat_data.store.reader import open_store
from tests.helpers.small_store import LENGTHS, small_store


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("dp") / "s.zarr")


def _read_format2(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray, dict]:
    """What diffusion_policy's ReplayBuffer sees: a zarr v2 group with data/* and meta/*."""
    assert json.loads((path / ".zgroup").read_text())["zarr_format"] == 2
    assert json.loads((path / "data" / "state" / ".zarray").read_text())["zarr_format"] == 2
    root = zarr.open_group(str(path), mode="r", zarr_format=2)
    data = {name: np.asarray(arr[:]) for name, arr in root["data"].arrays()}
    return data, np.asarray(root["meta"]["episode_ends"][:]), dict(root.attrs)


@pytest.mark.parametrize(
    ("episodes", "cameras"), [(None, None), ([3, 0, 4], ["wrist"])], ids=["all", "subset"]
)
def test_dp_export_equals_store(store: Path, tmp_path: Path, episodes, cameras) -> None:
    out = tmp_path / "dp.zarr"
    report = export_store(store, "diffusion_policy", out, episodes, cameras, progress=False)
    ds = open_store(store)
    eps = list(range(ds.num_episodes)) if episodes is None else episodes
    cams = ds.cameras if cameras is None else cameras
    data, ends, attrs = _read_format2(out)

    lengths = [LENGTHS[i] for i in eps]
    np.testing.assert_array_equal(ends, np.cumsum(lengths))
    assert ends.dtype == np.int64
    expected_keys = {"state", "action"} | {
        f"{c}_{k}" for c in cams for k in ("rgb", "pointmap", "pointmap_valid", "intrinsics")
    }
    assert set(data) == expected_keys
    scale = ds.attrs["pointmap"]["scale"]
    loaded = [ds.load_episode(i) for i in eps]
    np.testing.assert_array_equal(data["state"], np.concatenate([e.state for e in loaded]))
    np.testing.assert_array_equal(data["action"], np.concatenate([e.action for e in loaded]))
    for cam in cams:
        frames = [e.cameras[cam] for e in loaded]
        rgb = data[f"{cam}_rgb"]
        assert rgb.dtype == np.uint8 and rgb.shape[1:] == (32, 32, 3)  # HWC
        np.testing.assert_array_equal(rgb, np.concatenate([f.rgb for f in frames]))
        pm = data[f"{cam}_pointmap"]
        assert pm.dtype == np.float32
        want = np.concatenate([f.pointmap for f in frames]).astype(np.float64) / scale
        np.testing.assert_allclose(pm, want, rtol=1e-6, atol=0)
        valid = data[f"{cam}_pointmap_valid"]
        assert valid.dtype == np.bool_
        np.testing.assert_array_equal(valid, np.concatenate([f.pointmap_valid for f in frames]))
        assert np.all(pm[~valid] == 0) and np.all(pm[valid][:, 2] > 0)
        k = data[f"{cam}_intrinsics"]
        assert k.dtype == np.float32 and k.shape == (sum(lengths), 3, 3)
        np.testing.assert_array_equal(k, np.concatenate([f.per_step_intrinsics() for f in frames]))
    # Episode boundaries slice the same episodes back out.
    starts = np.concatenate([[0], ends[:-1]])
    for e, s, t in zip(loaded, starts, ends, strict=True):
        np.testing.assert_array_equal(data["action"][s:t], e.action)

    meta = attrs["geohat_export"]
    emb = ds.embodiment
    assert meta["state_names"] == emb.state_names and meta["action_names"] == emb.action_names
    assert meta["source_episodes"] == eps and meta["control_hz"] == emb.control_hz
    assert [m["index"] for m in meta["episode_meta"]] == eps
    mask = val_mask(ds.num_episodes)[eps]
    assert meta["split"]["val_episodes"] == np.flatnonzero(mask).tolist()
    state_attrs = zarr.open_group(str(out), mode="r", zarr_format=2)["data/state"].attrs
    assert state_attrs["names"] == emb.state_names

    assert report.steps == sum(lengths) and report.episodes == eps
    assert set(report.keys) == {f"data/{k}" for k in expected_keys} | {"meta/episode_ends"}
    assert report.keys["data/state"].shape == [sum(lengths), emb.state_dim]
    assert all(k.bytes > 0 for k in report.keys.values())
    assert any(w == "intrinsics" for w, _ in report.left_out)
