"""How well a checkpoint's auxiliary head locates its targets on held-out demonstrations, in the
targets' own units (meters for a position).

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/diag_aux.py CKPT [--raw] [--store PATH]
[--at-steps 0,2,5,10] [--split train]``.

On the validation episodes of the checkpoint's own split (same val_fraction / split seed,
centre crop, EMA weights unless --raw; `--split train`: the episodes it trained on, to tell an
error it did not fit from one it did not generalize), every frame's prediction is
unnormalized with the stored target normalizer and compared with the recorded target.
Printed per target: the RMSE and the median absolute error over all frames, per fifth of the
episode (the cube is far in the first fifth, in the gripper in the last), and the RMSE of
always predicting the validation mean (what a head blind to the images would reach). With
--at-steps, also the RMSE over the frames at those episode steps (step 0: the start state,
before the robot moved) beside that of always predicting the mean of those frames.
"""

from __future__ import annotations

import argparse
import logging
import warnings
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--raw", action="store_true")
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--at-steps", default="", help="comma-separated episode steps, e.g. 0,2,5,10")
    ap.add_argument(
        "--split",
        choices=("val", "train"),
        default="val",
        help="the run's held-out episodes (default) or those it trained on",
    )
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    from geohat_data.training.checkpoint import load_policy

    pol = load_policy(args.checkpoint, device="cpu", use_ema=not args.raw)
    norm = pol.aux_normalizer
    if norm is None:
        raise SystemExit(f"{args.checkpoint}: trained without auxiliary targets (aux_state)")
    ds = pol.validation_dataset(args.store, split=args.split)
    pred, true, phase, steps = [], [], [], []
    for start in range(0, len(ds), args.batch):
        idx = np.arange(start, min(start + args.batch, len(ds)))
        batch = ds.get_batch(idx)
        with torch.no_grad():
            out = pol.policy.predict_aux(batch)
        pred.append(norm.unnormalize(out.numpy()))
        true.append(norm.unnormalize(batch["aux_target"].numpy()))
        lengths = ds.episode_length[batch["episode"].numpy()]
        phase.append(np.minimum(4, 5 * batch["step"].numpy() // lengths))
        steps.append(batch["step"].numpy())
    p, t, ph = np.concatenate(pred), np.concatenate(true), np.concatenate(phase)
    step = np.concatenate(steps)
    err = p - t
    blind = t - t.mean(axis=0)
    print(f"{args.checkpoint}: {ds.num_episodes} {args.split} episodes, {len(ds)} frames")
    header = " | ".join(f"fifth {k + 1}" for k in range(5))
    print(f"{'target':<22} | {'RMSE':>7} | {'median':>7} | {'blind':>7} | {header}")
    names = norm.names or [str(j) for j in range(err.shape[1])]
    for j, name in enumerate(names):
        fifths = " | ".join(f"{np.sqrt(np.mean(err[ph == k, j] ** 2)):>7.3f}" for k in range(5))
        print(
            f"{name:<22} | {np.sqrt(np.mean(err[:, j] ** 2)):>7.3f} | "
            f"{np.median(np.abs(err[:, j])):>7.3f} | {np.sqrt(np.mean(blind[:, j] ** 2)):>7.3f}"
            f" | {fifths}"
        )
    dist = np.linalg.norm(err[:, :3], axis=1) if err.shape[1] >= 3 else np.abs(err[:, 0])
    print(f"error norm of the first {min(3, err.shape[1])} targets: median {np.median(dist):.3f}")
    for k in [int(x) for x in args.at_steps.split(",") if x.strip()]:
        at = step == k
        if at.any():
            rmse = np.sqrt(np.mean(err[at] ** 2, axis=0))
            # what the step's own mean would score: how much the head knows beyond the prior
            spread = np.sqrt(np.mean((t[at] - t[at].mean(axis=0)) ** 2, axis=0))
            cols = ", ".join(
                f"{n} {v:.3f} (blind {b:.3f})" for n, v, b in zip(names, rmse, spread, strict=True)
            )
            print(f"step {k} ({int(at.sum())} frames): RMSE {cols}")


if __name__ == "__main__":
    main()
