"""Fingerprints of what the pipeline writes and serves, to check that a refactor changes nothing.

`make_outputs(root)` runs, on fixed inputs, every producer of data: `collect` (a built-in task,
fixed seeds, the scripted expert, real rendering), bag conversion (a recording written by
tests/helpers/bags.py), the ManiSkill h5 conversion (a RecordEpisode file written on the spot),
and GeoHATDataset batches of the collected store. `fingerprint(outputs)` reduces them to
per-array sha256 digests, shapes and dtypes plus the metadata that is not machine-specific.
tests/fixtures/reference_outputs.json holds the fingerprint made before the issue-10 redesign;
tests/test_reference_outputs.py compares against it. Regenerate (only when a change of the data
is intended, and say so in the commit) with `python -m tests.helpers.reference`.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "reference_outputs.json"
# Metadata that names this machine, this run or this version, not the data.
VOLATILE_META = {"created", "geohat_version", "source_file", "source_path", "checkpoint", "path"}


def _digest(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {
        "shape": list(a.shape),
        "dtype": str(a.dtype),
        "sha256": hashlib.sha256(a.tobytes()).hexdigest()[:24],
    }


def _clean(x: Any, root: str) -> Any:
    """`x` without volatile keys and with the output folder's path replaced by <root>."""
    if isinstance(x, dict):
        return {k: _clean(v, root) for k, v in x.items() if k not in VOLATILE_META}
    if isinstance(x, list):
        return [_clean(v, root) for v in x]
    if isinstance(x, str):
        return x.replace(root, "<root>")
    if isinstance(x, float):
        return round(x, 9)
    return x


def store_fingerprint(path: Path, root: Path) -> dict[str, Any]:
    """Every array of a store (digest), its per-episode metadata and its root attributes."""
    import zarr

    group = zarr.open_group(str(path), mode="r")
    arrays: dict[str, Any] = {}

    def walk(g: Any, prefix: str) -> None:
        for name, member in sorted(g.members()):
            if isinstance(member, zarr.Array):
                if prefix + name == "meta/episodes":
                    continue
                arrays[prefix + name] = _digest(member[...])
            else:
                walk(member, f"{prefix}{name}/")

    walk(group, "")
    metas = [json.loads(str(s)) for s in group["meta/episodes"][...]]
    attrs = {k: v for k, v in group.attrs.asdict().items() if k not in ("created", "collection")}
    collection = group.attrs.get("collection")
    if collection:
        attrs["collection"] = {
            k: collection[k] for k in ("attempts", "failures", "failed_seeds") if k in collection
        }
    return {"arrays": arrays, "episodes": _clean(metas, str(root)), "attrs": _clean(attrs, str(root))}


def batch_fingerprint(store: Path) -> dict[str, Any]:
    """Two GeoHATDataset batches of fixed indices (epoch 0 and 3: crops and corruptions)."""
    import torch

    from geohat_data import GeoHATDataset

    ds = GeoHATDataset(
        store,
        split="all",
        random_crop=True,
        depth_noise_sigma_mm=50.0,
        depth_dropout_fraction=0.1,
        cache="ram",
        progress=False,
    )
    out: dict[str, Any] = {"len": len(ds)}
    for epoch in (0, 3):
        ds.set_epoch(epoch)
        batch = ds.get_batch(np.arange(0, len(ds), 3))
        for key, value in sorted(_flat(batch).items()):
            if isinstance(value, torch.Tensor):
                out[f"epoch{epoch}/{key}"] = _digest(value.numpy())
    return out


def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}{k}/"))
        return out
    return {prefix.rstrip("/"): tree}


def make_outputs(root: Path) -> dict[str, Path]:
    """Run every data producer on fixed inputs under `root`; returns the stores written."""
    from geohat_data.sim.collector import collect, rollout_spec_for_task
    from geohat_data.sim.tasks import get_task
    from geohat_data.sources.bags import convert_bags
    from geohat_data.sources.maniskill_h5 import convert_h5
    from geohat_data.sources.record_demo import record_demo_episodes
    from tests.helpers.bags import BagSpec, write_bag

    root.mkdir(parents=True, exist_ok=True)
    stores: dict[str, Path] = {}
    # collect: the scripted pick expert on seed 0, cut at its first success; and a place task
    # kept whole for 10 steps (privileged extras, no truncation).
    stores["collect_pick"] = root / "collect_pick.zarr"
    collect(
        rollout_spec_for_task(get_task("builtin_pick_cube")),
        stores["collect_pick"],
        episodes=1,
        workers=0,
        progress=False,
    )
    place = get_task("builtin_place_cube").replace(
        truncate_at_success=False, max_steps=10, episode_filter={"type": "none"}
    )
    stores["collect_place"] = root / "collect_place.zarr"
    collect(
        rollout_spec_for_task(place),
        stores["collect_place"],
        episodes=2,
        workers=0,
        seed_start=5,
        progress=False,
    )
    # bags: one ROS1 recording and one MCAP recording of the synthetic teleoperation rig.
    bags = root / "bags"
    bags.mkdir(exist_ok=True)
    write_bag(bags / "a.bag", BagSpec(fmt="ros1", duration_s=2.0, seed=1))
    write_bag(bags / "b_mcap", BagSpec(fmt="mcap", duration_s=1.5, seed=2))
    stores["bags"] = root / "bags.zarr"
    convert_bags(bags, stores["bags"], workers=1, progress=False)
    # h5: a ManiSkill RecordEpisode file (Fetch in PickCube-v1, random-walk actions).
    h5 = record_demo_episodes(root / "h5", num_episodes=2, max_steps=12, steps_per_episode=(12, 7))
    stores["h5"] = root / "h5.zarr"
    convert_h5(h5, stores["h5"], progress=False)
    return stores


def fingerprint(root: Path) -> dict[str, Any]:
    """The fingerprint of `make_outputs(root)`."""
    stores = make_outputs(root)
    out = {name: store_fingerprint(path, root) for name, path in stores.items()}
    out["batches"] = batch_fingerprint(stores["collect_pick"])
    return out


def compare(got: Any, want: Any, path: str = "") -> list[str]:
    """Human-readable differences between two fingerprints."""
    if isinstance(want, dict) and isinstance(got, dict):
        diffs = []
        for key in sorted(set(want) | set(got)):
            if key not in got:
                diffs.append(f"{path}/{key}: missing now")
            elif key not in want:
                diffs.append(f"{path}/{key}: new")
            else:
                diffs += compare(got[key], want[key], f"{path}/{key}")
        return diffs
    return [] if got == want else [f"{path}: {want!r} -> {got!r}"]


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        fp = fingerprint(Path(tmp))
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    FIXTURE.write_text(json.dumps(fp, indent=1, sort_keys=True) + "\n")
    print(f"wrote {FIXTURE}", file=sys.stderr)
