"""The robomimic export, read back with h5py (as robomimic opens it) and compared with the store."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from geohat_data.export import export_store
from geohat_data.splits import val_mask
from geohat_data.store.reader import open_store
from tests.helpers.small_store import LENGTHS, small_store


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("rm") / "s.zarr")


def _demo_index(name: bytes | str) -> int:
    name = name.decode() if isinstance(name, bytes) else name
    assert name.startswith("demo_")
    return int(name[5:])


@pytest.mark.parametrize(
    ("episodes", "cameras", "next_obs"),
    [(None, None, "virtual"), ([4, 1, 2], ["head"], "copy")],
    ids=["all-virtual", "subset-copy"],
)
def test_robomimic_export_equals_store(
    store: Path, tmp_path: Path, episodes, cameras, next_obs
) -> None:
    out = tmp_path / "rm.hdf5"
    report = export_store(
        store, "robomimic", out, episodes, cameras, progress=False, options={"next_obs": next_obs}
    )
    ds = open_store(store)
    eps = list(range(ds.num_episodes)) if episodes is None else episodes
    cams = ds.cameras if cameras is None else cameras
    scale = ds.attrs["pointmap"]["scale"]
    # robomimic opens its datasets with SWMR reads and the latest file format.
    with h5py.File(out, "r", swmr=True, libver="latest") as f:
        data = f["data"]
        demos = sorted(data.keys(), key=_demo_index)
        assert demos == [f"demo_{i}" for i in range(len(eps))]
        assert data.attrs["total"] == sum(LENGTHS[i] for i in eps)
        env = json.loads(data.attrs["env_args"])
        assert env["env_name"] == "Synthetic-v0" and env["type"] == 2
        assert env["env_kwargs"]["control_mode"] == "pd_joint_delta_pos"
        for name, index in zip(demos, eps, strict=True):
            demo, want = data[name], ds.load_episode(index)
            t = want.length
            assert demo.attrs["num_samples"] == t and demo.attrs["source_episode"] == index
            expected = {"state"} | {
                f"{c}_{k}"
                for c in cams
                for k in ("image", "depth", "pointmap", "pointmap_valid", "intrinsics")
            }
            assert set(demo["obs"]) == expected and set(demo["next_obs"]) == expected
            obs = {k: demo["obs"][k][()] for k in expected}
            nxt = {k: demo["next_obs"][k][()] for k in expected}
            np.testing.assert_array_equal(obs["state"], want.state)
            np.testing.assert_array_equal(demo["actions"][()], want.action)
            assert demo["actions"].dtype == np.float32
            for cam in cams:
                fr = want.cameras[cam]
                assert obs[f"{cam}_image"].dtype == np.uint8
                np.testing.assert_array_equal(obs[f"{cam}_image"], fr.rgb)
                metres = fr.pointmap.astype(np.float64) / scale
                np.testing.assert_allclose(obs[f"{cam}_pointmap"], metres, rtol=1e-6, atol=0)
                assert obs[f"{cam}_depth"].shape == (t, 32, 32, 1)
                np.testing.assert_array_equal(
                    obs[f"{cam}_depth"][..., 0], obs[f"{cam}_pointmap"][..., 2]
                )
                np.testing.assert_array_equal(obs[f"{cam}_pointmap_valid"], fr.pointmap_valid)
                np.testing.assert_array_equal(obs[f"{cam}_intrinsics"], fr.per_step_intrinsics())
            for key in expected:  # next_obs[t] = obs[t + 1], the last step repeated
                np.testing.assert_array_equal(nxt[key][:-1], obs[key][1:])
                np.testing.assert_array_equal(nxt[key][-1], obs[key][-1])
                virtual = next_obs == "virtual" or key.endswith("_depth")  # depth: always
                assert demo["next_obs"][key].is_virtual == virtual
            rewards, dones = demo["rewards"][()], demo["dones"][()]
            success = want.meta["success_step"]
            expected_rewards = np.zeros(t)
            if success is not None:
                expected_rewards[success] = 1
            np.testing.assert_array_equal(rewards, expected_rewards)
            np.testing.assert_array_equal(dones, np.eye(t, dtype=np.int64)[-1])
            assert json.loads(demo.attrs["geohat_meta"])["index"] == index
        is_val = val_mask(ds.num_episodes)[eps]
        valid = [_demo_index(n) for n in f["mask/valid"][()]]
        train = [_demo_index(n) for n in f["mask/train"][()]]
        assert valid == np.flatnonzero(is_val).tolist()
        assert train == np.flatnonzero(~is_val).tolist()
        meta = json.loads(f.attrs["geohat_export"])
        assert meta["state_names"] == ds.embodiment.state_names
        assert json.loads(data.attrs["geohat_action_names"]) == ds.embodiment.action_names
    assert report.steps == sum(LENGTHS[i] for i in eps)
    assert report.keys["data/demo_*/obs/state"].shape == [report.steps, ds.embodiment.state_dim]
    next_bytes = report.keys["data/demo_*/next_obs/state"].bytes
    assert (next_bytes == 0) == (next_obs == "virtual")
    assert any(w == "intrinsics" for w, _ in report.left_out)


def test_robomimic_split_follows_val_fraction(store: Path, tmp_path: Path) -> None:
    out = tmp_path / "rm.hdf5"
    export_store(store, "robomimic", out, progress=False, val_fraction=0.4, split_seed=3)
    with h5py.File(out, "r") as f:
        valid = sorted(_demo_index(n) for n in f["mask/valid"][()])
    assert valid == np.flatnonzero(val_mask(len(LENGTHS), 0.4, 3)).tolist() and len(valid) == 2
