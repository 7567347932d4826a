"""GeoHATDataset and Normalizer on small synthetic stores written with EpisodeWriter."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from geohat_data.dataset import (
    GeoHATDataset,
    IndexBatchSampler,
    Normalizer,
    make_loader,
    pooled_stats,
)
from geohat_data.embodiment import Embodiment
from geohat_data.store.reader import DatasetStore, open_store
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import synthetic_episode

torch.set_num_threads(1)

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}
H = 16
# Episode lengths below and above the horizon, so some windows pad and some do not.
LENGTHS_A = (20, 9, 14, 25, 11)
LENGTHS_B = (12, 18, 7)
GRIPPER = 7  # the absolute dim of fetch_mshab
HEAD = (8, 9)  # held at 0 in every episode, as MS-HAB records them: constant dims


def _write(path: Path, emb: Embodiment, lengths: tuple[int, ...], seed0: int) -> Path:
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="t", source="synthetic") as w:
        for i, n in enumerate(lengths):
            ep = synthetic_episode(emb, n, seed=seed0 + i)
            if emb.action_dim == 13:
                ep.action[:, list(HEAD)] = 0.0
            w.append(ep)
    return path


@pytest.fixture(scope="module")
def emb() -> Embodiment:
    return Embodiment.load("fetch_mshab")


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory, emb: Embodiment) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("stores")
    small = Embodiment(
        {
            "name": "tiny_arm",
            "control_hz": 10,
            "state": {"names": [f"q{i}" for i in range(8)]},
            "action": {
                "dims": [{"name": f"j{i}", "kind": "delta"} for i in range(6)]
                + [{"name": "gripper", "kind": "absolute"}]
                + [{"name": "vx", "kind": "velocity"}, {"name": "wz", "kind": "velocity"}],
                "subspaces": {"arm": list(range(7)), "base": [7, 8]},
            },
        }
    )
    return {
        "a": _write(root / "a.zarr", emb, LENGTHS_A, 0),
        "b": _write(root / "b.zarr", emb, LENGTHS_B, 10),
        "tiny": _write(root / "tiny.zarr", small, (5,), 20),
    }


@pytest.fixture(scope="module")
def raw_a(stores: dict[str, Path]) -> dict[str, np.ndarray]:
    s = open_store(stores["a"])
    out = {
        k: s.read(k)
        for k in (
            "state",
            "action",
            "head/rgb",
            "head/pointmap",
            "head/pointmap_valid",
            "wrist/pointmap",
        )
    }
    out["starts"], out["ends"] = s.episode_starts, s.episode_ends
    return out


@pytest.fixture(scope="module")
def ds_all(stores: dict[str, Path]) -> GeoHATDataset:
    return GeoHATDataset(stores["a"], split="all", horizon=H)


def _window(raw: dict[str, np.ndarray], ep: int, t: int) -> np.ndarray:
    s, e = raw["starts"][ep], raw["ends"][ep]
    return raw["action"][s + t : min(s + t + H, e)]


def _assert_trees_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            _assert_trees_equal(a[k], b[k])
        else:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert torch.equal(a[k], b[k]), k


# ------------------------------------------------------------------------------ windows
def test_layout_and_windows_equal_raw(ds_all: GeoHATDataset, raw_a: dict) -> None:
    assert len(ds_all) == sum(LENGTHS_A) and ds_all.num_episodes == len(LENGTHS_A)
    b = ds_all.get_batch(np.arange(len(ds_all)))
    assert ds_all.sample_steps.tolist() == b["step"].tolist()
    assert int((ds_all.sample_steps == 0).sum()) == len(LENGTHS_A)
    n_arm, n_base = len(ds_all.embodiment.arm_dims), len(ds_all.embodiment.base_dims)
    assert (
        b["rgb"]["head"].shape == (len(ds_all), 3, 126, 126)
        and b["rgb"]["head"].dtype == torch.uint8
    )
    assert b["pointmap"]["wrist"].shape == (len(ds_all), 126, 126, 3)
    assert b["pointmap_valid"]["head"].dtype == torch.bool
    assert b["action_arm"].shape == (len(ds_all), H, n_arm) and n_arm == 11
    assert b["action_base"].shape == (len(ds_all), H, n_base) and n_base == 2
    assert b["state"].shape == (len(ds_all), 31)

    act = ds_all.unnormalize_action(b["action_arm"].numpy(), b["action_base"].numpy())
    state = ds_all.state_normalizer.unnormalize(b["state"].numpy())
    for i in range(len(ds_all)):
        ep, t = int(b["episode"][i]), int(b["step"][i])
        g = raw_a["starts"][ep] + t
        win = _window(raw_a, ep, t)
        n = len(win)
        assert b["is_pad"][i].tolist() == [False] * n + [True] * (H - n)
        np.testing.assert_allclose(act[i, :n], win, atol=2e-6)
        np.testing.assert_allclose(state[i], raw_a["state"][g], atol=2e-6)
        # val/all default: centre crop 128 -> 126 at (1, 1)
        np.testing.assert_array_equal(
            b["rgb"]["head"][i].numpy(), raw_a["head/rgb"][g, 1:127, 1:127].transpose(2, 0, 1)
        )
        np.testing.assert_array_equal(
            b["pointmap"]["head"][i].numpy(), raw_a["head/pointmap"][g, 1:127, 1:127]
        )
        np.testing.assert_array_equal(
            b["pointmap_valid"]["head"][i].numpy(), raw_a["head/pointmap_valid"][g, 1:127, 1:127]
        )


@pytest.mark.parametrize("cache", ["ram", "mmap"])
def test_pointmaps_are_held_as_their_int16_codes(
    stores: dict, raw_a: dict, tmp_path: Path, cache: str
) -> None:
    """The fixed-scale layout's PointMaps are held as int16 codes (half the bytes of float32),
    and a batch turns them into exactly the values zarr decodes."""
    from geohat_data.store.cache import code_scales
    from geohat_data.store.chunks import ChunkDecoder
    from geohat_data.training.datamodule import dataset_bytes

    ds = GeoHATDataset(stores["a"], split="all", horizon=H, cache=cache, cache_dir=tmp_path)
    held = ds._arrays["head/pointmap"]
    assert held.dtype == np.int16 and ds._code_scales["head/pointmap"] == np.float32(5000)
    assert ds._arrays["head/rgb"].dtype == np.uint8 and "head/rgb" not in ds._code_scales
    np.testing.assert_array_equal(held / np.float32(5000), raw_a["head/pointmap"])
    b = ds.get_batch(np.arange(len(ds)))
    assert b["pointmap"]["head"].dtype == torch.float32
    g = raw_a["starts"][b["episode"].numpy()] + b["step"].numpy()
    np.testing.assert_array_equal(b["pointmap"]["wrist"].numpy(),
                                  raw_a["wrist/pointmap"][g, 1:127, 1:127])  # fmt: skip
    if cache == "mmap":
        assert sorted(f.name for f in tmp_path.rglob("*pointmap.codes.npy")) == [
            "head__pointmap.codes.npy", "wrist__pointmap.codes.npy"]  # fmt: skip
    # What choose_cache budgets: 2 cameras x (3 + 2 x 3 + 1) bytes per pixel, plus the lowdim.
    store = open_store(stores["a"])
    lowdim = store.num_steps * 4 * (store.arrays["state"].shape[1] + store.arrays["action"].shape[1])
    assert dataset_bytes([stores["a"]]) == store.num_steps * 2 * 128 * 128 * 10 + lowdim
    # An exact array has no codes to hold.
    dec = ChunkDecoder.for_array(store.arrays["head/rgb"])
    assert dec.code_scale is None and not code_scales([store], ["head/rgb", "state"])
    with pytest.raises(ValueError, match="no codes"):
        dec.decode_into(0, 1, np.empty((1, 128, 128, 3), np.uint8), codes=True)


def test_given_normalizers_replace_the_stores_and_clip_the_action_targets(
    stores: dict, raw_a: dict
) -> None:
    """Fine-tuning normalizes new data with the checkpoint's statistics: a store's own are
    replaced, its actions beyond their range clipped to [-1, 1] (the sampler's range), and
    statistics of another embodiment are refused by name."""
    narrow = GeoHATDataset(stores["b"], split="all", horizon=H).normalizers_dict()
    own = GeoHATDataset(stores["a"], split="all", horizon=H)
    ds = GeoHATDataset(stores["a"], split="all", horizon=H, normalizers=narrow)
    assert ds.normalizers_dict() == narrow != own.normalizers_dict()
    want = np.clip(ds.action_normalizer.normalize(raw_a["action"]), -1.0, 1.0)
    assert np.abs(ds.action_normalizer.normalize(raw_a["action"])).max() > 1.0  # b is narrower
    b = ds.get_batch(np.arange(len(ds)))
    first = ~b["is_pad"][:, 0].numpy()
    rows = raw_a["starts"][b["episode"].numpy()] + b["step"].numpy()
    np.testing.assert_allclose(b["action_arm"][first, 0].numpy(),
                               want[rows[first]][:, ds.arm_dims], atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(
        b["state"].numpy(), ds.state_normalizer.normalize(raw_a["state"][rows]), atol=1e-6
    )
    assert np.abs(own.get_batch(np.arange(len(own)))["action_arm"].numpy()).max() <= 1.0 + 1e-6
    tiny = GeoHATDataset(stores["tiny"], split="all", horizon=H).normalizers_dict()
    with pytest.raises(ValueError, match="normalizers: the given state dims"):
        GeoHATDataset(stores["a"], split="all", horizon=H, normalizers=tiny)


def test_padding_semantics_in_raw_space(
    ds_all: GeoHATDataset, raw_a: dict, emb: Embodiment
) -> None:
    idx = np.arange(len(ds_all))
    b = ds_all.get_batch(idx)
    pad = b["is_pad"].numpy()
    assert pad.any() and (~pad).any()
    act = ds_all.unnormalize_action(b["action_arm"], b["action_base"]).numpy()
    for i in np.flatnonzero(pad.any(axis=1)):
        win = _window(raw_a, int(b["episode"][i]), int(b["step"][i]))
        n = len(win)
        # absolute gripper target held at its last value, everything else "no motion"
        np.testing.assert_allclose(act[i, n:, GRIPPER], win[-1, GRIPPER], atol=2e-6)
        others = [d for d in range(13) if d != GRIPPER]
        np.testing.assert_allclose(act[i, n:][:, others], 0.0, atol=2e-6)
        np.testing.assert_allclose(act[i], emb.pad_actions(win, H), atol=2e-6)


# -------------------------------------------------------------------------- normalization
def test_normalizer_maps_min_max_and_round_trips(ds_all: GeoHATDataset, stores: dict) -> None:
    stats = open_store(stores["a"]).stats()
    norm = ds_all.action_normalizer
    lo, hi = np.asarray(stats["action"]["min"]), np.asarray(stats["action"]["max"])
    moving = ~norm.constant
    np.testing.assert_allclose(norm.normalize(lo)[moving], -1.0, atol=1e-6)
    np.testing.assert_allclose(norm.normalize(hi)[moving], 1.0, atol=1e-6)
    sn = ds_all.state_normalizer
    np.testing.assert_allclose(sn.normalize(np.asarray(stats["state"]["min"])), -1.0, atol=1e-6)
    np.testing.assert_allclose(sn.normalize(np.asarray(stats["state"]["max"])), 1.0, atol=1e-6)

    b = ds_all.get_batch(np.arange(len(ds_all)))
    real = ~b["is_pad"].numpy()
    assert np.abs(b["action_arm"].numpy()[real]).max() <= 1.0 + 1e-6
    assert np.abs(b["state"].numpy()).max() <= 1.0 + 1e-6

    x = np.random.default_rng(0).uniform(lo, hi, size=(50, 13)).astype(np.float32)
    x[:, list(HEAD)] = 0.0
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(x)), x, atol=1e-6)
    xt = torch.from_numpy(x)
    np.testing.assert_allclose(norm.normalize(xt).numpy(), norm.normalize(x), atol=1e-7)
    np.testing.assert_allclose(norm.unnormalize(norm.normalize(xt)).numpy(), x, atol=1e-6)

    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(again.normalize(x), norm.normalize(x))
    assert again.names == ds_all.embodiment.action_names
    ckpt = json.loads(json.dumps(ds_all.normalizers_dict()))
    assert ckpt["arm_dims"] == list(range(11)) and ckpt["base_dims"] == [11, 12]


def test_constant_dims_map_to_zero_and_back() -> None:
    n = Normalizer([0.0, 0.25, -1.0], [2.0, 0.25, -1.0 + 1e-8])
    x = np.array([[1.0, 0.25, -1.0], [2.0, 7.0, 3.0]], dtype=np.float32)
    y = n.normalize(x)
    assert np.all(np.isfinite(y))
    np.testing.assert_array_equal(y[:, 1:], 0.0)
    np.testing.assert_allclose(y[:, 0], [0.0, 1.0])
    back = n.unnormalize(np.array([[0.0, 0.9, -0.3]], dtype=np.float32))
    np.testing.assert_allclose(back[0], [1.0, 0.25, -1.0 + 5e-9], atol=1e-7)
    assert n.constant.tolist() == [False, True, True]
    t = n.normalize(torch.tensor([[1.0, 5.0, 5.0]]))
    assert torch.equal(t, torch.tensor([[0.0, 0.0, 0.0]]))


def test_constant_dims_in_dataset(ds_all: GeoHATDataset) -> None:
    assert ds_all.action_normalizer.constant[list(HEAD)].all()
    assert ds_all.action_normalizer.constant.sum() == len(HEAD)
    b = ds_all.get_batch(np.arange(len(ds_all)))
    np.testing.assert_array_equal(b["action_arm"][..., list(HEAD)].numpy(), 0.0)


# ---------------------------------------------------------------------------------- split
def test_split_by_episode(stores: dict) -> None:
    tr = GeoHATDataset(stores["a"], split="train", val_fraction=0.3, split_seed=3)
    va = GeoHATDataset(stores["a"], split="val", val_fraction=0.3, split_seed=3)
    tr_eps, va_eps = set(tr.episode_ids.tolist()), set(va.episode_ids.tolist())
    assert va_eps and not tr_eps & va_eps and tr_eps | va_eps == set(range(len(LENGTHS_A)))
    assert len(va_eps) == round(0.3 * len(LENGTHS_A))
    # every window of an episode is on that episode's side: none is split across
    assert set(tr.get_batch(np.arange(len(tr)))["episode"].tolist()) == tr_eps
    assert len(tr) == sum(LENGTHS_A[e] for e in tr_eps) and len(va) == sum(
        LENGTHS_A[e] for e in va_eps
    )
    again = GeoHATDataset(stores["a"], split="val", val_fraction=0.3, split_seed=3)
    assert again.episode_ids.tolist() == va.episode_ids.tolist()
    others = {
        tuple(
            GeoHATDataset(
                stores["a"], split="val", val_fraction=0.3, split_seed=s
            ).episode_ids.tolist()
        )
        for s in range(6)
    }
    assert len(others) > 1  # the seed matters
    # tiny fraction still yields one val episode; 0 yields none
    assert GeoHATDataset(stores["b"], split="val", val_fraction=0.01).num_episodes == 1
    assert len(GeoHATDataset(stores["b"], split="val", val_fraction=0.0)) == 0


# ------------------------------------------------------------------------------ crops etc.
def _find_offset(crop: np.ndarray, full: np.ndarray) -> tuple[int, int]:
    hits = [
        (i, j)
        for i in range(3)
        for j in range(3)
        if np.array_equal(full[i : i + 126, j : j + 126], crop)
    ]
    assert len(hits) == 1
    return hits[0]


def test_random_crop_train_centre_val(stores: dict, raw_a: dict) -> None:
    tr = GeoHATDataset(stores["a"], split="train", val_fraction=0.2)
    assert tr.random_crop
    idx = np.arange(len(tr))
    b = tr.get_batch(idx)
    offsets = []
    for i in idx:
        g = raw_a["starts"][int(b["episode"][i])] + int(b["step"][i])
        off = _find_offset(b["pointmap"]["head"][i].numpy(), raw_a["head/pointmap"][g])
        top, left = off
        np.testing.assert_array_equal(
            b["pointmap_valid"]["head"][i].numpy(),
            raw_a["head/pointmap_valid"][g, top : top + 126, left : left + 126],
        )
        np.testing.assert_array_equal(
            b["rgb"]["head"][i].numpy(),
            raw_a["head/rgb"][g, top : top + 126, left : left + 126].transpose(2, 0, 1),
        )
        offsets.append(off)
    assert len(set(offsets)) >= 5  # 9 placements, dozens of samples
    # another epoch draws other offsets for the same samples
    b2 = tr.get_batch(idx, epoch=1)
    assert not torch.equal(b["pointmap"]["head"], b2["pointmap"]["head"])
    assert torch.equal(b["action_arm"], b2["action_arm"])
    va = GeoHATDataset(stores["a"], split="val", val_fraction=0.2)
    assert not va.random_crop
    bv = va.get_batch(np.arange(len(va)))
    for i in range(len(va)):
        g = raw_a["starts"][int(bv["episode"][i])] + int(bv["step"][i])
        assert _find_offset(bv["pointmap"]["head"][i].numpy(), raw_a["head/pointmap"][g]) == (1, 1)


def test_rgb_float(stores: dict, ds_all: GeoHATDataset) -> None:
    f = GeoHATDataset(stores["a"], split="all", rgb_dtype="float32")
    idx = np.arange(0, len(f), 7)
    x, u = f.get_batch(idx)["rgb"]["wrist"], ds_all.get_batch(idx)["rgb"]["wrist"]
    assert x.dtype == torch.float32 and float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    assert torch.equal(x, torch.div(u, 255.0))  # bit for bit, as before it was vectorized


def test_depth_perturbations(stores: dict, ds_all: GeoHATDataset) -> None:
    idx = np.arange(0, len(ds_all), 5)
    clean = ds_all.get_batch(idx)
    p = GeoHATDataset(
        stores["a"], split="all", depth_noise_sigma_mm=100.0, depth_dropout_fraction=0.2
    )
    b = p.get_batch(idx)
    for cam in CAMERAS:
        pm, v = b["pointmap"][cam].numpy(), b["pointmap_valid"][cam].numpy()
        pm0, v0 = clean["pointmap"][cam].numpy(), clean["pointmap_valid"][cam].numpy()
        assert not np.array_equal(pm, pm0)
        np.testing.assert_array_equal(np.all(pm == 0, axis=-1), ~v)  # invalid <=> zero
        assert not np.any(v & ~v0)  # nothing becomes valid
        assert v.sum() < 0.85 * v0.sum()  # ~20 % of all pixels dropped
        # noise moves points along their rays: x/z unchanged where still valid
        both = v & v0
        np.testing.assert_allclose(
            pm[..., 0][both] / pm[..., 2][both],
            pm0[..., 0][both] / pm0[..., 2][both],
            rtol=1e-4,
            atol=1e-6,
        )
    # same sample, same corruption, in a batch or alone
    _assert_trees_equal(_squeeze(p.get_batch(idx[3:4])), p[int(idx[3])])
    # off by default
    assert ds_all.depth_noise_sigma_mm == 0 and ds_all.depth_dropout_fraction == 0


# --------------------------------------------------------------------------------- pooling
def test_pooled_stores(stores: dict) -> None:
    ds = GeoHATDataset([stores["a"], stores["b"]], split="all")
    n_a = len(LENGTHS_A)
    assert ds.num_episodes == n_a + len(LENGTHS_B) and len(ds) == sum(LENGTHS_A) + sum(LENGTHS_B)
    b = ds.get_batch(np.arange(len(ds)))
    assert set(b["episode"].tolist()) == set(range(n_a + len(LENGTHS_B)))
    sa, sb = open_store(stores["a"]).stats(), open_store(stores["b"]).stats()
    np.testing.assert_allclose(
        ds.action_normalizer.min, np.minimum(sa["action"]["min"], sb["action"]["min"])
    )
    np.testing.assert_allclose(
        ds.state_normalizer.max, np.maximum(sa["state"]["max"], sb["state"]["max"])
    )
    pooled = pooled_stats([stores["a"], stores["b"]])
    np.testing.assert_allclose(pooled["action"]["max"], ds.action_normalizer.max)
    # a window of store b's second episode is store b's data
    path, local = ds.episode_source(n_a + 1)
    assert path == stores["b"].resolve() and local == 1
    sb_store = open_store(stores["b"])
    i = int(np.flatnonzero((b["episode"] == n_a + 1).numpy() & (b["step"] == 2).numpy())[0])
    g = sb_store.episode_starts[1] + 2
    act = ds.unnormalize_action(b["action_arm"][i], b["action_base"][i]).numpy()
    np.testing.assert_allclose(act, sb_store.read("action")[g : g + H], atol=2e-6)
    np.testing.assert_array_equal(
        b["pointmap"]["wrist"][i].numpy(),
        sb_store.read("wrist/pointmap", g, g + 1)[0, 1:127, 1:127],
    )
    # each store is split on its own: both contribute val episodes
    va = GeoHATDataset([stores["a"], stores["b"]], split="val", val_fraction=0.2)
    assert {int(ds.episode_store[e]) for e in va.episode_ids} == {0, 1}


def test_refuses_to_pool_other_embodiments(stores: dict) -> None:
    with pytest.raises(ValueError, match="embodiments differ") as err:
        GeoHATDataset([stores["a"], stores["tiny"]])
    assert str(stores["a"].resolve()) in str(err.value) and str(stores["tiny"].resolve()) in str(
        err.value
    )
    with pytest.raises(ValueError, match="embodiments differ"):
        pooled_stats([stores["b"], stores["tiny"]])


def test_other_embodiment_alone(stores: dict) -> None:
    ds = GeoHATDataset(stores["tiny"], split="all", horizon=4)
    b = ds.get_batch(np.arange(len(ds)))
    assert b["action_arm"].shape == (5, 4, 7) and b["action_base"].shape == (5, 4, 2)
    assert ds.unnormalize_action(b["action_arm"], b["action_base"]).shape == (5, 4, 9)


def test_aux_state_serves_an_extra_as_a_target_and_leaves_it_out_of_the_state(
    tmp_path: Path, emb: Embodiment
) -> None:
    """aux_state moves privileged-extra columns from "state" to "aux_target" (normalized as
    before): the whole extra leaves the state, and its names, the normalizers and the batch
    layout follow; state terms and unknown names are refused by name."""
    pose = [f"obj_pose_wrt_base_{i}" for i in range(7)]
    recorded = emb.with_state_names([*emb.state_names, *pose])
    path = _write(tmp_path / "pose.zarr", recorded, (20, 9), 0)
    full = GeoHATDataset(path, split="all", horizon=H)
    ds = GeoHATDataset(path, split="all", horizon=H, aux_state=pose[:3])
    assert full.embodiment.state_names == recorded.state_names
    assert ds.embodiment.state_names == emb.state_names and ds.aux_dim == 3
    assert ds.normalizers_dict()["aux"]["names"] == pose[:3]
    idx = np.arange(len(ds))
    fb, b = full.get_batch(idx), ds.get_batch(idx)
    assert "aux_target" not in fb and full.aux_dim == 0
    assert torch.equal(b["state"], fb["state"][:, : emb.state_dim])
    assert torch.equal(b["aux_target"], fb["state"][:, emb.state_dim : emb.state_dim + 3])
    assert ds.batch_layout(4)["aux_target"] == ((4, 3), torch.float32)
    loader = make_loader(ds, 8, shuffle=False, num_workers=1)
    try:
        first = next(iter(loader))
    finally:
        loader.close()
    assert torch.equal(first["aux_target"], b["aux_target"][:8])

    assert GeoHATDataset(path, split="all", horizon=H, aux_state=["obj_pose_wrt_base"]).aux_dim == 7
    with pytest.raises(ValueError, match="'qpos.*state term"):
        GeoHATDataset(path, split="all", aux_state=[emb.state_names[0]])
    with pytest.raises(ValueError, match="'nope' is neither"):
        GeoHATDataset(path, split="all", aux_state=["nope"])


# ------------------------------------------------------------------------- batched access
def _squeeze(tree: dict) -> dict:
    return {k: _squeeze(v) if isinstance(v, dict) else v[0] for k, v in tree.items()}


def _stack(items: list[dict]) -> dict:
    return {
        k: _stack([it[k] for it in items])
        if isinstance(items[0][k], dict)
        else torch.stack([it[k] for it in items])
        for k in items[0]
    }


def test_get_batch_equals_stacked_getitem(stores: dict) -> None:
    tr = GeoHATDataset([stores["a"], stores["b"]], split="train", val_fraction=0.2)
    tr.set_epoch(4)
    idx = np.random.default_rng(1).choice(len(tr), size=12, replace=False)
    _assert_trees_equal(tr.get_batch(idx), _stack([tr[int(i)] for i in idx]))
    _assert_trees_equal(_squeeze(tr.get_batch([int(idx[0])])), tr[int(idx[0])])


def _collect(loader) -> list[dict]:
    return [b for b in loader]


def test_dataloader_workers(stores: dict) -> None:
    tr = GeoHATDataset(stores["a"], split="train", val_fraction=0.2)
    ref = _collect(make_loader(tr, 8, shuffle=True, num_workers=0, seed=5))
    # every batch kept: the first held_batches are slot views, the rest copies
    got = _collect(make_loader(tr, 8, shuffle=True, num_workers=2, seed=5))
    assert len(ref) == len(got) == -(-len(tr) // 8) > 4
    for a, b in zip(ref, got, strict=True):
        _assert_trees_equal(a, b)
    seen = sorted(
        zip(
            torch.cat([b["episode"] for b in got]).tolist(),
            torch.cat([b["step"] for b in got]).tolist(),
            strict=True,
        )
    )
    assert len(seen) == len(tr) == len(set(seen))
    # the sampler advances the epoch: a second pass is another order and other crops
    loader = make_loader(tr, 8, shuffle=True, num_workers=0, seed=5)
    e0, e1 = next(iter(loader)), next(iter(loader))
    assert not torch.equal(e0["step"], e1["step"])
    # plain per-sample DataLoader with default collate, forked workers
    plain = DataLoader(tr, batch_size=8, shuffle=False, num_workers=2)
    first = next(iter(plain))
    _assert_trees_equal(first, tr.get_batch(np.arange(8)))


def test_get_batch_into_preallocated_out(stores: dict) -> None:
    for rgb_dtype in ("uint8", "float32"):
        tr = GeoHATDataset(
            stores["a"],
            split="train",
            val_fraction=0.2,
            rgb_dtype=rgb_dtype,
            depth_noise_sigma_mm=20.0,
            depth_dropout_fraction=0.1,
        )
        layout = tr.batch_layout(16)
        out = {
            k: (
                {c: torch.full(v[0], 7, dtype=v[1]) for c, v in d.items()}
                if isinstance(d, dict)
                else torch.full(d[0], 7, dtype=d[1])
            )
            for k, d in layout.items()
        }
        idx = np.array([3, 0, len(tr) - 1, 5, 9])
        got = tr.get_batch(idx, epoch=2, out=out)
        _assert_trees_equal(got, tr.get_batch(idx, epoch=2))
        assert got["pointmap"]["head"].data_ptr() == out["pointmap"]["head"].data_ptr()
        assert torch.all(out["step"][len(idx) :] == 7)  # rows past the batch untouched
        with pytest.raises(ValueError, match="out"):
            tr.get_batch(np.arange(17), out=out)


@pytest.mark.parametrize(("workers", "main_builds"), [(1, None), (1, True), (3, False)])
def test_loader_workers_equal_in_process(
    stores: dict, workers: int, main_builds: bool | None
) -> None:
    """Any worker count, with or without batches built by the main process while it waits,
    persistent workers over several passes, a partial last batch: the batches of the
    in-process loader, pass for pass."""
    ds = GeoHATDataset([stores["a"], stores["b"]], split="train", val_fraction=0.2)
    ref = make_loader(ds, 10, shuffle=True, num_workers=0, seed=2)
    loader = make_loader(
        ds,
        10,
        shuffle=True,
        num_workers=workers,
        seed=2,
        persistent_workers=True,
        prefetch_factor=1,
        main_builds=main_builds,
    )
    assert len(loader) == len(ref) == -(-len(ds) // 10) and len(ds) % 10
    for _ in range(2):
        want = [ref_b for ref_b in ref]
        got = [b for b in loader]
        assert len(got) == len(want)
        for a, b in zip(want, got, strict=True):
            _assert_trees_equal(a, b)
    pids = [p.pid for p in loader._pool.procs]
    assert len(pids) == workers and all(p.is_alive() for p in loader._pool.procs)
    loader.close()
    assert loader._pool is None


@pytest.mark.parametrize("workers", [0, 2])
def test_loader_slots_are_reused_only_when_released(stores: dict, workers: int) -> None:
    ds = GeoHATDataset(stores["a"], split="all")
    ref = [ds.get_batch(idx, epoch=e) for e, idx in IndexBatchSampler(len(ds), 4, seed=1)]
    loader = make_loader(ds, 4, shuffle=True, num_workers=workers, seed=1)
    it = iter(loader)
    first = next(it)
    kept_view = first["pointmap"]["wrist"][1:3]  # a view outlives its batch dict
    kept_np = first["rgb"]["head"].numpy()
    ring = loader._ring or loader._local_ring
    del first
    assert ring.leased == 1
    for i, b in enumerate(it, start=1):
        _assert_trees_equal(b, ref[i])
        assert ring.leased <= loader.held_batches
    del b
    assert torch.equal(kept_view, ref[0]["pointmap"]["wrist"][1:3])
    assert np.array_equal(kept_np, ref[0]["rgb"]["head"].numpy())
    assert ring.leased == 1
    del kept_view
    assert ring.leased == 1  # kept_np still views the slot
    del kept_np
    assert ring.leased == 0 and ring.free == ring.num_slots


def test_loader_workers_end_on_sigterm_whatever_the_parent_handles(stores: dict) -> None:
    # Lightning's SIGTERM handler only records the signal; a forked worker that kept it survived
    # multiprocessing's terminate() at exit, and the parent waited on it for ever.
    ds = GeoHATDataset(stores["a"], split="all")
    old = signal.signal(signal.SIGTERM, lambda *_: None)
    try:
        loader = make_loader(ds, 8, shuffle=False, num_workers=1, persistent_workers=True)
        next(iter(loader))
    finally:
        signal.signal(signal.SIGTERM, old)
    worker = loader._pool.procs[0]
    worker.terminate()
    worker.join(timeout=10.0)
    assert worker.exitcode == -signal.SIGTERM
    loader.close()


def test_loader_abandoned_pass_and_worker_errors(stores: dict, monkeypatch) -> None:
    ds = GeoHATDataset(stores["a"], split="all")
    ref = [b for b in make_loader(ds, 8, shuffle=False, num_workers=0)]
    loader = make_loader(ds, 8, shuffle=False, num_workers=2, persistent_workers=True)
    it = iter(loader)
    next(it)
    again = [b for b in loader]  # a new pass ends the first one, its slots come back
    with pytest.raises(StopIteration):
        next(it)
    for a, b in zip(ref, again, strict=True):
        _assert_trees_equal(a, b)
    del again
    assert loader._ring.free == loader._ring.num_slots
    loader.close()

    main, real = os.getpid(), GeoHATDataset.get_batch

    def broken_in_workers(self, indices, epoch=None, *, out=None):
        if os.getpid() != main:
            raise ValueError("boom in get_batch")
        return real(self, indices, epoch, out=out)

    monkeypatch.setattr(GeoHATDataset, "get_batch", broken_in_workers)  # forked workers too
    with pytest.raises(RuntimeError, match="(?s)worker failed.*boom in get_batch"):
        list(make_loader(ds, 8, shuffle=False, num_workers=1))

    def broken(self, indices, epoch=None, *, out=None):
        raise ValueError("boom everywhere")

    monkeypatch.setattr(GeoHATDataset, "get_batch", broken)
    loader = make_loader(ds, 8, shuffle=False, num_workers=1)
    with pytest.raises((RuntimeError, ValueError), match="boom everywhere"):
        next(iter(loader))
    loader.close()


def test_mmap_cache_created_once_and_reused(
    stores: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    ram = GeoHATDataset([stores["a"], stores["b"]], split="train", val_fraction=0.2)
    first = GeoHATDataset(
        [stores["a"], stores["b"]], split="train", val_fraction=0.2, cache="mmap", cache_dir=cache
    )
    files = sorted(cache.rglob("*.npy"))
    assert len(files) == 2 * (2 * 3 + 2)  # 2 stores x (2 cameras x 3 arrays + state + action)
    assert not list(cache.rglob("*.tmp-*"))
    mtimes = {f: f.stat().st_mtime_ns for f in files}

    def no_zarr(*args: object, **kwargs: object) -> None:
        raise AssertionError("zarr data read although the cache exists")

    monkeypatch.setattr(DatasetStore, "read", no_zarr)
    second = GeoHATDataset(
        [stores["a"], stores["b"]], split="val", val_fraction=0.2, cache="mmap", cache_dir=cache
    )
    again = GeoHATDataset(
        [stores["a"], stores["b"]], split="train", val_fraction=0.2, cache="mmap", cache_dir=cache
    )
    assert {f: f.stat().st_mtime_ns for f in sorted(cache.rglob("*.npy"))} == mtimes
    assert len(second) + len(again) == sum(LENGTHS_A) + sum(LENGTHS_B)
    idx = np.arange(len(ram))
    _assert_trees_equal(again.get_batch(idx), ram.get_batch(idx))
    _assert_trees_equal(first.get_batch(idx), ram.get_batch(idx))
    # workers get file names, not the data
    assert len(pickle.dumps(again)) < 200_000 < len(pickle.dumps(ram))
    _assert_trees_equal(
        pickle.loads(pickle.dumps(again)).get_batch(idx[:5]), ram.get_batch(idx[:5])
    )


def test_mmap_cache_key_follows_commits(tmp_path: Path, emb: Embodiment) -> None:
    path = _write(tmp_path / "grow.zarr", emb, (4, 5), 30)
    cache = tmp_path / "cache"
    GeoHATDataset(path, split="all", cache="mmap", cache_dir=cache, cameras=["head"])
    assert len([d for d in cache.iterdir() if d.is_dir()]) == 1
    with EpisodeWriter(path) as w:
        w.append(synthetic_episode(emb, 3, seed=99))
    ds = GeoHATDataset(path, split="all", cache="mmap", cache_dir=cache, cameras=["head"])
    assert len(ds) == 12 and len([d for d in cache.iterdir() if d.is_dir()]) == 2
    assert ds.cameras == ["head"] and set(ds.get_batch([0])["rgb"]) == {"head"}


def test_mmap_cache_refuses_a_disk_without_room(
    tmp_path: Path, emb: Embodiment, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A cache that would not fit says so before writing (a full disk cannot be made safely
    here, so the free space is what shutil reports, patched); nothing partial is left."""
    from geohat_data.store import cache as store_cache

    path = _write(tmp_path / "small.zarr", emb, (4, 5), 30)
    cache = tmp_path / "cache"
    real = shutil.disk_usage
    monkeypatch.setattr(store_cache.shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    with pytest.raises(store_cache.CacheSpaceError, match=r"needs .* GB and 0.00 GB are free"):
        GeoHATDataset(path, split="all", cache="mmap", cache_dir=cache, cameras=["head"])
    assert not [f for f in cache.rglob("*") if f.is_file()]
    monkeypatch.undo()
    ds = GeoHATDataset(path, split="all", cache="mmap", cache_dir=cache, cameras=["head"])
    assert len(ds) > 0


def test_mmap_cache_invalidated_by_a_rewritten_store(tmp_path: Path, emb: Embodiment) -> None:
    """The same path and episode lengths, other content: the second start must not be served
    the first store's cache, and an unchanged store's second start reads no chunk."""
    path = _write(tmp_path / "same.zarr", emb, (6, 7), 40)
    cache = tmp_path / "cache"
    kw = {"split": "all", "cache_dir": cache, "cameras": ["head"], "random_crop": False}
    GeoHATDataset(path, cache="mmap", **kw)
    idx = np.arange(13)
    shutil.rmtree(path)
    _write(path, emb, (6, 7), 70)  # rewritten in place: same lengths, other frames
    ram = GeoHATDataset(path, cache="ram", **kw).get_batch(idx)
    second = GeoHATDataset(path, cache="mmap", **kw)
    _assert_trees_equal(second.get_batch(idx), ram)
    assert len([d for d in cache.iterdir() if d.is_dir()]) == 2


@pytest.mark.parametrize("cache", ["mmap", "ram"])
def test_spawn_workers(stores: dict, tmp_path: Path, cache: str) -> None:
    ds = GeoHATDataset(
        stores["b"], split="train", val_fraction=0.3, cache=cache, cache_dir=tmp_path / "c"
    )
    ref = _collect(make_loader(ds, 16, shuffle=True, num_workers=0))
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    got = _collect(
        make_loader(ds, 16, shuffle=True, num_workers=1, multiprocessing_context="spawn")
    )
    assert len(ref) == len(got) > 0
    for a, b in zip(ref, got, strict=True):
        _assert_trees_equal(a, b)


def test_bad_arguments(stores: dict) -> None:
    with pytest.raises(ValueError, match="split"):
        GeoHATDataset(stores["a"], split="test")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="camera"):
        GeoHATDataset(stores["a"], cameras=["left"])
    with pytest.raises(ValueError, match="crop_size"):
        GeoHATDataset(stores["a"], crop_size=130)
    ds = GeoHATDataset(stores["b"], split="all")
    with pytest.raises(IndexError):
        ds.get_batch([len(ds)])
