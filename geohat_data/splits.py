"""The train/val split of a dataset's episodes, one definition for everything that needs it
(GeoHATDataset, the exports), kept free of torch.

Episodes are ranked by a hash of (split_seed, store, episode) rather than by a permutation of
range(n), so appending episodes to a store leaves the earlier assignments mostly as they were
instead of reshuffling the whole split.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from geohat_data.hashing import stable_hash

# DatasetConfig's defaults.
VAL_FRACTION = 0.1
SPLIT_SEED = 0


def split_masks(lengths: Sequence[int], val_fraction: float, split_seed: int) -> list[np.ndarray]:
    """Per store (`lengths`: each store's episode count), a bool mask over its episodes:
    True = validation. At least one val episode when val_fraction > 0 and there are >= 2."""
    masks, scores = [], []
    for s, n in enumerate(lengths):
        score = stable_hash(split_seed, s, np.arange(n))
        mask = np.zeros(n, dtype=bool)
        if val_fraction > 0 and n >= 2:
            n_val = min(n - 1, max(1, round(n * val_fraction)))
            mask[np.argsort(score, kind="stable")[:n_val]] = True
        masks.append(mask)
        scores.append(score)
    if val_fraction > 0 and sum(lengths) >= 2 and not any(m.any() for m in masks):
        # Only single-episode stores: still honour "at least one val episode" with the
        # lowest-scoring one overall.
        s = int(np.argmin([sc[0] if len(sc) else np.iinfo(np.uint64).max for sc in scores]))
        masks[s][0] = True
    return masks


def val_mask(
    num_episodes: int, val_fraction: float = VAL_FRACTION, split_seed: int = SPLIT_SEED
) -> np.ndarray:
    """The val mask of one store's episodes, as GeoHATDataset over that store alone splits it."""
    return split_masks([num_episodes], val_fraction, split_seed)[0]
