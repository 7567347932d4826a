"""Can an encoder read the object's place from an episode's first frames at all? A perception
probe: a fresh GeoHAT encoder and auxiliary head trained on the auxiliary loss alone, on the
first frames of a run's training episodes, scored on the same steps of its held-out ones.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/probe_aux_first_frames.py CKPT
[--config geohat_cpu_fast] [--set model.vision.patch_size=14 ...] [--max-step 20]
[--steps 1500] [--batch 32] [--lr 1e-3]``.

CKPT names the run whose store (or `--store`: e.g. a larger collection of the same task), split,
cameras, crop and auxiliary targets are used (e.g. E44's checkpoint: the cube position in the
base frame); its weights are not. The model comes from
`--config` and `--set` (as `geohat-data train` takes them), so two rows differ in the encoder
alone (patch size, depth, width) and not in data or steps. No decoder loss and no rollouts:
minutes per row. Printed: the held-out RMSE per target at steps 0, 5, 10 (and the steps'
spread, what a head blind to the images would score), the training loss, the wall and CPU
seconds.
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--config", default="geohat_cpu_fast")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--max-step", type=int, default=20, help="train on episode steps below this")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    import torch

    from geohat_data.policy.config import PolicyConfig
    from geohat_data.policy.geohat import GeoHATPolicy
    from geohat_data.training.checkpoint import load_policy
    from geohat_data.training.config import load_train_config, parse_overrides

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    run = load_policy(args.checkpoint, device="cpu")
    if run.aux_normalizer is None:
        raise SystemExit(f"{args.checkpoint}: trained without auxiliary targets (aux_state)")
    model_cfg = PolicyConfig.from_dict(
        load_train_config(args.config, parse_overrides(args.set))["model"]
    )
    meta = run.run
    policy = GeoHATPolicy(
        model_cfg, meta.state_dim, meta.arm_dim, meta.base_dim,
        camera_names=tuple(meta.camera_names), horizon=meta.horizon, aux_dim=meta.aux_dim,
    )  # fmt: skip
    train = run.validation_dataset(args.store, split="train")
    val = run.validation_dataset(args.store)
    # The targets come normalized by the store's own statistics (another store than the run's
    # has other ones): read the errors back with the same.
    norm = val.aux_normalizer
    pool = np.flatnonzero(train.sample_steps < args.max_step)
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)
    policy.train()
    t0, c0 = time.perf_counter(), time.process_time()
    losses = []
    for step in range(args.steps):
        batch = train.get_batch(rng.choice(pool, args.batch))
        lr = args.lr * min(1.0, (step + 1) / 100)  # 100-step warm-up, then flat
        for group in opt.param_groups:
            group["lr"] = lr
        loss = (policy.predict_aux(batch).float() - batch["aux_target"].float()).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    policy.eval()
    names = norm.names or [str(j) for j in range(meta.aux_dim)]
    print(
        f"{args.config} {' '.join(args.set)}: {args.steps} steps x {args.batch} on "
        f"{len(pool)} frames (steps < {args.max_step}) of {train.num_episodes} episodes; "
        f"final loss {np.mean(losses[-50:]):.5f}; {wall:.0f} s wall, {cpu:.0f} s CPU"
    )
    for k in (0, 5, 10):
        idx = np.flatnonzero(val.sample_steps == k)
        if not len(idx):
            continue
        with torch.no_grad():
            batch = val.get_batch(idx)
            pred = norm.unnormalize(policy.predict_aux(batch).float().numpy())
        true = norm.unnormalize(batch["aux_target"].numpy())
        rmse = np.sqrt(np.mean((pred - true) ** 2, axis=0))
        spread = np.sqrt(np.mean((true - true.mean(axis=0)) ** 2, axis=0))
        cols = ", ".join(
            f"{n} {v:.3f} (blind {b:.3f})" for n, v, b in zip(names, rmse, spread, strict=True)
        )
        print(f"held out, step {k} ({len(idx)} frames): RMSE {cols}")


if __name__ == "__main__":
    main()
