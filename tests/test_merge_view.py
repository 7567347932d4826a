"""Merging stores (shards) and rendering an episode for a person."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geohat_data.embodiment import Embodiment
from geohat_data.store.merge import MergeError, merge_stores
from geohat_data.store.reader import open_store
from geohat_data.store.validate import validate_store
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import synthetic_episode
from tests.helpers.append_forever import CAMERAS


@pytest.fixture(scope="module")
def emb() -> Embodiment:
    return Embodiment.load("fetch_mshab")


def _store(path: Path, emb: Embodiment, seeds: list[int], task: str = "t") -> Path:
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task=task, source="sim") as w:
        for s in seeds:
            ep = synthetic_episode(emb, 8 + s % 5, seed=s)
            ep.meta.update(source="sim", env_id="Synthetic-v0", task=task)
            w.append(ep)
    return path


def test_merge_renumbers_and_recomputes_stats(tmp_path: Path, emb: Embodiment) -> None:
    a = _store(tmp_path / "a.zarr", emb, [0, 2, 4])
    b = _store(tmp_path / "b.zarr", emb, [1, 3])
    single = _store(tmp_path / "single.zarr", emb, [0, 2, 4, 1, 3])
    report = merge_stores([a, b], tmp_path / "m.zarr", progress=False)
    assert report.copied == 5 and report.duplicates == 0
    merged, ref = open_store(tmp_path / "m.zarr"), open_store(single)
    assert [m["seed"] for m in merged.all_episode_meta()] == [0, 2, 4, 1, 3]
    assert [m["index"] for m in merged.all_episode_meta()] == list(range(5))
    assert merged.episode_meta(3)["merged_from"]["path"].endswith("b.zarr")
    np.testing.assert_array_equal(merged.episode_ends, ref.episode_ends)
    for i in range(5):
        got, want = merged.load_episode(i), ref.load_episode(i)
        np.testing.assert_array_equal(got.action, want.action)
        np.testing.assert_array_equal(got.cameras["head"].pointmap, want.cameras["head"].pointmap)
    for key in ("state", "action"):
        np.testing.assert_allclose(merged.stats()[key]["mean"], ref.stats()[key]["mean"], rtol=1e-6)
    assert merged.stats()["pointmap"]["wrist"]["count"] == ref.stats()["pointmap"]["wrist"]["count"]
    assert validate_store(tmp_path / "m.zarr").ok
    again = merge_stores([a], tmp_path / "m.zarr", progress=False)  # same episodes again
    assert again.copied == 0 and again.duplicates == 3


def test_merge_refuses_different_layouts(tmp_path: Path, emb: Embodiment) -> None:
    a = _store(tmp_path / "a.zarr", emb, [0])
    other_emb = emb.with_state_names([*emb.state_names, "extra_0"])
    with EpisodeWriter(
        tmp_path / "c.zarr", embodiment=other_emb, cameras=CAMERAS, task="t", source="sim"
    ) as w:
        ep = synthetic_episode(other_emb, 5, seed=9)
        w.append(ep)
    with pytest.raises(MergeError, match="c.zarr.*'embodiment' differs"):
        merge_stores([a, tmp_path / "c.zarr"], tmp_path / "m.zarr", progress=False)
    d = _store(tmp_path / "d.zarr", emb, [5], task="other")
    with pytest.raises(MergeError, match="different tasks"):
        merge_stores([a, d], tmp_path / "m.zarr", progress=False)
    with pytest.raises(MergeError, match="one of the inputs"):
        merge_stores([a, d], a, task="x", progress=False)
    assert not (tmp_path / "m.zarr" / "zarr.json").exists()


def test_view_writes_video_and_contact_sheet(tmp_path: Path, emb: Embodiment) -> None:
    import imageio.v2 as imageio

    from geohat_data.view import render_episode

    store = _store(tmp_path / "a.zarr", emb, [0, 3])
    out = render_episode(store, 1, tmp_path / "view")
    frames = imageio.mimread(out["video"])
    assert len(frames) == 11  # episode 1 has 8 + 3 steps
    assert frames[0].shape == (256, 4 * 256, 3)  # 2 cameras x (rgb, depth), upscaled x2
    sheet = imageio.imread(out["sheet"])
    assert sheet.shape[0] > 500 and sheet.shape[1] > 500 and sheet.std() > 10
    with pytest.raises(IndexError, match="episode 5 out of range"):
        render_episode(store, 5, tmp_path / "view")
