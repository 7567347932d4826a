"""GeoHATDataset: training windows (observation at t, action chunk t..t+H) over one or several
stores, normalized, in RAM.

Sample layout (one sample; `get_batch` returns the same with a leading batch axis B)::

    {
        "rgb":            {cam: (3, C, C) uint8, or float32 in [0, 1] with rgb_dtype="float32"},
        "pointmap":       {cam: (C, C, 3) float32, scaled camera-frame XYZ, 0 where invalid},
        "pointmap_valid": {cam: (C, C) bool},
        "state":          (S,) float32 in [-1, 1],
        "action_arm":     (H, len(arm_dims)) float32 in [-1, 1],
        "action_base":    (H, len(base_dims)) float32 in [-1, 1],
        "is_pad":         (H,) bool, True where the chunk runs past the episode's end,
        "episode":        () int64, global episode id (distinct across pooled stores),
        "step":           () int64, step t within that episode,
    }

C is `crop_size` (126 = 9 x 9 DINOv2 patches), H the horizon, cam a camera name. Everything is a
torch tensor; nested dicts collate with torch's default collate.

Randomness (crop offsets, depth perturbations) is a pure function of (seed, epoch, sample
index, camera), never of worker identity or call order, so `dataset[i]` equals row 0 of
`dataset.get_batch([i])`, and a run is reproducible with any number of workers. `make_loader`
advances the epoch on every pass and sends it along with each index batch.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, get_worker_info

from geohat_data.embodiment import Embodiment
from geohat_data.geometry import center_crop_offsets, perturb_pointmap
from geohat_data.store.reader import DatasetStore, open_store

__all__ = [
    "GeoHATDataset",
    "IndexBatchSampler",
    "Normalizer",
    "make_loader",
    "pooled_stats",
]

CAMERA_ARRAYS = ("rgb", "pointmap", "pointmap_valid")
# Below this range a dimension is treated as constant: dividing by it would blow up float noise.
CONSTANT_RANGE = 1e-6
# Rows per zarr read when loading: a multiple of the 16-step chunks, large enough for zarr's
# concurrent chunk decoding, small enough that the temporary copy stays around 64 MB.
_READ_BLOCK_BYTES = 64 << 20
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


# ------------------------------------------------------------------------------ normalization
class Normalizer:
    """Per-dimension linear map of [min, max] onto [-1, 1] (numpy and torch).

    Dimensions whose range is below CONSTANT_RANGE map to 0 and back to their constant value,
    so a dimension that never moves in the data (e.g. MS-HAB's zeroed head actions) neither
    divides by ~0 nor leaks noise into the policy.
    """

    def __init__(self, min: Sequence[float] | np.ndarray, max: Sequence[float] | np.ndarray,
                 names: Sequence[str] | None = None) -> None:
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
    def from_stats(cls, stats: Mapping[str, Any] | Sequence[Mapping[str, Any]],
                   names: Sequence[str] | None = None) -> Normalizer:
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


def _check_poolable(stores: Sequence[DatasetStore]) -> None:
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
    stores = [open_store(p) for p in _as_paths(paths)]
    _check_poolable(stores)
    return _pool([s.stats() for s in stores])


def _pool(stats: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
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


# -------------------------------------------------------------------------------- helpers
def _as_paths(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(paths, (str, Path)):
        return [Path(paths)]
    out = [Path(p) for p in paths]
    if not out:
        raise ValueError("GeoHATDataset: no store paths given")
    return out


def _mix64(x: np.ndarray) -> np.ndarray:
    # splitmix64 finalizer: a cheap, well-mixed hash, vectorized over uint64 arrays (array
    # arithmetic wraps silently, which is what a hash wants).
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _hash(*keys: int | np.ndarray) -> np.ndarray:
    """uint64 hash of integer keys, broadcast elementwise."""
    shape = np.broadcast_shapes(*(np.shape(k) for k in keys))
    # at least 1-d: 0-d arithmetic yields numpy scalars, which warn on the intended wrap-around
    arrays = [np.atleast_1d(np.asarray(k)).astype(np.uint64) for k in keys]
    h = np.full(shape or (1,), _GOLDEN, dtype=np.uint64)
    for a in arrays:
        h = _mix64(h ^ (a + _GOLDEN))
    return h.reshape(shape)


def _tree_map(fn: Callable[[torch.Tensor], torch.Tensor], tree: dict[str, Any]) -> dict[str, Any]:
    return {k: _tree_map(fn, v) if isinstance(v, dict) else fn(v) for k, v in tree.items()}


def _split_masks(lengths: Sequence[int], val_fraction: float, split_seed: int) -> list[np.ndarray]:
    """Per store, a bool mask over its episodes: True = validation.

    Episodes are ranked by a hash of (split_seed, store, episode) rather than by a permutation
    of range(n), so appending episodes to a store leaves the earlier assignments mostly as they
    were instead of reshuffling the whole split.
    """
    masks, scores = [], []
    for s, n in enumerate(lengths):
        score = _hash(split_seed, s, np.arange(n))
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


def _block_steps(bytes_per_step: int, chunk_steps: int) -> int:
    steps = max(1, _READ_BLOCK_BYTES // max(1, bytes_per_step))
    return max(chunk_steps, steps // chunk_steps * chunk_steps)


def _alloc(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An output tensor; inside a DataLoader worker it is created in shared memory (as torch's
    default_collate does), so handing it to the main process costs no second copy."""
    if get_worker_info() is not None:
        nbytes = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        try:
            storage = torch.UntypedStorage._new_shared(nbytes)
            return torch.empty(0, dtype=dtype).set_(storage, 0, shape)
        except (AttributeError, RuntimeError):  # private API: fall back to a plain tensor
            pass
    return torch.empty(shape, dtype=dtype)


def _default_cache_dir() -> Path:
    env = os.environ.get("GEOHAT_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "geohat_data"


# -------------------------------------------------------------------------------- dataset
class GeoHATDataset(Dataset):
    """Windows (observation at t, actions t..t+H) over the episodes of one split of one or more
    stores of the same embodiment; see the module docstring for the sample layout.

    Args:
        paths: one store or a list of stores (pooled: episode ids are made distinct, statistics
            combined; stores must share the embodiment and PointMap convention).
        horizon: action chunk length H.
        split: "train", "val" or "all"; split by episode, each store independently, from
            `split_seed` (at least one val episode when val_fraction > 0 and there are >= 2).
        crop_size: side of the square crop of the 128 px images.
        random_crop: random crop offset per sample and camera (default: True for "train" only),
            else the centre crop.
        rgb_dtype: "uint8" (0..255) or "float32" (in [0, 1]).
        depth_noise_sigma_mm, depth_dropout_fraction: depth corruptions applied to PointMap and
            validity together via `geometry.perturb_pointmap` (off by default).
        seed: base seed of crop offsets and perturbations.
        cameras: subset of camera names (default: all of the first store's).
        cache: "ram" loads the split's rows into process memory (inherited by forked workers);
            "mmap" writes whole-store .npy files once under `cache_dir` (keyed by store path and
            committed step count) and memory-maps them, so later runs and spawned workers share
            the page cache instead of decoding zarr again.
        cache_dir: where the mmap cache lives (default $GEOHAT_CACHE_DIR or
            ~/.cache/geohat_data).
        progress: show a tqdm bar while loading (None: only when loading takes over 2 s).
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        *,
        horizon: int = 16,
        split: Literal["train", "val", "all"] = "train",
        val_fraction: float = 0.1,
        split_seed: int = 0,
        crop_size: int = 126,
        random_crop: bool | None = None,
        rgb_dtype: Literal["uint8", "float32"] = "uint8",
        depth_noise_sigma_mm: float = 0.0,
        depth_dropout_fraction: float = 0.0,
        seed: int = 0,
        cameras: Sequence[str] | None = None,
        cache: Literal["ram", "mmap"] = "ram",
        cache_dir: str | Path | None = None,
        progress: bool | None = None,
    ) -> None:
        if split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
        if rgb_dtype not in ("uint8", "float32"):
            raise ValueError(f"rgb_dtype must be 'uint8' or 'float32', got {rgb_dtype!r}")
        if cache not in ("ram", "mmap"):
            raise ValueError(f"cache must be 'ram' or 'mmap', got {cache!r}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.paths = [p.resolve() for p in _as_paths(paths)]
        self.horizon = int(horizon)
        self.split = split
        self.val_fraction = float(val_fraction)
        self.split_seed = int(split_seed)
        self.crop_size = int(crop_size)
        self.random_crop = (split == "train") if random_crop is None else bool(random_crop)
        self.rgb_dtype = rgb_dtype
        self.depth_noise_sigma_mm = float(depth_noise_sigma_mm)
        self.depth_dropout_fraction = float(depth_dropout_fraction)
        self.seed = int(seed)
        self.cache = cache
        self.cache_dir = Path(cache_dir) if cache_dir is not None else _default_cache_dir()
        self.epoch = 0

        stores = [open_store(p) for p in self.paths]
        _check_poolable(stores)
        first = stores[0]
        self.embodiment: Embodiment = first.embodiment
        self.cameras = list(cameras) if cameras is not None else first.cameras
        for s in stores:
            missing = [c for c in self.cameras if c not in s.cameras]
            if missing:
                raise ValueError(f"{s.path}: has no camera(s) {missing} (has {s.cameras})")
        sizes = {(s.attrs["cameras"][c]["height"], s.attrs["cameras"][c]["width"])
                 for s in stores for c in self.cameras}
        if len(sizes) != 1:
            raise ValueError(f"cameras differ in image size across stores/cameras: {sorted(sizes)}")
        self.image_size: tuple[int, int] = sizes.pop()
        if not 0 < self.crop_size <= min(self.image_size):
            raise ValueError(f"crop_size {self.crop_size} does not fit {self.image_size} images")
        pm_attrs = first.attrs.get("pointmap", {})
        self.pointmap_scale = float(pm_attrs.get("scale", 0.2))
        self.max_depth_m = float(pm_attrs.get("valid_depth_m", [0.0, 3.0])[1])

        pooled = _pool([s.stats() for s in stores])
        self.state_normalizer = Normalizer(
            pooled["state"]["min"], pooled["state"]["max"], self.embodiment.state_names)
        self.action_normalizer = Normalizer(
            pooled["action"]["min"], pooled["action"]["max"], self.embodiment.action_names)
        self.arm_dims = self.embodiment.arm_dims
        self.base_dims = self.embodiment.base_dims
        # kept (not re-selected per call) so their device copies of the parameters are cached
        self.arm_normalizer = self.action_normalizer.select(self.arm_dims)
        self.base_normalizer = self.action_normalizer.select(self.base_dims)

        self._build_index(stores)
        self._load(stores, progress)

    # ----------------------------------------------------------------------- index
    def _build_index(self, stores: Sequence[DatasetStore]) -> None:
        """Episode table, the row ranges to load, and per-sample row / episode-end arrays."""
        counts = [s.num_episodes for s in stores]
        val_masks = _split_masks(counts, self.val_fraction, self.split_seed)
        ep_store, ep_local, ep_start, ep_len, ep_val = [], [], [], [], []
        for s, (store, vmask) in enumerate(zip(stores, val_masks, strict=True)):
            ep_store.append(np.full(store.num_episodes, s, dtype=np.int64))
            ep_local.append(np.arange(store.num_episodes, dtype=np.int64))
            ep_start.append(store.episode_starts)
            ep_len.append(store.episode_lengths)
            ep_val.append(vmask)
        # Global episode tables (all stores, all splits): id = position in these arrays.
        self.episode_store = np.concatenate(ep_store)
        self.episode_local = np.concatenate(ep_local)
        self.episode_length = np.concatenate(ep_len)
        self.episode_is_val = np.concatenate(ep_val)
        episode_start_in_store = np.concatenate(ep_start)
        if self.split == "train":
            chosen = ~self.episode_is_val
        elif self.split == "val":
            chosen = self.episode_is_val
        else:
            chosen = np.ones_like(self.episode_is_val)
        self.episode_ids = np.flatnonzero(chosen)
        self.num_store_steps = [s.num_steps for s in stores]

        # Row ranges to load per store. mmap caches whole stores (train and val map the same
        # files); RAM holds only the split's episodes, merged into contiguous runs.
        runs: list[tuple[int, int, int]] = []  # (store, start, stop) in store rows
        if self.cache == "mmap":
            runs = [(s, 0, n) for s, n in enumerate(self.num_store_steps) if n]
        else:
            for s in range(len(stores)):
                sel = self.episode_ids[self.episode_store[self.episode_ids] == s]
                if not len(sel):
                    continue
                a = episode_start_in_store[sel]
                b = a + self.episode_length[sel]
                # consecutive chosen episodes touch (b[i] == a[i+1]): merge them into one run
                breaks = np.flatnonzero(a[1:] != b[:-1]) + 1
                for lo, hi in zip(np.r_[0, breaks], np.r_[breaks, len(sel)], strict=True):
                    runs.append((s, int(a[lo]), int(b[hi - 1])))
        self._runs = runs
        run_offsets = np.cumsum([0] + [b - a for _, a, b in runs])
        self._num_rows = int(run_offsets[-1])

        # Row of each chosen episode's first step in the loaded arrays.
        ep_row = np.full(len(self.episode_store), -1, dtype=np.int64)
        for (s, a, b), off in zip(runs, run_offsets[:-1], strict=True):
            in_run = (self.episode_store == s) & (episode_start_in_store >= a) & (
                episode_start_in_store < b)
            ep_row[in_run] = off + episode_start_in_store[in_run] - a
        ids = self.episode_ids
        lengths = self.episode_length[ids]
        n = int(lengths.sum())
        # Per sample: step within its episode, via one repeat + arange (no Python loop).
        firsts = np.repeat(np.cumsum(lengths) - lengths, lengths)
        step = np.arange(n, dtype=np.int64) - firsts
        self._sample_episode = np.repeat(ids, lengths)
        self._sample_step = step
        self._sample_row = np.repeat(ep_row[ids], lengths) + step
        self._sample_end = np.repeat(ep_row[ids] + lengths, lengths)

    # ----------------------------------------------------------------------- loading
    def _array_keys(self) -> list[str]:
        return [f"{c}/{a}" for c in self.cameras for a in CAMERA_ARRAYS] + ["state", "action"]

    def _load(self, stores: Sequence[DatasetStore], progress: bool | None) -> None:
        from tqdm.auto import tqdm

        keys = self._array_keys()
        first = stores[0]
        total = sum(
            (b - a) * int(np.prod(first.arrays[k].shape[1:])) * first.arrays[k].dtype.itemsize
            for k in keys for _, a, b in self._runs
        )
        bar = tqdm(total=total, unit="B", unit_scale=True, desc="GeoHATDataset: loading",
                   disable=progress is False, delay=0 if progress else 2.0, leave=False)
        try:
            if self.cache == "mmap":
                self._cache_files = {
                    k: [self._ensure_cached(stores[s], k, bar) for s, _, _ in self._runs]
                    for k in keys
                }
                self._map_cache()
            else:
                self._cache_files = {}
                self._arrays = {k: self._read_runs(stores, k, bar) for k in keys}
        finally:
            bar.close()
        self._finish_lowdim()

    @staticmethod
    def _ram_layout(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
        # RGB is kept channel-first so a batch crop is already (B, 3, C, C) and contiguous.
        if key.endswith("/rgb"):
            return (shape[0], shape[3], shape[1], shape[2])
        return shape

    def _read_rows(self, store: DatasetStore, key: str, a: int, b: int, out: np.ndarray,
                   bar: Any) -> None:
        """Store rows [a, b) of data/<key> into `out` (len b - a), in chunk-aligned blocks."""
        arr = store.arrays[key]
        step_bytes = int(np.prod(arr.shape[1:])) * arr.dtype.itemsize
        block = _block_steps(step_bytes, int(arr.chunks[0]))
        pos = a
        while pos < b:
            # align block ends to chunk boundaries so no chunk is decoded twice
            stop = min(b, (pos // block + 1) * block)
            rows = store.read(key, pos, stop)
            dst = out[pos - a: stop - a]
            if key.endswith("/rgb"):
                dst[...] = rows.transpose(0, 3, 1, 2)
            else:
                dst[...] = rows
            bar.update((stop - pos) * step_bytes)
            pos = stop

    def _read_runs(self, stores: Sequence[DatasetStore], key: str, bar: Any) -> np.ndarray:
        proto = stores[0].arrays[key]
        out = np.empty(self._ram_layout(key, (self._num_rows, *proto.shape[1:])), dtype=proto.dtype)
        pos = 0
        for s, a, b in self._runs:
            self._read_rows(stores[s], key, a, b, out[pos: pos + b - a], bar)
            pos += b - a
        return out

    def _cache_path(self, store: DatasetStore, key: str) -> Path:
        ident = f"{store.path.resolve()}|steps={store.num_steps}|episodes={store.num_episodes}"
        digest = hashlib.sha1(ident.encode()).hexdigest()[:16]
        return self.cache_dir / f"{store.path.name}-{digest}" / (key.replace("/", "__") + ".npy")

    def _ensure_cached(self, store: DatasetStore, key: str, bar: Any) -> str:
        path = self._cache_path(store, key)
        if path.is_file():
            return str(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arr = store.arrays[key]
        n = store.num_steps
        shape = self._ram_layout(key, (n, *arr.shape[1:]))
        # Written under a private name and renamed into place: readers never see a partial file,
        # and concurrent builders just overwrite each other with identical content.
        tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{id(self)}")
        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=arr.dtype, shape=shape)
        try:
            self._read_rows(store, key, 0, n, mm, bar)
            mm.flush()
            del mm
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return str(path)

    def _map_cache(self) -> None:
        self._arrays = {}
        for k, files in self._cache_files.items():
            # copy-on-write mapping: writable for torch.from_numpy (read-only arrays warn), yet
            # nothing here writes, so every page stays shared with the page cache
            maps = [np.load(f, mmap_mode="c") for f in files]
            if len(maps) == 1:
                self._arrays[k] = maps[0]
            elif k in ("state", "action"):
                self._arrays[k] = np.concatenate(maps)
            else:
                # Several stores under mmap: one combined cache file would duplicate the data of
                # each store per combination; instead the gathers index per store (see _gather).
                self._arrays[k] = maps
        self._store_row_offsets = np.cumsum([0] + [b - a for _, a, b in self._runs])

    def _finish_lowdim(self) -> None:
        # Normalize state and actions once; a window is then a gather plus the pad fill.
        self._state_n = self.state_normalizer.normalize(np.asarray(self._arrays["state"]))
        self._action_n = self.action_normalizer.normalize(np.asarray(self._arrays["action"]))
        self._hold = self.embodiment.hold_mask
        # Padding is defined in raw space (0 = no motion for deltas/velocities, hold the last
        # value for absolute dims); the zero's normalized image is what a padded delta becomes.
        self._pad_zero_n = self.action_normalizer.normalize(
            np.zeros(self.embodiment.action_dim, np.float32))
        self._pad_fill_mask = ~self._hold

    # ------------------------------------------------------------------- pickling
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        if self.cache == "mmap":
            # Workers re-map the cache files instead of receiving a pickled copy of the data.
            state.pop("_arrays", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self.cache == "mmap" and "_arrays" not in state:
            self._map_cache()

    # ------------------------------------------------------------------- access
    def __len__(self) -> int:
        return int(self._sample_row.shape[0])

    @property
    def num_episodes(self) -> int:
        """Episodes in this split."""
        return int(self.episode_ids.shape[0])

    @property
    def normalizer_state(self) -> Normalizer:
        """The state normalizer (alias of `state_normalizer`)."""
        return self.state_normalizer

    def normalizers_dict(self) -> dict[str, Any]:
        """What a checkpoint needs to normalize inputs and unnormalize outputs."""
        return {
            "state": self.state_normalizer.to_dict(),
            "action": self.action_normalizer.to_dict(),
            "arm_dims": list(self.arm_dims),
            "base_dims": list(self.base_dims),
            "embodiment": self.embodiment.to_attrs(),
        }

    def episode_source(self, episode: int) -> tuple[Path, int]:
        """(store path, episode index within that store) of a global episode id."""
        return self.paths[int(self.episode_store[episode])], int(self.episode_local[episode])

    def set_epoch(self, epoch: int) -> None:
        """Epoch mixed into the augmentation randomness of `__getitem__` (as DistributedSampler
        does); `make_loader` passes its own epoch with every batch instead."""
        self.epoch = int(epoch)

    def unnormalize_action(self, arm: np.ndarray | torch.Tensor,
                           base: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Policy outputs (..., len(arm_dims)) and (..., len(base_dims)) in [-1, 1] -> the full raw
        action (..., A) with each subspace back at its dims (numpy or torch)."""
        arm_raw = self.arm_normalizer.unnormalize(arm)
        base_raw = self.base_normalizer.unnormalize(base)
        shape = (*arm_raw.shape[:-1], self.embodiment.action_dim)
        if isinstance(arm_raw, torch.Tensor):
            out = arm_raw.new_empty(shape)
            out[..., torch.as_tensor(self.arm_dims, device=out.device)] = arm_raw
            out[..., torch.as_tensor(self.base_dims, device=out.device)] = base_raw.to(out)
            return out
        out = np.empty(shape, dtype=np.float32)
        out[..., self.arm_dims] = arm_raw
        out[..., self.base_dims] = base_raw
        return out

    def _offsets(self, idx: np.ndarray, epoch: int, cam: int) -> tuple[np.ndarray, np.ndarray]:
        H, W = self.image_size
        c = self.crop_size
        if not self.random_crop:
            top, left = center_crop_offsets((H, W), c)
            return np.full(len(idx), top, np.int64), np.full(len(idx), left, np.int64)
        h = _hash(self.seed, epoch, idx, cam)
        top = (h % np.uint64(H - c + 1)).astype(np.int64)
        left = ((h >> np.uint64(32)) % np.uint64(W - c + 1)).astype(np.int64)
        return top, left

    def _crop_geometry(self, key: str, n_rows: int) -> tuple[tuple[int, ...], tuple[int, ...], int]:
        """(crop shape, its element strides, number of window starts) of one camera array.

        A crop's elements sit at fixed strides from its first element, whatever the sample's
        row and offset, so all crops of an array are rows of one overlapping strided view
        indexed by that first element's flat position: a batch of crops is then a single
        `index_select`, copying (C, C) blocks straight out of the source frames.
        """
        c = self.crop_size
        H, W = self.image_size
        if key.endswith("/rgb"):  # (N, 3, H, W)
            inner, strides, frame = (3, c, c), (H * W, W, 1), 3 * H * W
        elif key.endswith("/pointmap"):  # (N, H, W, 3): a crop row is 3C contiguous floats
            inner, strides, frame = (c, 3 * c), (3 * W, 1), 3 * H * W
        else:  # pointmap_valid (N, H, W)
            inner, strides, frame = (c, c), (W, 1), H * W
        last_start = (n_rows - 1) * frame + self._start_offset(key, H - c, W - c)
        return inner, strides, last_start + 1

    def _start_offset(self, key: str, top: Any, left: Any) -> Any:
        W = self.image_size[1]
        return (top * W + left) * 3 if key.endswith("/pointmap") else top * W + left

    def _gather_into(self, key: str, src: np.ndarray, rows: np.ndarray, top: np.ndarray,
                     left: np.ndarray, out: torch.Tensor) -> None:
        if not len(rows):
            return
        if not src.flags.c_contiguous:
            raise RuntimeError(f"{key}: source array must be C-contiguous")
        inner, strides, n_starts = self._crop_geometry(key, src.shape[0])
        frame = int(np.prod(src.shape[1:]))
        flat = torch.from_numpy(src).reshape(-1)
        view = flat.as_strided((n_starts, *inner), (1, *strides))
        first = torch.from_numpy(rows * frame + self._start_offset(key, top, left))
        torch.index_select(view, 0, first, out=out.view(len(rows), *inner))

    def _gather(self, key: str, rows: np.ndarray, top: np.ndarray, left: np.ndarray,
                out: torch.Tensor) -> torch.Tensor:
        """Crops of one camera array for a batch, written into `out`."""
        src = self._arrays[key]
        if not isinstance(src, list):
            self._gather_into(key, src, rows, top, left, out)
            return out
        # mmap over several stores: one gather per store, scattered into the batch
        which = np.searchsorted(self._store_row_offsets, rows, side="right") - 1
        for i, arr in enumerate(src):
            sel = np.flatnonzero(which == i)
            if sel.size:
                part = torch.empty((sel.size, *out.shape[1:]), dtype=out.dtype)
                self._gather_into(key, arr, rows[sel] - self._store_row_offsets[i], top[sel],
                                  left[sel], part)
                out.index_copy_(0, torch.from_numpy(sel), part)
        return out

    def get_batch(self, indices: np.ndarray | Sequence[int],
                  epoch: int | None = None) -> dict[str, Any]:
        """A whole batch of samples as torch tensors with a leading batch axis: one vectorized
        gather per array (no per-sample Python loop, except for the opt-in perturbations)."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"sample index out of range for a dataset of {n} samples")
        idx = np.where(idx < 0, idx + n, idx)
        epoch = self.epoch if epoch is None else int(epoch)
        rows = self._sample_row[idx]
        ends = self._sample_end[idx]

        k = rows[:, None] + np.arange(self.horizon, dtype=np.int64)[None]
        is_pad = k >= ends[:, None]
        # Past the end the window reads the episode's last row: that already is the raw "hold"
        # for absolute dims; delta/velocity dims are then overwritten with the normalized zero.
        act = self._action_n[np.minimum(k, ends[:, None] - 1)]
        if is_pad.any():
            fill = is_pad[:, :, None] & self._pad_fill_mask[None, None, :]
            act = np.where(fill, self._pad_zero_n[None, None, :], act)

        rgb, pm, valid = {}, {}, {}
        perturb = self.depth_noise_sigma_mm > 0 or self.depth_dropout_fraction > 0
        c, b = self.crop_size, len(idx)
        for ci, cam in enumerate(self.cameras):
            top, left = self._offsets(idx, epoch, ci)
            if self.rgb_dtype == "float32":
                im8 = self._gather(f"{cam}/rgb", rows, top, left,
                                   torch.empty((b, 3, c, c), dtype=torch.uint8))
                im = torch.div(im8, 255.0, out=_alloc((b, 3, c, c), torch.float32))
            else:
                im = self._gather(f"{cam}/rgb", rows, top, left,
                                  _alloc((b, 3, c, c), torch.uint8))
            p = self._gather(f"{cam}/pointmap", rows, top, left,
                             _alloc((b, c, c, 3), torch.float32))
            v = self._gather(f"{cam}/pointmap_valid", rows, top, left,
                             _alloc((b, c, c), torch.bool))
            if perturb:
                self._perturb(p.numpy(), v.numpy(), idx, epoch, ci)
            rgb[cam], pm[cam], valid[cam] = im, p, v

        return {
            "rgb": rgb,
            "pointmap": pm,
            "pointmap_valid": valid,
            "state": torch.from_numpy(np.ascontiguousarray(self._state_n[rows])),
            "action_arm": torch.from_numpy(np.ascontiguousarray(act[..., self.arm_dims])),
            "action_base": torch.from_numpy(np.ascontiguousarray(act[..., self.base_dims])),
            "is_pad": torch.from_numpy(is_pad),
            "episode": torch.from_numpy(self._sample_episode[idx]),
            "step": torch.from_numpy(self._sample_step[idx]),
        }

    def _perturb(self, pm: np.ndarray, valid: np.ndarray, idx: np.ndarray, epoch: int,
                 cam: int) -> None:
        """Corrupt a batch's PointMaps and validity in place."""
        # One generator per sample (not per batch) so a sample's corruption does not depend on
        # which batch it landed in; the dropout regions are drawn per frame anyway.
        for b, i in enumerate(idx.tolist()):
            rng = np.random.default_rng([self.seed, epoch, i, cam, 0xD0])
            pm[b], valid[b] = perturb_pointmap(
                pm[b], valid[b], rng=rng,
                noise_sigma_mm=self.depth_noise_sigma_mm,
                dropout_fraction=self.depth_dropout_fraction,
                scale=self.pointmap_scale, max_depth_m=self.max_depth_m,
            )

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _tree_map(lambda t: t[0], self.get_batch(np.array([index]), epoch=self.epoch))

    def __repr__(self) -> str:
        return (f"GeoHATDataset(split={self.split!r}, samples={len(self)}, "
                f"episodes={self.num_episodes}, stores={len(self.paths)}, horizon={self.horizon}, "
                f"cameras={self.cameras}, cache={self.cache!r})")


# -------------------------------------------------------------------------------- loading
class IndexBatchSampler(Sampler):
    """Yields (epoch, index array) per batch; the epoch advances on each pass and travels with
    the indices, so workers (persistent or not) draw the augmentation of the right epoch."""

    def __init__(self, num_samples: int, batch_size: int, *, shuffle: bool = True,
                 drop_last: bool = False, seed: int = 0, epoch: int = 0) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.num_samples = int(num_samples)
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.seed = int(seed)
        self.epoch = int(epoch)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        if self.drop_last:
            return self.num_samples // self.batch_size
        return math.ceil(self.num_samples / self.batch_size)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        epoch = self.epoch
        self.epoch += 1
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
        else:
            order = np.arange(self.num_samples)
        for b in range(len(self)):
            yield epoch, order[b * self.batch_size: (b + 1) * self.batch_size]


class _BatchView(Dataset):
    """Map-style adapter: one item = one whole batch, fetched by `get_batch` in the worker."""

    def __init__(self, dataset: GeoHATDataset) -> None:
        self.dataset = dataset

    def __getitem__(self, item: tuple[int, np.ndarray]) -> dict[str, Any]:
        epoch, indices = item
        return self.dataset.get_batch(indices, epoch=epoch)

    def __len__(self) -> int:
        return len(self.dataset)


def make_loader(
    dataset: GeoHATDataset,
    batch_size: int,
    shuffle: bool = True,
    num_workers: int = 0,
    *,
    drop_last: bool = False,
    seed: int | None = None,
    epoch: int = 0,
    pin_memory: bool = False,
    persistent_workers: bool = False,
    prefetch_factor: int | None = None,
    multiprocessing_context: str | None = None,
) -> DataLoader:
    """A DataLoader whose workers each build whole batches with `dataset.get_batch` (no per-sample
    `__getitem__`, no collate). Shuffle order and augmentation depend on (seed, epoch) only."""
    sampler = IndexBatchSampler(len(dataset), batch_size, shuffle=shuffle, drop_last=drop_last,
                                seed=dataset.seed if seed is None else seed, epoch=epoch)
    kwargs: dict[str, Any] = {}
    if num_workers > 0:
        kwargs["persistent_workers"] = persistent_workers
        if prefetch_factor is not None:
            kwargs["prefetch_factor"] = prefetch_factor
        if multiprocessing_context is not None:
            kwargs["multiprocessing_context"] = multiprocessing_context
    return DataLoader(_BatchView(dataset), batch_size=None, sampler=sampler,
                      num_workers=num_workers, pin_memory=pin_memory, **kwargs)
