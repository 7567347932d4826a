"""Normalization shared by training and inference: `Normalizer` (per-dimension min-max onto
[-1, 1], numpy and torch), `ActionNormalizer` (the action vector split into its arm and base
subspaces and back), and pooling the statistics of several stores into one normalization.

The dataset normalizes what it serves with these and stores their parameters in every checkpoint;
the runnable policy rebuilds the same objects from the checkpoint, so a value means the same in
training and at inference.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geohat_data.store.reader import DatasetStore, open_store

# Below this range a dimension is treated as constant: dividing by it would blow up float noise.
CONSTANT_RANGE = 1e-6


class Normalizer:
    """Per-dimension linear map of [min, max] onto [-1, 1] (numpy and torch).

    Dimensions whose range is below CONSTANT_RANGE map to 0 and back to their constant value,
    so a dimension that never moves in the data (e.g. MS-HAB's zeroed head actions) neither
    divides by ~0 nor leaks noise into the policy.
    """

    def __init__(
        self,
        min: Sequence[float] | np.ndarray,
        max: Sequence[float] | np.ndarray,
        names: Sequence[str] | None = None,
    ) -> None:
        lo = np.asarray(min, dtype=np.float64).reshape(-1)
        hi = np.asarray(max, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"Normalizer: min has {lo.shape[0]} dims, max has {hi.shape[0]}")
        if np.any(hi < lo):
            bad = np.flatnonzero(hi < lo).tolist()
            raise ValueError(f"Normalizer: max < min in dims {bad}")
        if names is not None and len(names) != lo.shape[0]:
            raise ValueError(f"Normalizer: {len(names)} names for {lo.shape[0]} dims")
        self.min = lo
        self.max = hi
        self.names = list(names) if names is not None else None
        self.constant = (hi - lo) < CONSTANT_RANGE
        # x = y * half + mid and y = (x - mid) * inv_half, with half = inv_half = 0 for constant
        # dims: the constant is recovered exactly from mid, and any input maps to 0.
        half = np.where(self.constant, 0.0, (hi - lo) / 2.0)
        self._mid = ((hi + lo) / 2.0).astype(np.float32)
        self._half = half.astype(np.float32)
        self._inv_half = np.divide(1.0, half, out=np.zeros_like(half), where=~self.constant).astype(
            np.float32
        )
        self._torch_cache: dict[tuple[str, torch.dtype], tuple[torch.Tensor, ...]] = {}

    @property
    def dim(self) -> int:
        return int(self.min.shape[0])

    @classmethod
    def from_stats(
        cls,
        stats: Mapping[str, Any] | Sequence[Mapping[str, Any]],
        names: Sequence[str] | None = None,
    ) -> Normalizer:
        """From one per-dimension stats dict ({"min": [...], "max": [...], ...}, e.g.
        `store.stats()["action"]`) or several, pooled: min of mins, max of maxes."""
        parts = [stats] if isinstance(stats, Mapping) else list(stats)
        parts = [p for p in parts if p.get("count", 1) != 0]
        if not parts:
            raise ValueError("Normalizer.from_stats: no statistics with any data")
        lo = np.min(np.stack([np.asarray(p["min"], dtype=np.float64) for p in parts]), axis=0)
        hi = np.max(np.stack([np.asarray(p["max"], dtype=np.float64) for p in parts]), axis=0)
        return cls(lo, hi, names)

    def select(self, dims: Sequence[int]) -> Normalizer:
        """The normalizer of a subset of dimensions (e.g. the arm subspace of the action)."""
        dims = list(dims)
        names = [self.names[i] for i in dims] if self.names is not None else None
        return Normalizer(self.min[dims], self.max[dims], names)

    def _params(self, x: Any) -> tuple[Any, Any, Any]:
        if isinstance(x, torch.Tensor):
            dtype = x.dtype if x.dtype.is_floating_point else torch.float32
            key = (str(x.device), dtype)
            if key not in self._torch_cache:
                self._torch_cache[key] = tuple(
                    torch.as_tensor(a, dtype=dtype, device=x.device)
                    for a in (self._mid, self._half, self._inv_half)
                )
            return self._torch_cache[key]
        return self._mid, self._half, self._inv_half

    def _check(self, x: Any) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"Normalizer: expected (..., {self.dim}), got {tuple(x.shape)}")

    def normalize(self, x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Raw values (..., D) -> [-1, 1] (float32 for numpy; the input's float dtype for torch)."""
        self._check(x)
        mid, _, inv_half = self._params(x)
        if isinstance(x, torch.Tensor):
            return (x.to(mid.dtype) - mid) * inv_half
        return ((np.asarray(x, dtype=np.float32) - mid) * inv_half).astype(np.float32, copy=False)

    def unnormalize(self, y: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """[-1, 1] (..., D) -> raw values; constant dims come back as their constant."""
        self._check(y)
        mid, half, _ = self._params(y)
        if isinstance(y, torch.Tensor):
            return y.to(mid.dtype) * half + mid
        return (np.asarray(y, dtype=np.float32) * half + mid).astype(np.float32, copy=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serializable form for a checkpoint."""
        out: dict[str, Any] = {"kind": "minmax", "min": self.min.tolist(), "max": self.max.tolist()}
        if self.names is not None:
            out["names"] = list(self.names)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normalizer:
        if d.get("kind", "minmax") != "minmax":
            raise ValueError(f"Normalizer.from_dict: unknown kind {d.get('kind')!r}")
        return cls(d["min"], d["max"], d.get("names"))

    def __repr__(self) -> str:
        return f"Normalizer(dim={self.dim}, constant_dims={np.flatnonzero(self.constant).tolist()})"

    def __getstate__(self) -> dict[str, Any]:
        # Device tensors must not travel to DataLoader workers.
        state = dict(self.__dict__)
        state["_torch_cache"] = {}
        return state


class ActionNormalizer:
    """The action normalization of an embodiment: the full action's Normalizer, and its arm and
    base subspaces (`arm_dims`, `base_dims`), which the policy predicts as two streams."""

    def __init__(
        self, action: Normalizer, arm_dims: Sequence[int], base_dims: Sequence[int]
    ) -> None:
        self.action = action
        self.arm_dims = list(arm_dims)
        self.base_dims = list(base_dims)
        if sorted(self.arm_dims + self.base_dims) != list(range(action.dim)):
            raise ValueError(
                f"arm dims {self.arm_dims} and base dims {self.base_dims} do not split the "
                f"{action.dim} action dims"
            )
        # Kept (not re-selected per call) so their device copies of the parameters are cached.
        self.arm = action.select(self.arm_dims)
        self.base = action.select(self.base_dims)

    @property
    def dim(self) -> int:
        return self.action.dim

    def unnormalize(
        self, arm: np.ndarray | torch.Tensor, base: np.ndarray | torch.Tensor
    ) -> np.ndarray | torch.Tensor:
        """Policy outputs (..., len(arm_dims)) and (..., len(base_dims)) in [-1, 1] -> the full
        raw action (..., A) with each subspace back at its dims (numpy or torch, as `arm`)."""
        arm_raw = self.arm.unnormalize(arm)
        base_raw = self.base.unnormalize(base)
        shape = (*arm_raw.shape[:-1], self.dim)
        if isinstance(arm_raw, torch.Tensor):
            out = arm_raw.new_empty(shape)
            out[..., torch.as_tensor(self.arm_dims, device=out.device)] = arm_raw
            out[..., torch.as_tensor(self.base_dims, device=out.device)] = base_raw.to(out)
            return out
        out = np.empty(shape, dtype=np.float32)
        out[..., self.arm_dims] = arm_raw
        out[..., self.base_dims] = base_raw
        return out

    @classmethod
    def from_dict(cls, normalizers: Mapping[str, Any]) -> ActionNormalizer:
        """From a checkpoint's `normalizers` entry ("action", "arm_dims", "base_dims")."""
        return cls(
            Normalizer.from_dict(normalizers["action"]),
            normalizers["arm_dims"],
            normalizers["base_dims"],
        )


def store_paths(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """One store path or several, as a non-empty list."""
    if isinstance(paths, (str, Path)):
        return [Path(paths)]
    out = [Path(p) for p in paths]
    if not out:
        raise ValueError("no store paths given")
    return out


def check_poolable(stores: Sequence[DatasetStore]) -> None:
    """Raise ValueError naming the two stores if they cannot share one normalization."""
    first = stores[0]
    for other in stores[1:]:
        a, b = first.attrs["embodiment"], other.attrs["embodiment"]
        if a != b:
            raise ValueError(
                f"cannot pool {first.path} (embodiment '{a.get('name')}', "
                f"{len(a['state']['names'])} state / {len(a['action']['dims'])} action dims) with "
                f"{other.path} (embodiment '{b.get('name')}', {len(b['state']['names'])} state / "
                f"{len(b['action']['dims'])} action dims): their embodiments differ"
            )
        pa, pb = first.attrs.get("pointmap", {}), other.attrs.get("pointmap", {})
        for key in ("scale", "valid_depth_m"):
            if pa.get(key) != pb.get(key):
                raise ValueError(
                    f"cannot pool {first.path} and {other.path}: pointmap {key} "
                    f"{pa.get(key)} != {pb.get(key)}"
                )


def pooled_stats(paths: str | Path | Sequence[str | Path]) -> dict[str, dict[str, Any]]:
    """State and action min/max/count pooled over stores of one embodiment (min of mins, max of
    maxes); raises ValueError naming the two stores whose embodiments differ."""
    stores = [open_store(p) for p in store_paths(paths)]
    check_poolable(stores)
    return pool_stats([s.stats() for s in stores])


def pool_stats(stats: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """State and action min / max / count of several stores' statistics, pooled."""
    out = {}
    for key in ("state", "action"):
        parts = [s[key] for s in stats if s[key].get("count", 0)]
        if not parts:
            raise ValueError("no committed steps in any of the stores")
        out[key] = {
            "count": int(sum(p["count"] for p in parts)),
            "min": np.min([p["min"] for p in parts], axis=0).tolist(),
            "max": np.max([p["max"] for p in parts], axis=0).tolist(),
        }
    return out
