"""Training throughput (samples/s) of the tiny GeoHAT config on CPU, against two baselines
measured in the same run.

Run: ``.venv/bin/python bench/bench_train.py [--store PATH] [--episodes 8] [--length 100]
[--batch 64] [--steps 30] [--threads 1] [--workers 0]``.

Without --store a store of synthetic episodes (two 128 px RGB-D cameras, the Fetch embodiment)
is written first. Rows, all with the same Lightning module, optimizer, EMA and batch size:

- GeoHAT loader: what `geohat-data train` runs, one `GeoHATDataset.get_batch` per batch (random
  126 px crops, normalized windows) through `GeoHATDataModule`.
- per-sample loader (baseline 1): the same Trainer fed by a plain DataLoader over
  `dataset[i]` with torch's default collate, the usual PyTorch pattern.
- compute bound (baseline 2): a bare PyTorch loop (forward, backward, AdamW, EMA step) on one
  batch fetched beforehand: no loader, no Lightning. train / compute = the loop's efficiency.
"""

from __future__ import annotations

import os

# Comparable figures across machines: thread count fixed before numpy / torch are imported.
_THREADS = os.environ.get("BENCH_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", _THREADS)
os.environ.setdefault("MKL_NUM_THREADS", _THREADS)

import argparse  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402
from geohat_data.training.checkpoint import build_policy  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}
CONFIG = "geohat_cpu_tiny"


def build_store(path: Path, episodes: int, length: int) -> None:
    emb = Embodiment.load("fetch_mshab")
    with EpisodeWriter(
        path, embodiment=emb, cameras=CAMERAS, task="bench", source="synthetic"
    ) as w:
        for i in range(episodes):
            w.append(synthetic_episode(emb, length, seed=i))


def _meta(store: Path, batch: int) -> tuple[Any, Any]:
    """The run description train() builds (RunMeta), and the data module."""
    from geohat_data.training.config import TrainingConfig, load_train_config
    from geohat_data.training.datamodule import GeoHATDataModule
    from geohat_data.training.train import run_meta

    cfg = load_train_config(CONFIG, {"training.batch_size": batch, "training.val_fraction": 0.0})
    training = TrainingConfig.from_dict(cfg["training"])
    dm = GeoHATDataModule.from_config(store, training, cache="ram", num_workers=0)
    dm.setup("fit")
    return run_meta(dm, cfg, CONFIG, training, [store]), dm


def fit_samples_per_s(
    meta: Any, loader: DataLoader | None, dm: Any, steps: int, batch: int
) -> float:
    """Samples/s of Trainer.fit over `steps` steps (the first step left out)."""
    import lightning.pytorch as pl

    from geohat_data.training.module import GeoHATLitModule
    from geohat_data.training.train import RunMonitor

    torch.manual_seed(0)
    module = GeoHATLitModule(meta)
    monitor = RunMonitor.make(batch)
    trainer = pl.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=steps,
        max_epochs=-1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[monitor],
        num_sanity_val_steps=0,
        limit_val_batches=0,
        use_distributed_sampler=False,
        log_every_n_steps=1,
    )
    if loader is None:
        trainer.fit(module, datamodule=dm)
    else:
        trainer.fit(module, train_dataloaders=loader)
    return float(monitor.samples_per_s(1))


def compute_bound_samples_per_s(meta: dict[str, Any], dm: Any, steps: int, batch: int) -> float:
    from geohat_data.training.module import GeoHATLitModule

    torch.manual_seed(0)
    module = GeoHATLitModule(meta)
    policy = module.policy
    opt = torch.optim.AdamW(module.trainable, lr=1e-4, weight_decay=1e-6)
    data = dm.train_set.get_batch(np.arange(batch) % len(dm.train_set))

    def step() -> None:
        loss = policy.compute_loss(data)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        module.ema.step(module.trainable)

    step()
    t = time.perf_counter()
    for _ in range(steps - 1):
        step()
    return (steps - 1) * batch / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None, help="Existing store (default: synthetic).")
    ap.add_argument("--out", type=Path, default=None, help="Where to write the synthetic store.")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--workers", type=int, default=0, help="Loader worker processes.")
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")

    tmp = tempfile.TemporaryDirectory()
    store = args.store
    if store is None:
        store = (args.out or Path(tmp.name)) / "bench_train.zarr"
        if not store.exists():
            build_store(store, args.episodes, args.length)
    meta, dm = _meta(store, args.batch)
    dm.num_workers = args.workers
    n = len(dm.train_set)
    print(
        f"store: {store} ({n} training samples); config {CONFIG}; batch {args.batch}; "
        f"{args.steps} steps per row; torch threads {torch.get_num_threads()}; "
        f"loader workers {args.workers}"
    )
    counts = build_policy(meta).parameter_counts()
    print(f"parameters: {counts['total']:,} ({counts['trainable']:,} trainable)")

    geo = fit_samples_per_s(meta, None, dm, args.steps, args.batch)
    per_sample = DataLoader(
        dm.train_set,
        batch_size=args.batch,
        shuffle=True,
        drop_last=True,
        num_workers=args.workers,
        persistent_workers=args.workers > 0,
    )
    base = fit_samples_per_s(meta, per_sample, dm, args.steps, args.batch)
    compute = compute_bound_samples_per_s(meta, dm, args.steps, args.batch)

    print()
    print(f"{'row':<42} | {'samples/s':>9} | {'ratio':>22}")
    print("-" * 80)
    print(f"{'GeoHAT loader (geohat-data train)':<42} | {geo:>9.1f} | {'':>22}")
    print(
        f"{'per-sample loader + default collate':<42} | {base:>9.1f} | "
        f"{f'GeoHAT / this = {geo / base:.2f}x':>22}"
    )
    print(
        f"{'compute bound (bare loop, one batch)':<42} | {compute:>9.1f} | "
        f"{f'GeoHAT / this = {geo / compute:.2f}':>22}"
    )
    print(
        "\nratio > 1 against the per-sample loader: the batched path pays off; against the "
        "compute bound: the share of the model's own speed that training reaches."
    )


if __name__ == "__main__":
    main()
