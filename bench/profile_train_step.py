"""Where one CPU training step of a GeoHAT config goes: data, forward / backward per component,
optimizer, EMA, Lightning, validation and checkpoint costs, on one batch size.

Run: ``OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python bench/profile_train_step.py
[--store PATH] [--config geohat_cpu_tiny] [--steps 20] [--set KEY=VALUE ...] [--fit-steps 60]``.
Without --store a synthetic store (two 128 px RGB-D cameras, Fetch) is written first.

Rows (milliseconds per training step, mean over --steps after one warm-up step):
- data: `GeoHATDataset.get_batch` of one random batch (what a loader worker does);
- forward / forward+backward of each component in isolation (its inputs detached): backbone
  (both views), visual projection + Fourier encoder + fusion, decoder (prepare + denoise +
  loss);
- the full step of a bare loop, split into forward, backward, optimizer (AdamW as configured),
  EMA update;
- Lightning: samples/s of `Trainer.fit` (no validation, no checkpoints) against the bare loop;
- validation (what `val_every_steps` costs: `limit_val_batches` loss batches + one DDIM batch)
  and one checkpoint write.
"""

from __future__ import annotations

import os

_THREADS = os.environ.get("BENCH_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", _THREADS)
os.environ.setdefault("MKL_NUM_THREADS", _THREADS)

import argparse  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(int(_THREADS))


def _meta(store: Path, config: str, sets: dict[str, Any]) -> tuple[Any, Any]:
    """The run description train() builds (RunMeta) and the data module, for `config`."""
    from geohat_data.training.config import TrainingConfig, load_train_config
    from geohat_data.training.datamodule import GeoHATDataModule
    from geohat_data.training.train import run_meta

    cfg = load_train_config(config, sets or None)
    training = TrainingConfig.from_dict(cfg["training"])
    dm = GeoHATDataModule.from_config(store, training, cache="ram", num_workers=0)
    dm.setup("fit")
    return run_meta(dm, cfg, config, training, [store]), dm


def _time(fn: Callable[[], Any], steps: int) -> float:
    """Mean ms per call after one warm-up call."""
    fn()
    t = time.perf_counter()
    for _ in range(steps):
        fn()
    return 1000 * (time.perf_counter() - t) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--config", default="geohat_cpu_tiny")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--fit-steps", type=int, default=60, help="Trainer.fit steps (0: skip).")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument(
        "--torch-profile",
        type=Path,
        default=None,
        help="Also write torch.profiler's op table of 5 bare steps here.",
    )
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")

    from geohat_data.training.module import GeoHATLitModule

    tmp = tempfile.TemporaryDirectory()
    store = args.store
    if store is None:
        import bench_train  # noqa: PLC0415 (the synthetic store of the training benchmark)

        store = Path(tmp.name) / "profile.zarr"
        bench_train.build_store(store, 8, 100)
    from geohat_data.training.config import parse_overrides

    meta, dm = _meta(store, args.config, parse_overrides(args.set))
    training = meta.training
    B = int(training.batch_size)
    ds = dm.train_set
    rng = np.random.default_rng(0)
    print(
        f"store {store}: {len(ds)} train samples; config {args.config} {args.set}; batch {B}; "
        f"torch threads {torch.get_num_threads()}"
    )

    torch.manual_seed(0)
    module = GeoHATLitModule(meta)
    policy = module.policy
    counts = policy.parameter_counts()
    print(
        f"parameters: {counts['total']:,} total, {counts['trainable']:,} trainable, "
        f"{len(module.trainable)} tensors"
    )
    rows: list[tuple[str, float]] = []

    # ---------------------------------------------------------------- data
    rows.append(
        (
            "data: get_batch (random crops, windows)",
            _time(lambda: ds.get_batch(rng.integers(0, len(ds), B), epoch=1), args.steps),
        )
    )
    batch = ds.get_batch(rng.integers(0, len(ds), B), epoch=1)

    # ---------------------------------------------------------------- components in isolation
    if hasattr(policy, "_normalized_views"):
        images = policy._normalized_views(batch)
    else:  # the code before the per-view normalization (for before / after figures)
        images = policy._normalized_rgb(policy._view_batch(batch, "rgb", 4))

    def backbone(grad: bool) -> None:
        with torch.enable_grad() if grad else torch.no_grad():
            f = policy.backbone(images)
            if grad:
                f.sum().backward()

    rows.append(("fwd backbone (ViT, both views)", _time(lambda: backbone(False), args.steps)))
    rows.append(("fwd+bwd backbone", _time(lambda: backbone(True), args.steps)))
    with torch.no_grad():
        feats = policy.backbone(images)
    pm = policy._view_batch(batch, "pointmap", 4)
    valid = policy._view_batch(batch, "pointmap_valid", 3)

    def geo(grad: bool) -> None:
        x = feats.detach().requires_grad_(grad)
        with torch.enable_grad() if grad else torch.no_grad():
            sem = policy.visual_proj(x)
            g = vr = None
            if policy.fourier is not None:
                g, vr = policy.fourier(pm, valid)
            tok, _ = policy.fusion(sem, g, vr)
            if grad:
                tok.sum().backward()

    rows.append(("fwd visual_proj + fourier + fusion", _time(lambda: geo(False), args.steps)))
    rows.append(("fwd+bwd visual_proj + fourier + fusion", _time(lambda: geo(True), args.steps)))
    if policy.fourier is not None:
        from geohat_data.geometry import patch_statistics

        rows.append(
            (
                "  of which patch_statistics",
                _time(
                    lambda: patch_statistics(
                        pm.float(), valid.bool(), patch_size=policy.cfg.vision.patch_size
                    ),
                    args.steps,
                ),
            )
        )
    with torch.no_grad():
        tokens, key_valid = policy.encode_observation(batch)

    arm0 = batch["action_arm"].float()
    base0 = batch["action_base"].float()

    def decoder(grad: bool) -> None:
        tok = tokens.detach().requires_grad_(grad)
        with torch.enable_grad() if grad else torch.no_grad():
            ctx = policy.decoder.prepare(tok, None, batch["state"].float())
            t = policy.diffusion.sample_timesteps(B, tok.device)
            na, nb = torch.randn_like(arm0), torch.randn_like(base0)
            pa, pb = policy.decoder.denoise(
                policy.diffusion.add_noise(arm0, na, t),
                policy.diffusion.add_noise(base0, nb, t),
                t,
                ctx,
            )
            loss = (pa - arm0).pow(2).mean() + (pb - base0).pow(2).mean()
            if grad:
                loss.backward()

    rows.append(
        ("fwd decoder (prepare + denoise + loss)", _time(lambda: decoder(False), args.steps))
    )
    rows.append(("fwd+bwd decoder", _time(lambda: decoder(True), args.steps)))

    # ---------------------------------------------------------------- the bare step, split
    o = training.optimizer
    fused = bool(os.environ.get("PROFILE_FUSED_ADAMW", "1") == "1")
    opt = torch.optim.AdamW(
        module.trainable,
        lr=float(o.lr),
        betas=tuple(o.betas),
        eps=float(o.eps),
        weight_decay=float(o.weight_decay),
        fused=fused or None,
    )
    parts = {"forward": 0.0, "backward": 0.0, "optimizer": 0.0, "ema": 0.0}
    policy.train()
    for i in range(args.steps + 1):
        t0 = time.perf_counter()
        loss = policy.compute_loss(batch)["loss"]
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if module.ema is not None:
            module.ema.step(module.trainable)
        t4 = time.perf_counter()
        if i:  # the first step is the warm-up
            for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                parts[k] += 1000 * dt / args.steps
    bare = sum(parts.values())
    for k, v in parts.items():
        rows.append((f"bare step: {k}", v))
    rows.append(("bare step: total", bare))
    for kind in ("foreach", "fused"):
        try:
            opt2 = torch.optim.AdamW(module.trainable, lr=1e-4, **{kind: True})
            rows.append((f"  optimizer step with {kind}=True", _time(opt2.step, args.steps)))
        except (RuntimeError, TypeError) as exc:  # not supported on this build
            print(f"AdamW {kind}: {exc}")
    if module.ema is not None:
        shadow, params = module.ema.shadow_params, module.trainable

        def foreach_ema() -> None:
            with torch.no_grad():
                torch._foreach_lerp_(shadow, params, 0.01)

        rows.append(("  EMA as one torch._foreach_lerp_", _time(foreach_ema, args.steps)))

    if args.torch_profile is not None:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(5):
                loss = policy.compute_loss(batch)["loss"]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                if module.ema is not None:
                    module.ema.step(module.trainable)
        args.torch_profile.write_text(
            prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=40)
        )
        print(f"torch.profiler table: {args.torch_profile}")

    # ---------------------------------------------------------------- validation, checkpoint
    if dm.val_set is not None:
        module.eval()
        vb = dm.val_set.get_batch(np.arange(min(B, len(dm.val_set))))
        with torch.no_grad():
            gen = torch.Generator().manual_seed(0)
            rows.append(
                (
                    "validation: one loss batch",
                    _time(lambda: policy.compute_loss(vb, generator=gen), 5),
                )
            )
            rows.append(
                (
                    "validation: one DDIM batch (10 steps)",
                    _time(lambda: policy.predict_action(vb, generator=gen), 3),
                )
            )
        module.train()
    ck = Path(tmp.name) / "c.pt"
    rows.append(
        (
            "checkpoint: torch.save of the state dict + EMA",
            _time(
                lambda: torch.save(
                    {"sd": module.state_dict(), "ema": module.checkpoint_payload()}, ck
                ),
                3,
            ),
        )
    )

    # ---------------------------------------------------------------- Lightning
    fit_sps = None
    if args.fit_steps:
        import bench_train  # noqa: PLC0415

        fit_sps = bench_train.fit_samples_per_s(meta, None, dm, args.fit_steps, B)

    print()
    print(f"{'what':<52} | {'ms':>8}")
    print("-" * 64)
    for name, ms in rows:
        print(f"{name:<52} | {ms:>8.1f}")
    print(f"\nbare loop: {1000 * B / bare:.1f} samples/s (one batch reused, no loader)")
    if fit_sps:
        print(
            f"Trainer.fit (loader in process, no validation / checkpoints): {fit_sps:.1f} "
            f"samples/s = {fit_sps / (1000 * B / bare):.2f} of the bare loop"
        )


if __name__ == "__main__":
    main()
