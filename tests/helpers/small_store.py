"""A small synthetic store (32 px cameras, a few short episodes) for export tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geohat_data.embodiment import Embodiment
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import FETCH_K, synthetic_episode

SIZE = 32
SMALL_CAMERAS = {"head": {"height": SIZE, "width": SIZE}, "wrist": {"height": SIZE, "width": SIZE}}
LENGTHS = (5, 7, 4, 6, 8)


def small_store(path: Path, lengths: tuple[int, ...] = LENGTHS, size: int = SIZE) -> Path:
    """Episodes of `lengths` steps; the middle one without a success, the others succeed at
    their last step but one; intrinsics change over the steps of episode 1."""
    emb = Embodiment.load("fetch_mshab")
    k = FETCH_K.copy()
    k[0, 2] = k[1, 2] = size / 2
    cams = {c: {"height": size, "width": size} for c in SMALL_CAMERAS}
    with EpisodeWriter(path, embodiment=emb, cameras=cams, task="t", source="sim") as w:
        for i, n in enumerate(lengths):
            ep = synthetic_episode(emb, n, seed=i, size=size, K=k)
            if i == 1:
                ks = np.repeat(k[None], n, axis=0)
                ks[:, 0, 0] += np.arange(n, dtype=np.float32)
                ep.cameras["head"].intrinsic_cv = ks
            success = None if i == len(lengths) // 2 else n - 2
            ep.meta.update(
                source="sim",
                env_id="Synthetic-v0",
                env_kwargs={"obs_mode": "rgbd", "control_mode": "pd_joint_delta_pos"},
                task="t",
                success_step=success,
            )
            w.append(ep)
    return path
