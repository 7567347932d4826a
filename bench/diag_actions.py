"""Open-loop check of a checkpoint on held-out demonstration windows: does it predict the demo's
actions, the gripper's closing in particular?

Run: ``OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python bench/diag_actions.py CKPT
[--raw] [--store PATH] [--seed 0]``.

On the validation episodes of the checkpoint's own split (same val_fraction / split seed,
centre crop), every window (observation at t, actions t..t+H) is predicted with DDIM from a
fixed noise seed, EMA weights unless --raw. Printed:

- the gripper dimension's normalizer (min / max; absolute dim: -1 closed, +1 open) and the
  action normalizer of every dim;
- action MSE in normalized units over the executed steps (n_action_steps), per dimension group,
  before and after the demo's first close;
- the gripper: sign agreement over the executed steps (all windows / the 16 windows before the
  demo's close), and for windows whose chunk contains the demo's close, the predicted close
  step against the demo's (mean signed error, share predicted at all);
- whether predictions follow the episode: at fixed steps before the demo's close, the executed
  chunk's summed motion per dimension across episodes (where the cube is makes the demos
  differ), predicted against demonstrated: R^2 (0: no better than one motion for every
  episode, as a policy blind to the cube would predict) and the correlation.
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
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    from geohat_data.training.checkpoint import load_policy

    pol = load_policy(args.checkpoint, device="cpu", use_ema=not args.raw)
    ds = pol.validation_dataset(args.store)
    names = pol.embodiment.action_names
    g_dim = names.index("gripper")
    an = pol.action_normalization.action
    arm_dims = pol.action_normalization.arm_dims
    g_arm = arm_dims.index(g_dim)
    print(
        f"{args.checkpoint} step {pol.global_step} ({'raw' if args.raw else 'EMA'} weights); "
        f"val: {ds.num_episodes} episodes, {len(ds)} windows"
    )
    print("action normalizer (min .. max):")
    for i, n in enumerate(names):
        kind = pol.embodiment.action_kinds[i]
        print(f"  {i:>2} {n:<14} {kind:<9} {an.min[i]:+.3f} .. {an.max[i]:+.3f}")

    n_exec = pol.n_action_steps
    H = pol.horizon
    preds, demo_arm, demo_base, steps, eps, pads = [], [], [], [], [], []
    gen = torch.Generator().manual_seed(args.seed)
    for lo in range(0, len(ds), args.batch):
        b = ds.get_batch(np.arange(lo, min(lo + args.batch, len(ds))))
        with torch.no_grad():
            out = pol.policy.predict_action(b, generator=gen)
        preds.append(torch.cat([out["action_arm"], out["action_base"]], dim=-1).numpy())
        demo_arm.append(b["action_arm"].numpy())
        demo_base.append(b["action_base"].numpy())
        steps.append(b["step"].numpy())
        eps.append(b["episode"].numpy())
        pads.append(b["is_pad"].numpy())
    pred = np.concatenate(preds)
    demo = np.concatenate([np.concatenate(demo_arm), np.concatenate(demo_base)], axis=-1)
    step, ep, pad = np.concatenate(steps), np.concatenate(eps), np.concatenate(pads)
    # Per episode: the demo's first close (first step whose gripper action is < 0).
    g_col = g_arm  # the gripper's column in [arm | base]
    close_at = {}
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        g = demo[rows, 0, g_col]
        order = np.argsort(step[rows])
        closed = np.flatnonzero(g[order] < 0)
        close_at[int(e)] = int(step[rows][order][closed[0]]) if len(closed) else None
    rel = np.array(
        [
            step[i] - close_at[int(ep[i])] if close_at[int(ep[i])] is not None else 10**6
            for i in range(len(step))
        ]
    )
    exe = ~pad[:, :n_exec]
    sq = (pred[:, :n_exec] - demo[:, :n_exec]) ** 2
    arm_cols = [c for c in range(len(arm_dims)) if c != g_col]
    base_cols = list(range(len(arm_dims), pred.shape[-1]))
    print(f"\naction MSE (normalized) over the {n_exec} executed steps:")
    for label, sel in (
        ("before close", rel < 0),
        ("after close", (rel >= 0) & (rel < 10**6)),
        ("all", np.ones_like(rel, bool)),
    ):
        m = exe & sel[:, None]
        for grp, cols in (("arm joints+body", arm_cols), ("gripper", [g_col]), ("base", base_cols)):
            v = sq[..., cols].mean(-1)[m].mean() if m.any() else float("nan")
            print(f"  {label:<13} {grp:<16} {v:.4f}")
    agree = np.sign(pred[:, :n_exec, g_col]) == np.sign(demo[:, :n_exec, g_col])
    near = (rel >= -H) & (rel < 0)
    print(
        f"\ngripper sign agreement over executed steps: all {agree[exe].mean():.3f}; windows "
        f"starting 1-{H} steps before the demo's close {agree[exe & near[:, None]].mean():.3f}"
    )
    # Windows whose executed part contains the demo's close: predicted close index vs demo's.
    errs, missed = [], 0
    for i in np.flatnonzero((rel < 0) & (rel >= -n_exec)):
        demo_k = -rel[i]
        closed = np.flatnonzero(pred[i, :, g_col] < 0)
        if len(closed):
            errs.append(int(closed[0]) - int(demo_k))
        else:
            missed += 1
    n = len(errs) + missed
    if n:
        print(
            f"windows with the demo's close in their executed steps: {n}; predicted a close in "
            f"the chunk: {len(errs)}/{n}; predicted - demo close step: mean "
            f"{np.mean(errs) if errs else float('nan'):+.2f}, mean |err| "
            f"{np.mean(np.abs(errs)) if errs else float('nan'):.2f}"
        )
    # Gripper profile around the close (mean over episodes of the first predicted value).
    print("\nfirst predicted gripper value vs steps from the demo's close (mean over episodes):")
    for r in range(-10, 8, 2):
        sel = rel == r
        if sel.any():
            print(
                f"  {r:+3d}: pred {pred[sel, 0, g_col].mean():+.2f}  demo "
                f"{demo[sel, 0, g_col].mean():+.2f}"
            )

    print(
        "\ndoes the prediction follow the episode? executed chunk's summed motion across "
        "episodes, at steps before the demo's close (R^2 of predicted vs demo; corr):"
    )
    dims = {names[d]: c for c, d in enumerate(arm_dims) if c != g_col}
    dims.update({names[d]: len(arm_dims) + k for k, d in enumerate(
        pol.action_normalization.base_dims)})  # fmt: skip
    for r in (-60, -40, -20, -10):
        rows = np.flatnonzero(rel == r)
        if len(rows) < 4:
            continue
        dem = np.where(exe[rows, :, None], demo[rows, :n_exec], 0).sum(1)
        prd = np.where(exe[rows, :, None], pred[rows, :n_exec], 0).sum(1)
        cells = []
        for name, c in dims.items():
            d, q = dem[:, c], prd[:, c]
            sst = ((d - d.mean()) ** 2).sum()
            if sst < 1e-9:
                continue
            r2 = 1.0 - ((q - d) ** 2).sum() / sst
            corr = np.corrcoef(d, q)[0, 1] if q.std() > 1e-9 else float("nan")
            cells.append(f"{name} {r2:+.2f}/{corr:+.2f}")
        print(f"  {r:+4d} ({len(rows)} episodes): " + ", ".join(cells))


if __name__ == "__main__":
    main()
