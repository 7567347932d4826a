"""Crop geometry, shared by training and inference: where a crop of a frame sits (centred,
uniformly random, or drawn per training sample from a hash of (seed, epoch, sample, camera)) and
cutting it. GeoHATDataset and the policy-input converter both place and cut their crops here,
so a frame is cropped the same way in training and at inference (the policy's 126 px crop of
the 128 px sim images, `CROP_SIZE`, is 9 x 9 DINOv2 patches of 14 px).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from geohat_data.hashing import stable_hash

CROP_SIZE = 126
"""Policy input side in pixels: 9 x 9 patches of 14 px."""


def size_pair(x: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(x, (int, np.integer)):
        return int(x), int(x)
    a, b = x
    return int(a), int(b)


def center_crop_offsets(size: int | Sequence[int], crop: int | Sequence[int]) -> tuple[int, int]:
    """(top, left) pixel offsets of a centred crop.

    ``size`` is the image (height, width) (or one int for square), ``crop`` the crop
    (height, width) (or one int). An odd margin puts the extra pixel at the bottom/right, e.g.
    128 -> 126 gives (1, 1) and 480 x 640 -> 480 gives (0, 80).
    """
    (H, W), (h, w) = size_pair(size), size_pair(crop)
    if h > H or w > W or h <= 0 or w <= 0:
        raise ValueError(f"crop {(h, w)} does not fit in image {(H, W)}")
    return (H - h) // 2, (W - w) // 2


def random_crop_offsets(
    size: int | Sequence[int], crop: int | Sequence[int], rng: np.random.Generator
) -> tuple[int, int]:
    """(top, left) of a crop placed uniformly at random (same size conventions as
    :func:`center_crop_offsets`); every integer placement is equally likely."""
    (H, W), (h, w) = size_pair(size), size_pair(crop)
    if h > H or w > W or h <= 0 or w <= 0:
        raise ValueError(f"crop {(h, w)} does not fit in image {(H, W)}")
    return int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))


def crop_view(
    array: Any,
    top: int,
    left: int,
    size: int | Sequence[int],
    *,
    channels: bool | None = None,
) -> Any:
    """Crop the spatial axes of an image-like array; returns a view (numpy and torch).

    Args:
        array: (..., H, W, C) or (..., H, W).
        top, left: offsets in pixels.
        size: crop (height, width) or one int for square.
        channels: whether the last axis is a channel axis. None infers it: True iff the array
            has >= 3 dims and its last axis has 1, 3 or 4 entries (so pass it explicitly for a
            (B, H, W) stack whose W is 1, 3 or 4).
    """
    h, w = size_pair(size)
    if channels is None:
        channels = array.ndim >= 3 and array.shape[-1] in (1, 3, 4)
    ax_h = -3 if channels else -2
    H, W = array.shape[ax_h], array.shape[ax_h + 1]
    if top < 0 or left < 0 or top + h > H or left + w > W:
        raise ValueError(f"crop top={top} left={left} size={(h, w)} outside image {(H, W)}")
    if channels:
        return array[..., top : top + h, left : left + w, :]
    return array[..., top : top + h, left : left + w]


def sample_crop_offsets(
    image_size: Sequence[int],
    crop_size: int,
    indices: np.ndarray,
    *,
    random: bool,
    seed: int = 0,
    epoch: int = 0,
    camera: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """(top, left) int64 arrays, one per sample in `indices`: the centred crop, or (random) a
    placement drawn from stable_hash(seed, epoch, index, camera), so a sample's crop does not
    depend on the worker or the batch it is drawn in."""
    H, W = size_pair(image_size)
    c = int(crop_size)
    if not random:
        top, left = center_crop_offsets((H, W), c)
        return np.full(len(indices), top, np.int64), np.full(len(indices), left, np.int64)
    h = stable_hash(seed, epoch, indices, camera)
    top = (h % np.uint64(H - c + 1)).astype(np.int64)
    left = ((h >> np.uint64(32)) % np.uint64(W - c + 1)).astype(np.int64)
    return top, left


def center_crop(array: Any, crop_size: int, *, channels: bool) -> Any:
    """The centred square crop of image-like (..., H, W[, C]) arrays (a view)."""
    ax_h = -3 if channels else -2
    top, left = center_crop_offsets(tuple(array.shape[ax_h:][:2]), crop_size)
    return crop_view(array, top, left, crop_size, channels=channels)
