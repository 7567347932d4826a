"""Inference latency per control step: cached observation encoding vs recomputing it every step.

Run: ``.venv/bin/python bench/bench_inference.py [--configs geohat_cpu_tiny,geohat_paper]
[--batch 1] [--reps 5] [--device cpu] [--dtype float32|bfloat16]``.

One control step = `GeoHATPolicy.predict_action` with the config's DDIM steps (10). Cached (the
policy's default): the ViT, the Fourier encoder, the fusion, every decoder block's
cross-attention keys/values and the state embedding are computed once per control step.
Baseline (same run, same policy, same inputs): `cache=False`, which recomputes all of that at
every denoising step. Both give the same actions (tests/test_policy_geohat.py checks it); the
ratio baseline / cached is the figure. Reps alternate between the two so load drift on a shared
machine hits both alike; the median is reported. Random weights: latency does not depend on
them.
"""

from __future__ import annotations

import os

# Single-threaded figures, comparable across machines: set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402

from geohat_data.policy import GeoHATPolicy, PolicyConfig  # noqa: E402
from geohat_data.training.config import load_train_config  # noqa: E402

STATE_DIM, ARM_DIM, BASE_DIM = 31, 11, 2  # fetch_mshab
CAMERAS = ("head", "wrist")


def make_obs(batch: int, size: int, device: torch.device) -> dict[str, Any]:
    g = torch.Generator().manual_seed(0)
    obs: dict[str, Any] = {"rgb": {}, "pointmap": {}, "pointmap_valid": {}}
    for cam in CAMERAS:
        obs["rgb"][cam] = torch.randint(
            0, 256, (batch, 3, size, size), dtype=torch.uint8, generator=g
        )
        obs["pointmap"][cam] = torch.rand(batch, size, size, 3, generator=g) * 0.6
        obs["pointmap_valid"][cam] = torch.rand(batch, size, size, generator=g) > 0.1
    obs["state"] = torch.rand(batch, STATE_DIM, generator=g) * 2 - 1
    return {
        k: ({c: t.to(device) for c, t in v.items()} if isinstance(v, dict) else v.to(device))
        for k, v in obs.items()
    }


def timed(fn: Callable[[], Any], device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def bench_config(
    name: str, batch: int, reps: int, device: torch.device, dtype: torch.dtype
) -> dict[str, float]:
    cfg = PolicyConfig.from_dict(load_train_config(name)["model"])
    t0 = time.perf_counter()
    torch.manual_seed(0)
    policy = GeoHATPolicy(cfg, STATE_DIM, ARM_DIM, BASE_DIM, CAMERAS, horizon=16).to(device).eval()
    build_s = time.perf_counter() - t0
    obs = make_obs(batch, 126, device)
    autocast = torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32)
    steps = cfg.diffusion.num_inference_steps

    def run(cache: bool) -> None:
        with autocast:
            policy.predict_action(
                obs, generator=torch.Generator(device).manual_seed(0), cache=cache
            )

    def encode_once() -> None:
        with torch.no_grad(), autocast:
            policy.decoder_context(obs)

    for cache in (True, False):  # warm-up: allocator, kernels, first-call costs
        run(cache)
    cached, recompute, encode = [], [], []
    for _ in range(reps):
        cached.append(timed(lambda: run(True), device))
        recompute.append(timed(lambda: run(False), device))
        encode.append(timed(encode_once, device))
    c, r, e = (statistics.median(x) for x in (cached, recompute, encode))
    counts = policy.parameter_counts()
    return {
        "build_s": build_s,
        "params_m": counts["total"] / 1e6,
        "cached_ms": c * 1e3,
        "recompute_ms": r * 1e3,
        "encode_ms": e * 1e3,
        "denoise_step_ms": (c - e) / steps * 1e3,
        "ratio": r / c,
        "steps": steps,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--configs",
        default="geohat_cpu_tiny,geohat_paper",
        help="comma-separated pipelines/train names or paths",
    )
    ap.add_argument("--batch", type=int, default=1, help="observations per control step")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the random-init warning is expected here
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    print(
        f"device {device}, dtype {args.dtype}, torch threads {torch.get_num_threads()}, "
        f"batch {args.batch}, {args.reps} reps (median)"
    )
    header = (
        f"{'config':<18} {'params':>8} {'cached ms':>10} {'recompute ms':>13} {'ratio':>6} "
        f"{'encode ms':>10} {'denoise ms/step':>16}"
    )
    print(header)
    print("-" * len(header))
    for name in args.configs.split(","):
        r = bench_config(name.strip(), args.batch, args.reps, device, dtype)
        print(
            f"{name:<18} {r['params_m']:>7.1f}M {r['cached_ms']:>10.1f} {r['recompute_ms']:>13.1f} "
            f"{r['ratio']:>5.2f}x {r['encode_ms']:>10.1f} {r['denoise_step_ms']:>16.2f}",
            flush=True,
        )
    print(
        "cached = predict_action (encode once + DDIM steps); recompute = cache=False (encode at "
        "every step); ratio = recompute / cached; encode = ViT + Fourier + fusion + K/V + state "
        "embedding once; denoise ms/step = (cached - encode) / steps."
    )


if __name__ == "__main__":
    main()
