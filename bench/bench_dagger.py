"""A DAgger round on top of a `bench_end_to_end.py` run: the latest policy drives, the scripted
expert labels, the policy is fine-tuned on the demonstrations plus every round's labelled
episodes, and the result is evaluated like the end-to-end bench. Run by hand, not in CI.

Run: ``PYTHONPATH=. OMP_NUM_THREADS=1 .venv/bin/python bench/bench_dagger.py --workdir W
--dagger-episodes 150 --steps 5000 [--beta 0] [--lr 5e-4] [the end-to-end run's --set,
--expert-set, --privileged-extra, --batch-size, --train-devices] [--episodes 50 --runs 3]
[--round N]`` where W is a finished ``bench_end_to_end.py --variants geohat --workdir W`` run.

Round N (default 1; each step resumable: rerunning with the same arguments reuses what is done):
1. `collect` with the driver (`--dagger-policy`) W/train_geohat/checkpoints/last.ckpt for round
   1, W/train_dagger_r{N-1}/checkpoints/last.ckpt after: --dagger-episodes episodes from seed
   --seed-start (default 5,000,000 + (N - 1) x 100,000: disjoint from the demonstrations' 0..
   and the evaluation's 10,000,000..) into W/dagger_rN.zarr, every episode kept, the expert's
   action recorded at every state.
2. `train --init-from` that checkpoint on W's demonstrations plus W/dagger_r1..rN.zarr for
   --steps steps (a fresh warmup + cosine schedule peaking at --lr; DDP with --train-devices)
   into W/train_dagger_rN.
3. `evaluate` it on --runs x --episodes unseen seeds (from 10,000,000, the end-to-end bench's).

Prints the driver's success on the DAgger seeds, the fine-tuning's steps, the training
minutes of every round so far and their sum (the issue's 30-minute budget), and the success
rate (mean +- std over runs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("LP_NUM_THREADS", "1")


def _spec(args: argparse.Namespace, driver: dict[str, Any]) -> tuple[Any, Any]:
    """The end-to-end run's rollout spec (its extras and expert settings) with the driver, and
    the registered task it is evaluated on."""
    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.tasks import get_task

    task = eval_task = get_task(args.task)
    if args.privileged_extra:
        task = task.replace(
            state={"privileged_extras": [*task.privileged_extras, *args.privileged_extra]}
        )
    spec = rollout_spec_for_task(task)
    from geohat_data.sim.experts import parse_expert_settings

    expert = {**spec.expert, **parse_expert_settings(args.expert_set)}
    return dataclasses.replace(spec, expert=expert, driver=driver), eval_task


def _fine_tune(args: argparse.Namespace, stores: list[Path], init: Path, out: Path) -> dict:
    n = args.train_devices
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "train", "--config", args.config,
        "--out", str(out), "--max-steps", str(args.steps), "--init-from", str(init),
        "--batch-size", str(args.batch_size // n), "--accelerator", "cpu", "--devices", str(n),
        "--no-progress", "--max-minutes", str(1.2 * args.minutes),
    ]  # fmt: skip
    if n > 1:
        cmd += ["--strategy", "ddp"]
    for store in stores:
        cmd += ["--dataset", str(store)]
    for item in [*args.set, f"training.optimizer.lr={args.lr}"]:
        cmd += ["--set", item]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    subprocess.run(cmd, env=env, check=True)
    return json.loads((out / "train_summary.json").read_text())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--workdir", type=Path, required=True, help="A bench_end_to_end.py run.")
    p.add_argument("--task", default="builtin_pick_cube")
    p.add_argument("--dagger-episodes", type=int, default=150)
    p.add_argument("--beta", type=float, default=0.0, help="Share of expert-driven episodes.")
    p.add_argument("--round", type=int, default=1, help="DAgger round N >= 1.")
    p.add_argument("--seed-start", type=int, default=None)
    p.add_argument("--steps", type=int, default=5000, help="Fine-tuning steps.")
    p.add_argument("--minutes", type=float, default=12.0, help="Fine-tuning time cap / 1.2.")
    p.add_argument("--lr", type=float, default=5e-4, help="Peak learning rate of the fine-tuning.")
    p.add_argument("--config", default="geohat_cpu_tiny")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--expert-set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--privileged-extra", action="append", default=[])
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--train-devices", type=int, default=2)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--collect-only",
        action="store_true",
        help="Stop after the DAgger collection (e.g. while another run trains); rerun without "
        "it to fine-tune and evaluate.",
    )
    args = p.parse_args()

    from geohat_data.sim.collector import collect
    from geohat_data.sim.driver import parse_driver
    from geohat_data.training import evaluate
    from geohat_data.training.checkpoint import read_checkpoint

    work, n = args.workdir, args.round
    if n < 1:
        raise SystemExit("--round must be >= 1")
    runs = [work / "train_geohat"] + [work / f"train_dagger_r{k}" for k in range(1, n + 1)]
    init = runs[-2] / "checkpoints" / "last.ckpt"
    if not init.is_file():
        raise SystemExit(f"{init}: round {n} needs the previous round's checkpoint")
    stores = [work / f"{args.task}.zarr"] + [work / f"dagger_r{k}.zarr" for k in range(1, n + 1)]
    seed_start = 5_000_000 + (n - 1) * 100_000 if args.seed_start is None else args.seed_start
    spec, eval_task = _spec(args, parse_driver(str(init), args.beta))
    t = time.perf_counter()
    report = collect(
        spec,
        stores[-1],
        episodes=args.dagger_episodes,
        workers=args.workers,
        seed_start=seed_start,
        progress=not args.no_progress,
    )
    print(f"[dagger collect] {report.summary()} ({time.perf_counter() - t:.0f} s)")
    if args.collect_only:
        return
    run = runs[-1]
    if (run / "train_summary.json").exists():
        summary = json.loads((run / "train_summary.json").read_text())
    else:
        summary = _fine_tune(args, stores, init, run)
    ckpt = run / "checkpoints" / "last.ckpt"
    minutes = [(read_checkpoint(r / "checkpoints" / "last.ckpt").train_elapsed_s or 0.0) / 60
               for r in runs]  # fmt: skip
    print(
        f"[fine-tune r{n}] {summary['global_step']} steps, {summary['samples_per_s']:.1f} "
        f"samples/s, val action MSE {summary['val_action_mse']}; training "
        f"{' + '.join(f'{m:.1f}' for m in minutes)} = {sum(minutes):.1f} min"
    )
    ev = evaluate(
        ckpt,
        eval_task,
        episodes=args.episodes,
        runs=args.runs,
        workers=args.workers,
        progress=not args.no_progress,
        json_out=work / f"eval_dagger_r{n}.json",
    )
    print(f"[dagger r{n}] {ev.summary()}")
    results = {
        "round": n,
        "dagger_episodes": args.dagger_episodes,
        "beta": args.beta,
        "driven": report.driven,
        "driven_successes": report.driven_successes,
        "fine_tune": summary,
        "train_minutes": minutes,
        "eval": {"mean": ev.mean, "std": ev.std, "per_run": ev.per_run},
    }
    (work / f"results_dagger_r{n}.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
