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
        "aux_target":     (K,) float32 in [-1, 1], only with `aux_state`: state entries taken
                          out of "state" (see DatasetConfig), a training-only target,
    }

C is `crop_size` (126 = 9 x 9 DINOv2 patches), H the horizon, cam a camera name. Everything is a
torch tensor; nested dicts collate with torch's default collate.

Randomness (crop offsets, depth perturbations) is a pure function of (seed, epoch, sample
index, camera), never of worker identity or call order, so `dataset[i]` equals row 0 of
`dataset.get_batch([i])`, and a run is reproducible with any number of workers. `make_loader`
advances the epoch on every pass and sends it along with each index batch.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, get_worker_info

from geohat_data.crops import CROP_SIZE, sample_crop_offsets
from geohat_data.embodiment import Embodiment, state_composition
from geohat_data.geometry import MAX_DEPTH_M, POINTMAP_SCALE, perturb_pointmap
from geohat_data.loader import GeoHATLoader
from geohat_data.normalize import (
    ActionNormalizer,
    Normalizer,
    check_poolable,
    pool_stats,
    pooled_stats,
    store_paths,
)
from geohat_data.splits import SPLIT_SEED, VAL_FRACTION
from geohat_data.splits import split_masks as _split_masks
from geohat_data.store import cache as store_cache
from geohat_data.store.reader import DatasetStore, open_store

__all__ = [
    "DatasetConfig",
    "GeoHATDataset",
    "GeoHATLoader",
    "IndexBatchSampler",
    "Normalizer",
    "make_loader",
    "pooled_stats",
]

CAMERA_ARRAYS = ("rgb", "pointmap", "pointmap_valid")


@dataclass(frozen=True)
class DatasetConfig:
    """The loader knobs, declared once: GeoHATDataset, the training data module, the training
    config (its `training` section holds TRAINING_KEYS) and the checkpoint read them from here.

    horizon: action chunk length H. split: "train", "val" or "all"; split by episode, each store
    independently, from `split_seed` (at least one val episode when val_fraction > 0 and there
    are >= 2). crop_size: side of the square crop of the 128 px images (CROP_SIZE). random_crop:
    random crop offset per sample and camera (None: for "train" only), else the centre crop.
    rgb_dtype: "uint8" (0..255) or "float32" (in [0, 1]). depth_noise_sigma_mm,
    depth_dropout_fraction: depth corruptions applied to PointMap and validity together via
    `geometry.perturb_pointmap` (off by default). seed: base seed of crop offsets and
    perturbations. cameras: subset of camera names (None: all of the first store's). cache:
    "ram" loads the split's rows into process memory (inherited by forked workers); "mmap"
    writes whole-store .npy files once under `cache_dir` (default $GEOHAT_CACHE_DIR or
    ~/.cache/geohat_data) and memory-maps them (store/cache.py). aux_state: state names, or
    privileged extras (all their `<extra>_<i>` dims), served as "aux_target" instead of in
    "state": every extra they touch leaves the state whole, so a policy trained on it is given
    only what it observes, and the target (e.g. obj_pose_wrt_base_0..2, the object position)
    trains an auxiliary head.
    """

    horizon: int = 16
    split: Literal["train", "val", "all"] = "train"
    val_fraction: float = VAL_FRACTION
    split_seed: int = SPLIT_SEED
    crop_size: int = CROP_SIZE
    random_crop: bool | None = None
    rgb_dtype: Literal["uint8", "float32"] = "uint8"
    depth_noise_sigma_mm: float = 0.0
    depth_dropout_fraction: float = 0.0
    seed: int = 0
    cameras: tuple[str, ...] | None = None
    cache: Literal["ram", "mmap"] = "ram"
    cache_dir: str | None = None
    aux_state: tuple[str, ...] = ()

    # The knobs a training config's `training` section sets (pipelines/train/*.yaml).
    TRAINING_KEYS = (
        "horizon",
        "crop_size",
        "random_crop",
        "cameras",
        "val_fraction",
        "seed",
        "depth_noise_sigma_mm",
        "depth_dropout_fraction",
        "aux_state",
    )

    def __post_init__(self) -> None:
        if self.split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {self.split!r}")
        if self.rgb_dtype not in ("uint8", "float32"):
            raise ValueError(f"rgb_dtype must be 'uint8' or 'float32', got {self.rgb_dtype!r}")
        if self.cache not in ("ram", "mmap"):
            raise ValueError(f"cache must be 'ram' or 'mmap', got {self.cache!r}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.cameras is not None and not isinstance(self.cameras, tuple):
            object.__setattr__(self, "cameras", tuple(self.cameras))
        if not isinstance(self.aux_state, tuple):
            object.__setattr__(self, "aux_state", tuple(self.aux_state or ()))
        if self.cache_dir is not None and not isinstance(self.cache_dir, str):
            object.__setattr__(self, "cache_dir", str(self.cache_dir))

    def replace(self, **changes: Any) -> DatasetConfig:
        """A copy with `changes` (field names as keyword arguments)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"DatasetConfig has no field(s) {sorted(unknown)}")
        return replace(self, **changes)

    @property
    def crops_randomly(self) -> bool:
        return (self.split == "train") if self.random_crop is None else bool(self.random_crop)

    @classmethod
    def from_training(cls, training: Any, **changes: Any) -> DatasetConfig:
        """The knobs of a training section (a TrainingConfig or its dict) plus `changes`."""
        get = training.get if isinstance(training, dict) else lambda k: getattr(training, k)
        values = {k: get(k) for k in cls.TRAINING_KEYS}
        return cls(**values).replace(**changes)

    def training_values(self) -> dict[str, Any]:
        """The TRAINING_KEYS values (as a training section holds them)."""
        out = {k: getattr(self, k) for k in self.TRAINING_KEYS}
        out["cameras"] = list(self.cameras) if self.cameras is not None else None
        out["aux_state"] = list(self.aux_state)
        return out


def aux_state_columns(
    state_names: Sequence[str], entries: Sequence[str]
) -> tuple[list[int], list[int]]:
    """(target columns, policy-state columns) of a state with these names for `aux_state`
    entries (a state name, or a privileged extra meaning all its dims). Targets must lie in
    privileged extras, and each extra they touch is left out of the policy state whole."""
    names = list(state_names)
    terms, extras = state_composition(names)
    extra_of = {n: e for e in extras for n in names if re.fullmatch(rf"{re.escape(e)}_\d+", n)}
    targets: list[int] = []
    for entry in entries:
        cols = (
            [names.index(entry)]
            if entry in names
            else [i for i, n in enumerate(names) if extra_of.get(n) == entry]
        )
        if not cols:
            raise ValueError(
                f"aux_state entry {entry!r} is neither a state name nor a privileged extra of "
                f"the store's state (extras: {extras}; state terms {terms} cannot be targets)"
            )
        for i in cols:
            if names[i] not in extra_of:
                raise ValueError(
                    f"aux_state entry {entry!r}: {names[i]!r} belongs to a state term, not a "
                    f"privileged extra; only extras can be training-only targets"
                )
            if i in targets:
                raise ValueError(f"aux_state names {names[i]!r} twice")
            targets.append(i)
    dropped = {extra_of[names[i]] for i in targets}
    kept = [i for i, n in enumerate(names) if extra_of.get(n) not in dropped]
    return targets, kept


# -------------------------------------------------------------------------------- helpers
def _tree_map(fn: Callable[[torch.Tensor], torch.Tensor], tree: dict[str, Any]) -> dict[str, Any]:
    return {k: _tree_map(fn, v) if isinstance(v, dict) else fn(v) for k, v in tree.items()}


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


_scratch = threading.local()


def _scratch_u8(shape: tuple[int, ...]) -> torch.Tensor:
    """A per-thread uint8 buffer of `shape`, reused: the float32 RGB path gathers its crops
    here first (a fresh multi-MB buffer a batch would be mapped and faulted in each time)."""
    n = math.prod(shape)
    buf = getattr(_scratch, "u8", None)
    if buf is None or buf.numel() < n:
        buf = _scratch.u8 = torch.empty(n, dtype=torch.uint8)
    return buf[:n].view(shape)


# -------------------------------------------------------------------------------- dataset
class GeoHATDataset(Dataset):
    """Windows (observation at t, actions t..t+H) over the episodes of one split of one or more
    stores of the same embodiment; see the module docstring for the sample layout.

    Args:
        paths: one store or a list of stores (pooled: episode ids are made distinct, statistics
            combined; stores must share the embodiment and PointMap convention).
        config: the loader knobs (DatasetConfig); keyword arguments override its fields, e.g.
            `GeoHATDataset(store, split="val", horizon=8)`.
        progress: show a tqdm bar while loading (None: only when loading takes over 2 s).
        normalizers: normalize with these statistics (a checkpoint's, `normalizers_dict()`
            form, to fine-tune it on other data) instead of the stores' pooled min / max;
            normalized actions are then clipped to [-1, 1], the range the sampler produces.
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        config: DatasetConfig | None = None,
        *,
        progress: bool | None = None,
        normalizers: Mapping[str, Any] | None = None,
        **overrides: Any,
    ) -> None:
        self.config = (config or DatasetConfig()).replace(**overrides)
        cfg = self.config
        self.paths = [p.resolve() for p in store_paths(paths)]
        self.horizon = int(cfg.horizon)
        self.split = cfg.split
        self.val_fraction = float(cfg.val_fraction)
        self.split_seed = int(cfg.split_seed)
        self.crop_size = int(cfg.crop_size)
        self.random_crop = cfg.crops_randomly
        self.rgb_dtype = cfg.rgb_dtype
        self.depth_noise_sigma_mm = float(cfg.depth_noise_sigma_mm)
        self.depth_dropout_fraction = float(cfg.depth_dropout_fraction)
        self.seed = int(cfg.seed)
        self.cache = cfg.cache
        self.cache_dir = (
            Path(cfg.cache_dir) if cfg.cache_dir is not None else store_cache.default_cache_dir()
        )
        self.epoch = 0

        stores = [open_store(p) for p in self.paths]
        check_poolable(stores)
        first = stores[0]
        self.embodiment: Embodiment = first.embodiment
        self.cameras = list(cfg.cameras) if cfg.cameras is not None else first.cameras
        for s in stores:
            missing = [c for c in self.cameras if c not in s.cameras]
            if missing:
                raise ValueError(f"{s.path}: has no camera(s) {missing} (has {s.cameras})")
        sizes = {
            (s.attrs["cameras"][c]["height"], s.attrs["cameras"][c]["width"])
            for s in stores
            for c in self.cameras
        }
        if len(sizes) != 1:
            raise ValueError(f"cameras differ in image size across stores/cameras: {sorted(sizes)}")
        self.image_size: tuple[int, int] = sizes.pop()
        if not 0 < self.crop_size <= min(self.image_size):
            raise ValueError(f"crop_size {self.crop_size} does not fit {self.image_size} images")
        pm_attrs = first.attrs.get("pointmap", {})
        self.pointmap_scale = float(pm_attrs.get("scale", POINTMAP_SCALE))
        self.max_depth_m = float(pm_attrs.get("valid_depth_m", [0.0, MAX_DEPTH_M])[1])

        pooled = pool_stats([s.stats() for s in stores])
        smin = np.asarray(pooled["state"]["min"], dtype=np.float64)
        smax = np.asarray(pooled["state"]["max"], dtype=np.float64)
        stored_names = self.embodiment.state_names
        self.aux_normalizer: Normalizer | None = None
        self._state_columns: list[int] | None = None
        self._aux_columns: list[int] = []
        if cfg.aux_state:
            aux, kept = aux_state_columns(stored_names, cfg.aux_state)
            self._aux_columns, self._state_columns = aux, kept
            self.aux_normalizer = Normalizer(smin[aux], smax[aux], [stored_names[i] for i in aux])
            self.embodiment = self.embodiment.with_state_names([stored_names[i] for i in kept])
            smin, smax = smin[kept], smax[kept]
        self.state_normalizer = Normalizer(smin, smax, self.embodiment.state_names)
        self.action_normalizer = Normalizer(
            pooled["action"]["min"], pooled["action"]["max"], self.embodiment.action_names
        )
        # Given statistics (fine-tuning) may not cover this data's actions: see _finish_lowdim.
        self.clip_actions = normalizers is not None
        if normalizers is not None:
            self._use_normalizers(normalizers)
        self.action_normalization = ActionNormalizer(
            self.action_normalizer, self.embodiment.arm_dims, self.embodiment.base_dims
        )
        self.arm_dims = self.embodiment.arm_dims
        self.base_dims = self.embodiment.base_dims

        self._build_index(stores)
        # PointMaps may be held as their int16 codes (half the memory), turned into values per
        # batch in `_gather_into`.
        self._arrays, self._cache_files, self._code_scales = store_cache.load_arrays(
            stores,
            self._runs,
            self._array_keys(),
            mode=self.cache,
            cache_dir=self.cache_dir,
            progress=progress,
        )
        if self.cache == "mmap":
            self._store_row_offsets = np.cumsum([0] + [b - a for _, a, b in self._runs])
        self._finish_lowdim()

    def _use_normalizers(self, normalizers: Mapping[str, Any]) -> None:
        """Normalize with given statistics (a checkpoint's normalizers_dict, to fine-tune it on
        other data) instead of the stores'; ValueError when their names differ."""
        given = {
            "state": (Normalizer.from_dict(normalizers["state"]), self.state_normalizer),
            "action": (Normalizer.from_dict(normalizers["action"]), self.action_normalizer),
        }
        if self.aux_normalizer is not None or "aux" in normalizers:
            if self.aux_normalizer is None or "aux" not in normalizers:
                raise ValueError(
                    "normalizers: the auxiliary targets differ (given "
                    f"{'aux' in normalizers}, this dataset's aux_state {self.config.aux_state})"
                )
            given["aux"] = (Normalizer.from_dict(normalizers["aux"]), self.aux_normalizer)
        for key, (new, own) in given.items():
            if list(new.names or []) != list(own.names or []):
                raise ValueError(
                    f"normalizers: the given {key} dims {list(new.names or [])[:4]}... differ "
                    f"from this dataset's {list(own.names or [])[:4]}..."
                )
        self.state_normalizer, self.action_normalizer = given["state"][0], given["action"][0]
        if "aux" in given:
            self.aux_normalizer = given["aux"][0]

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
            in_run = (
                (self.episode_store == s)
                & (episode_start_in_store >= a)
                & (episode_start_in_store < b)
            )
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

    def _finish_lowdim(self) -> None:
        # Normalize state and actions once; a window is then a gather plus the pad fill.
        state = np.asarray(self._arrays["state"])
        cols = self._state_columns
        self._state_n = self.state_normalizer.normalize(state if cols is None else state[:, cols])
        self._aux_n = (
            None
            if self.aux_normalizer is None
            else self.aux_normalizer.normalize(state[:, self._aux_columns])
        )
        self._action_n = self.action_normalizer.normalize(np.asarray(self._arrays["action"]))
        if self.clip_actions:
            # The sampler clips its actions to [-1, 1]: a target beyond the given statistics'
            # range (a DAgger label in a state the demonstrations never reach, e.g. reversing
            # the base) is unreachable, and unclipped it costs a loss of several units.
            np.clip(self._action_n, -1.0, 1.0, out=self._action_n)
        self._hold = self.embodiment.hold_mask
        # Padding is defined in raw space (0 = no motion for deltas/velocities, hold the last
        # value for absolute dims); the zero's normalized image is what a padded delta becomes.
        self._pad_zero_n = self.action_normalizer.normalize(
            np.zeros(self.embodiment.action_dim, np.float32)
        )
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
            self._arrays = store_cache.map_cached(self._cache_files)

    # ------------------------------------------------------------------- access
    def __len__(self) -> int:
        return int(self._sample_row.shape[0])

    @property
    def num_episodes(self) -> int:
        """Episodes in this split."""
        return int(self.episode_ids.shape[0])

    @property
    def sample_steps(self) -> np.ndarray:
        """(len(self),) each sample's step within its episode (0: the episode's first frame),
        as a batch's "step" gives it, without loading any sample."""
        return self._sample_step.copy()

    def normalizers_dict(self) -> dict[str, Any]:
        """What a checkpoint needs to normalize inputs and unnormalize outputs."""
        return {
            "state": self.state_normalizer.to_dict(),
            "action": self.action_normalizer.to_dict(),
            "arm_dims": list(self.arm_dims),
            "base_dims": list(self.base_dims),
            "embodiment": self.embodiment.to_attrs(),
            **({"aux": self.aux_normalizer.to_dict()} if self.aux_normalizer is not None else {}),
        }

    @property
    def aux_dim(self) -> int:
        """Size K of "aux_target" (0 without `aux_state`)."""
        return len(self._aux_columns)

    def episode_source(self, episode: int) -> tuple[Path, int]:
        """(store path, episode index within that store) of a global episode id."""
        return self.paths[int(self.episode_store[episode])], int(self.episode_local[episode])

    def set_epoch(self, epoch: int) -> None:
        """Epoch mixed into the augmentation randomness of `__getitem__` (as DistributedSampler
        does); `make_loader` passes its own epoch with every batch instead."""
        self.epoch = int(epoch)

    def unnormalize_action(
        self, arm: np.ndarray | torch.Tensor, base: np.ndarray | torch.Tensor
    ) -> np.ndarray | torch.Tensor:
        """Policy outputs (..., len(arm_dims)) and (..., len(base_dims)) in [-1, 1] -> the full raw
        action (..., A) with each subspace back at its dims (numpy or torch)."""
        return self.action_normalization.unnormalize(arm, base)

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

    def _gather_into(
        self,
        key: str,
        src: np.ndarray,
        rows: np.ndarray,
        top: np.ndarray,
        left: np.ndarray,
        out: torch.Tensor,
    ) -> None:
        if not len(rows):
            return
        if not src.flags.c_contiguous:
            raise RuntimeError(f"{key}: source array must be C-contiguous")
        inner, strides, n_starts = self._crop_geometry(key, src.shape[0])
        frame = int(np.prod(src.shape[1:]))
        flat = torch.from_numpy(src).reshape(-1)
        view = flat.as_strided((n_starts, *inner), (1, *strides))
        first = torch.from_numpy(rows * frame + self._start_offset(key, top, left))
        scale = self._code_scales.get(key)
        if scale is None:
            torch.index_select(view, 0, first, out=out.view(len(rows), *inner))
            return
        codes = torch.index_select(view, 0, first)
        # numpy's float32 division, the decoder's own, so values match a float32-held array
        # bit for bit (torch divides by a scalar through its reciprocal).
        np.divide(codes.numpy(), scale, out=out.view(len(rows), *inner).numpy())

    def _gather(
        self, key: str, rows: np.ndarray, top: np.ndarray, left: np.ndarray, out: torch.Tensor
    ) -> torch.Tensor:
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
                self._gather_into(
                    key, arr, rows[sel] - self._store_row_offsets[i], top[sel], left[sel], part
                )
                out.index_copy_(0, torch.from_numpy(sel), part)
        return out

    def batch_layout(self, batch_size: int) -> dict[str, Any]:
        """{key: (shape, torch dtype)} of a `get_batch` result of `batch_size` samples, nested as
        the batch is (per-camera dicts under "rgb", "pointmap", "pointmap_valid"): what a
        preallocated `out` must hold."""
        b, c, h = int(batch_size), self.crop_size, self.horizon
        rgb = torch.float32 if self.rgb_dtype == "float32" else torch.uint8
        aux = {"aux_target": ((b, self.aux_dim), torch.float32)} if self.aux_dim else {}
        return {
            "rgb": {cam: ((b, 3, c, c), rgb) for cam in self.cameras},
            "pointmap": {cam: ((b, c, c, 3), torch.float32) for cam in self.cameras},
            "pointmap_valid": {cam: ((b, c, c), torch.bool) for cam in self.cameras},
            "state": ((b, self.embodiment.state_dim), torch.float32),
            "action_arm": ((b, h, len(self.arm_dims)), torch.float32),
            "action_base": ((b, h, len(self.base_dims)), torch.float32),
            "is_pad": ((b, h), torch.bool),
            "episode": ((b,), torch.int64),
            "step": ((b,), torch.int64),
            **aux,
        }

    def get_batch(
        self,
        indices: np.ndarray | Sequence[int],
        epoch: int | None = None,
        *,
        out: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """A whole batch of samples as torch tensors with a leading batch axis: one vectorized
        gather per array (no per-sample Python loop, except for the opt-in perturbations).

        out: preallocated tensors laid out as `batch_layout(n)` for some n >= len(indices) (a
        loader's shared-memory slot); the batch is written into their first len(indices) rows
        and returned as views of them. The values are the same with or without `out`.
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"sample index out of range for a dataset of {n} samples")
        idx = np.where(idx < 0, idx + n, idx)
        epoch = self.epoch if epoch is None else int(epoch)
        rows = self._sample_row[idx]
        ends = self._sample_end[idx]
        c, b = self.crop_size, len(idx)

        def dest(shape: tuple[int, ...], dtype: torch.dtype, *path: str) -> torch.Tensor:
            if out is None:
                return _alloc(shape, dtype)
            t = out
            for key in path:
                t = t[key]
            if t.dtype != dtype or tuple(t.shape[1:]) != shape[1:] or t.shape[0] < b:
                raise ValueError(
                    f"get_batch: out[{'/'.join(path)}] is {tuple(t.shape)} {t.dtype}, "
                    f"needs {shape} {dtype}"
                )
            return t[:b]

        def put(value: np.ndarray, dtype: torch.dtype, *path: str) -> torch.Tensor:
            if out is None:
                return torch.from_numpy(np.ascontiguousarray(value))
            t = dest(value.shape, dtype, *path)
            t.numpy()[...] = value
            return t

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
        for ci, cam in enumerate(self.cameras):
            top, left = sample_crop_offsets(
                self.image_size,
                self.crop_size,
                idx,
                random=self.random_crop,
                seed=self.seed,
                epoch=epoch,
                camera=ci,
            )
            if self.rgb_dtype == "float32":
                im8 = self._gather(f"{cam}/rgb", rows, top, left, _scratch_u8((b, 3, c, c)))
                # x / 255 in float32, as torch.div(im8, 255.0) computes it (the same bits), but
                # converting first and dividing in place runs vectorized: 2x faster
                im = dest((b, 3, c, c), torch.float32, "rgb", cam).copy_(im8).div_(255.0)
            else:
                im = self._gather(
                    f"{cam}/rgb", rows, top, left, dest((b, 3, c, c), torch.uint8, "rgb", cam)
                )
            p = self._gather(
                f"{cam}/pointmap",
                rows,
                top,
                left,
                dest((b, c, c, 3), torch.float32, "pointmap", cam),
            )
            v = self._gather(
                f"{cam}/pointmap_valid",
                rows,
                top,
                left,
                dest((b, c, c), torch.bool, "pointmap_valid", cam),
            )
            if perturb:
                self._perturb(p.numpy(), v.numpy(), idx, epoch, ci)
            rgb[cam], pm[cam], valid[cam] = im, p, v

        batch = {
            "rgb": rgb,
            "pointmap": pm,
            "pointmap_valid": valid,
            "state": put(self._state_n[rows], torch.float32, "state"),
            "action_arm": put(act[..., self.arm_dims], torch.float32, "action_arm"),
            "action_base": put(act[..., self.base_dims], torch.float32, "action_base"),
            "is_pad": put(is_pad, torch.bool, "is_pad"),
            "episode": put(self._sample_episode[idx], torch.int64, "episode"),
            "step": put(self._sample_step[idx], torch.int64, "step"),
        }
        if self._aux_n is not None:
            batch["aux_target"] = put(self._aux_n[rows], torch.float32, "aux_target")
        return batch

    def _perturb(
        self, pm: np.ndarray, valid: np.ndarray, idx: np.ndarray, epoch: int, cam: int
    ) -> None:
        """Corrupt a batch's PointMaps and validity in place."""
        # One generator per sample (not per batch) so a sample's corruption does not depend on
        # which batch it landed in; the dropout regions are drawn per frame anyway.
        for b, i in enumerate(idx.tolist()):
            rng = np.random.default_rng([self.seed, epoch, i, cam, 0xD0])
            pm[b], valid[b] = perturb_pointmap(
                pm[b],
                valid[b],
                rng=rng,
                noise_sigma_mm=self.depth_noise_sigma_mm,
                dropout_fraction=self.depth_dropout_fraction,
                scale=self.pointmap_scale,
                max_depth_m=self.max_depth_m,
            )

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _tree_map(lambda t: t[0], self.get_batch(np.array([index]), epoch=self.epoch))

    def __repr__(self) -> str:
        return (
            f"GeoHATDataset(split={self.split!r}, samples={len(self)}, "
            f"episodes={self.num_episodes}, stores={len(self.paths)}, horizon={self.horizon}, "
            f"cameras={self.cameras}, cache={self.cache!r})"
        )


# -------------------------------------------------------------------------------- loading
class IndexBatchSampler(Sampler):
    """Yields (epoch, index array) per batch; the epoch advances on each pass and travels with
    the indices, so workers (persistent or not) draw the augmentation of the right epoch."""

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        *,
        shuffle: bool = True,
        drop_last: bool = False,
        seed: int = 0,
        epoch: int = 0,
    ) -> None:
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
            yield epoch, order[b * self.batch_size : (b + 1) * self.batch_size]


class BatchView(Dataset):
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
    main_builds: bool | None = None,
) -> GeoHATLoader:
    """A loader of whole batches built by `dataset.get_batch` (no per-sample `__getitem__`, no
    collate): in this process, or in `num_workers` processes writing into shared-memory batch
    slots (geohat_data/loader.py). Shuffle order and augmentation depend on (seed, epoch) only."""
    sampler = IndexBatchSampler(
        len(dataset),
        batch_size,
        shuffle=shuffle,
        drop_last=drop_last,
        seed=dataset.seed if seed is None else seed,
        epoch=epoch,
    )
    return GeoHATLoader(
        dataset,
        sampler,
        num_workers=num_workers,
        pin_memory=pin_memory,
        persistent_workers=persistent_workers,
        prefetch_factor=prefetch_factor,
        multiprocessing_context=multiprocessing_context,
        main_builds=main_builds,
    )
