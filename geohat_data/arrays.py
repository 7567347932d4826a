"""The one conversion of array-likes to numpy: torch tensors on any device, numpy arrays, lists
and scalars (simulator observations arrive as torch, everything downstream is numpy)."""

from __future__ import annotations

from typing import Any

import numpy as np


def to_numpy(x: Any, dtype: Any = None) -> np.ndarray:
    """`x` as a numpy array (a tensor is detached and copied to the host; numpy input is not
    copied unless `dtype` changes it)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)
