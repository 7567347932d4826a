"""The LightningDataModule of GeoHAT training: train / val GeoHATDatasets split by episode, served
as whole batches by `GeoHATDataset.get_batch` (in worker processes writing shared-memory batch
slots: geohat_data/loader.py).

The shuffle order and the augmentation are a function of (seed, epoch) only, so every rank of a
multi-GPU run computes the same batch order and takes its own share of the batches (Lightning's
DistributedSampler is switched off for this loader: it would split samples, not batches).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import Sampler

from geohat_data.dataset import DatasetConfig, GeoHATDataset, IndexBatchSampler
from geohat_data.loader import GeoHATLoader
from geohat_data.store.reader import open_store

# "auto" keeps the split in process memory while it takes at most this share of the machine's
# RAM; larger datasets (or several ranks on one host) memory-map a disk cache shared by all
# processes instead.
_RAM_CACHE_MAX_FRACTION = 0.25


class RankBatchSampler(Sampler):
    """IndexBatchSampler's batches, batch b going to rank b % world_size; every rank gets the
    same number of batches (the remainder is dropped), so collective ops stay in step."""

    def __init__(
        self,
        num_samples: int,
        batch_size: int,
        *,
        rank: int = 0,
        world_size: int = 1,
        **kwargs: Any,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world size {world_size}")
        self.batches = IndexBatchSampler(num_samples, batch_size, **kwargs)
        self.rank = int(rank)
        self.world_size = int(world_size)

    @property
    def batch_size(self) -> int:
        return self.batches.batch_size

    def set_epoch(self, epoch: int) -> None:
        self.batches.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.batches) // self.world_size

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        last = len(self) * self.world_size
        for b, item in enumerate(self.batches):
            if b >= last:
                break
            if b % self.world_size == self.rank:
                yield item


def dataset_bytes(paths: Sequence[str | Path], cameras: Sequence[str] | None = None) -> int:
    """Bytes the committed rows of these stores take in memory (every array GeoHATDataset loads,
    PointMaps as their codes where it holds those: `store.cache.code_scales`)."""
    from geohat_data.store.cache import code_scales, held_dtype

    stores = [open_store(p) for p in paths]
    total = 0
    for store in stores:
        cams = list(cameras) if cameras is not None else store.cameras
        keys = [f"{c}/{a}" for c in cams for a in ("rgb", "pointmap", "pointmap_valid")]
        coded = code_scales(stores, keys)
        for key in [*keys, "state", "action"]:
            arr = store.arrays[key]
            itemsize = held_dtype(store, key, key in coded).itemsize
            total += store.num_steps * int(np.prod(arr.shape[1:])) * itemsize
    return total


def choose_cache(
    paths: Sequence[str | Path], cameras: Sequence[str] | None = None, world_size: int = 1
) -> Literal["ram", "mmap"]:
    """'ram' while one copy per local process fits in a quarter of the RAM, else 'mmap'."""
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return "mmap"
    need = dataset_bytes(paths, cameras) * max(1, world_size)
    return "ram" if need <= _RAM_CACHE_MAX_FRACTION * ram else "mmap"


class GeoHATDataModule(pl.LightningDataModule):
    """Train and validation GeoHATDatasets over `dataset_paths` (pooled; split by episode).

    The train split uses random 126 px crops (`random_crop`), the validation split the centre
    crop. Both share the normalization of the pooled store statistics. `setup` is idempotent, so
    the datasets can be built before `Trainer.fit` (the LightningModule needs their dimensions
    and normalizers) and are not loaded twice.
    """

    def __init__(
        self,
        dataset_paths: str | Path | Sequence[str | Path],
        data: DatasetConfig | None = None,
        *,
        batch_size: int = 64,
        val_batch_size: int | None = None,
        num_workers: int = 1,
        cache: Literal["auto", "ram", "mmap"] = "auto",
        progress: bool | None = None,
        normalizers: Mapping[str, Any] | None = None,
        **data_overrides: Any,
    ) -> None:
        """`data`: the loader knobs (DatasetConfig; keyword arguments override its fields, e.g.
        horizon=8); the train split crops randomly unless data.random_crop is False, the
        validation split always takes the centre crop. cache "auto": `choose_cache`.
        normalizers: fixed statistics (a checkpoint's, to fine-tune it) instead of the stores'."""
        super().__init__()
        paths = [dataset_paths] if isinstance(dataset_paths, (str, Path)) else list(dataset_paths)
        if not paths:
            raise ValueError("GeoHATDataModule: no dataset paths given")
        self.dataset_paths = [Path(p) for p in paths]
        self.data = (data or DatasetConfig(random_crop=True)).replace(**data_overrides)
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.cache = cache
        self.progress = progress
        self.normalizers = normalizers
        self.train_set: GeoHATDataset | None = None
        self.val_set: GeoHATDataset | None = None
        self._loaders: list[GeoHATLoader] = []

    @property
    def val_fraction(self) -> float:
        return self.data.val_fraction

    @property
    def split_seed(self) -> int:
        return self.data.split_seed

    @classmethod
    def from_config(
        cls,
        dataset_paths: str | Path | Sequence[str | Path],
        training: Any,
        **overrides: Any,
    ) -> GeoHATDataModule:
        """From a training section (`training.config.TrainingConfig`, or its dict): its loader
        knobs, batch size and workers; `overrides` (not None) replace any of them."""
        from geohat_data.training.config import TrainingConfig

        section = (
            training if isinstance(training, TrainingConfig) else TrainingConfig.from_dict(training)
        )
        kwargs: dict[str, Any] = {
            "batch_size": section.batch_size,
            "num_workers": section.num_workers,
        }
        kwargs.update({k: v for k, v in overrides.items() if v is not None})
        return cls(dataset_paths, section.data, **kwargs)

    # ------------------------------------------------------------------------ datasets
    def _world_size(self) -> int:
        trainer = getattr(self, "trainer", None)
        return int(trainer.world_size) if trainer is not None else 1

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        cache = self.cache
        if cache == "auto":
            cache = choose_cache(
                self.dataset_paths, self.data.cameras, world_size=self._world_size()
            )
        data = self.data.replace(cache=cache)
        self.train_set = GeoHATDataset(
            self.dataset_paths,
            data.replace(split="train", random_crop=data.random_crop is not False),
            progress=self.progress,
            normalizers=self.normalizers,
        )
        if len(self.train_set) == 0:
            raise ValueError(
                f"{', '.join(map(str, self.dataset_paths))}: no training samples "
                f"({self.train_set.num_episodes} training episodes)"
            )
        if data.val_fraction > 0:
            val = GeoHATDataset(
                self.dataset_paths,
                data.replace(
                    split="val",
                    random_crop=False,
                    depth_noise_sigma_mm=0.0,
                    depth_dropout_fraction=0.0,
                ),
                progress=self.progress,
                normalizers=self.normalizers,
            )
            self.val_set = val if len(val) else None
        self.resolved_cache = cache

    @property
    def has_val(self) -> bool:
        return self.val_set is not None

    def _require(self) -> GeoHATDataset:
        if self.train_set is None:
            self.setup("fit")
        assert self.train_set is not None
        return self.train_set

    @property
    def state_dim(self) -> int:
        return self._require().embodiment.state_dim

    @property
    def arm_dim(self) -> int:
        return len(self._require().arm_dims)

    @property
    def base_dim(self) -> int:
        return len(self._require().base_dims)

    @property
    def camera_names(self) -> list[str]:
        return list(self._require().cameras)

    def normalizers_dict(self) -> dict[str, Any]:
        return self._require().normalizers_dict()

    def dataset_summary(self) -> list[dict[str, Any]]:
        """Per store: path, task, episode and step counts and the seeds its episodes were
        collected with (so an evaluation can prove its seeds unseen)."""
        out = []
        for p in self.dataset_paths:
            store = open_store(p)
            seeds = sorted({int(m["seed"]) for m in store.all_episode_meta() if "seed" in m})
            out.append(
                {
                    "path": str(Path(p).resolve()),
                    "task": store.attrs.get("task"),
                    "episodes": int(store.num_episodes),
                    "steps": int(store.num_steps),
                    "seeds": seeds,
                }
            )
        return out

    # ------------------------------------------------------------------------ loaders
    def _loader(self, dataset: GeoHATDataset, batch_size: int, shuffle: bool) -> GeoHATLoader:
        trainer = getattr(self, "trainer", None)
        rank = int(trainer.global_rank) if trainer is not None else 0
        world = self._world_size()
        # drop_last keeps every training batch full; a dataset smaller than one batch per rank
        # still yields one (partial) batch instead of none.
        drop_last = shuffle and len(dataset) >= batch_size * world
        sampler = RankBatchSampler(
            len(dataset),
            batch_size,
            rank=rank,
            world_size=world,
            shuffle=shuffle,
            drop_last=drop_last,
            seed=dataset.seed,
        )
        if len(sampler) == 0:
            # fewer batches than ranks: every rank reads the first one rather than none
            sampler = RankBatchSampler(len(dataset), batch_size, shuffle=shuffle, seed=dataset.seed)
        accelerator = getattr(getattr(trainer, "accelerator", None), "__class__", type(None))
        pin = torch.cuda.is_available() and "CUDA" in accelerator.__name__
        loader = GeoHATLoader(
            dataset,
            sampler,
            num_workers=self.num_workers,
            pin_memory=pin,
            persistent_workers=self.num_workers > 0,
        )
        self._loaders.append(loader)
        return loader

    def teardown(self, stage: str | None = None) -> None:
        """Stop the persistent loader workers once the Trainer is done with them: left for the
        garbage collector, they would outlive `fit` (and the process would wait on them at exit)."""
        for loader in self._loaders:
            loader.close()
        self._loaders.clear()

    def train_dataloader(self) -> GeoHATLoader:
        return self._loader(self._require(), self.batch_size, shuffle=True)

    def val_dataloader(self) -> GeoHATLoader | list:
        self._require()
        if self.val_set is None:
            return []
        return self._loader(self.val_set, self.val_batch_size, shuffle=False)
