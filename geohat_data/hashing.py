"""Stable integer hashing: reproducible randomness (episode splits, crop placements) that is a
pure function of its keys, never of the worker, the batch or the call order."""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _mix64(x: np.ndarray) -> np.ndarray:
    # splitmix64 finalizer: a cheap, well-mixed hash, vectorized over uint64 arrays (array
    # arithmetic wraps silently, which is what a hash wants).
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def stable_hash(*keys: int | np.ndarray) -> np.ndarray:
    """uint64 hash of integer keys, broadcast elementwise."""
    shape = np.broadcast_shapes(*(np.shape(k) for k in keys))
    # at least 1-d: 0-d arithmetic yields numpy scalars, which warn on the intended wrap-around
    arrays = [np.atleast_1d(np.asarray(k)).astype(np.uint64) for k in keys]
    h = np.full(shape or (1,), _GOLDEN, dtype=np.uint64)
    for a in arrays:
        h = _mix64(h ^ (a + _GOLDEN))
    return h.reshape(shape)
