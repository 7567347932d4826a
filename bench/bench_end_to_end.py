"""The end-to-end measure: collect demonstrations of a built-in pick task, train the CPU config
for the steps that fit in a time budget, evaluate on unseen seeds; the same for the no-geometry
ablation (the baseline of the same run). Run by hand, not in CI.

Run: ``.venv/bin/python bench/bench_end_to_end.py [--demos 200] [--minutes 30] [--episodes 50]
[--runs 1] [--workdir bench_e2e] [--workers 2] [--config geohat_cpu_tiny]``;
a smoke run: ``--demos 4 --minutes 1 --episodes 2``.

Steps (each resumable: rerunning with the same --workdir reuses what is done):
1. `collect` --demos successful episodes of --task (scripted expert, both RGB-D cameras).
2. Per variant (GeoHAT; `model.geometry.input=none`): `train` for --minutes of wall time, the
   warmup + cosine schedule spanning them (`--lr-schedule-spans time`: the run re-plans its
   last step from the speed it measures); or, with --steps, exactly that many steps.
3. `evaluate` the EMA policy on --episodes unseen seeds per run (predict 16, execute 8).

--set KEY=VALUE overrides the config for both variants (e.g. a learning rate for the short
CPU budget). Prints per variant: steps, training time, final losses, success rate (mean +- std over runs),
and the expert's own success rate during collection as the reference.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import time
import warnings
from pathlib import Path
from typing import Any

os.environ.setdefault("LP_NUM_THREADS", "1")

VARIANTS = {
    "geohat": {},
    "no_geometry": {"model.geometry.input": "none"},
    # The paper's other ablations (run them with --variants).
    "addition": {"model.fusion": "addition"},
    "concatenation": {"model.fusion": "concatenation"},
    "full_attention": {"model.decoder.top_k": None},
    "single_stream": {"model.decoder.action_representation": "single_stream"},
}
DEFAULT_VARIANTS = "geohat,no_geometry"


def cpu_speed_gflops(seconds: float = 2.0) -> float:
    """Single-thread float32 matmul speed (GFLOP/s) over about `seconds`: a yardstick for the
    machine itself, measured before and after each training, so a run that made fewer steps
    in its minutes can be told apart from a machine that ran slower (the same recipe's
    training throughput fell by a third between runs here, with no steal time to show it)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b = torch.randn(256, 256), torch.randn(256, 256)
        flops, t0 = 0.0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(20):
                a @ b
            flops += 20 * 2 * 256**3
        return flops / (time.perf_counter() - t0) / 1e9
    finally:
        torch.set_num_threads(threads)


def _train_variant(
    name: str, overrides: dict[str, Any], store: Path, args: argparse.Namespace, work: Path
) -> dict[str, Any]:
    from geohat_data.training import train
    from geohat_data.training.config import parse_overrides

    sets = parse_overrides(args.set)
    common = {
        "overrides": {**sets, **overrides} or None,
        "progress": not args.no_progress,
        "cache_dir": work / "cache",
    }
    if args.batch_size:
        common["batch_size"] = args.batch_size
    run_dir = work / f"train_{name}"
    plan_file = run_dir / "bench_plan.json"
    batch = args.batch_size or _config_batch(args.config)
    keep = args.keep_checkpoints or bool(args.eval_every_minutes)
    if plan_file.exists():
        plan = json.loads(plan_file.read_text())
    elif args.steps:
        # A fixed step budget: runs compare at equal samples whatever else shares the CPU.
        plan = {"spans": "steps", "max_steps": args.steps, "minutes": 1.2 * args.minutes}
    else:
        # The schedule spans the time: the run re-plans its last step from its own speed (a
        # short calibration run beforehand was off by 40 % on this shared machine).
        plan = {"spans": "time", "max_steps": None, "minutes": args.minutes}
    if "spans" not in plan:  # a plan from before the time budget: a calibrated step count
        plan = {"spans": "steps", "max_steps": plan["max_steps"], "minutes": 1.2 * args.minutes}
    run_dir.mkdir(parents=True, exist_ok=True)
    plan_file.write_text(json.dumps(plan))
    print(
        f"[{name}] the schedule ends at "
        + (f"step {plan['max_steps']}" if plan["spans"] == "steps" else "the time budget")
        + f"; stopped after {plan['minutes']:g} min in any case"
    )
    speed_before = cpu_speed_gflops()
    t = time.perf_counter()
    if args.train_devices > 1:
        summary = _train_ddp(store, args, sets | overrides, run_dir, plan, batch, keep)
        line = f"{summary['global_step']} steps, {summary['samples_per_s']:.1f} samples/s"
        checkpoint = summary["checkpoint"]
    else:
        result = train(
            store,
            args.config,
            run_dir,
            max_steps=plan["max_steps"],
            max_time_s=plan["minutes"] * 60,
            lr_schedule_spans=plan["spans"],
            keep_checkpoints=keep,
            **common,
        )
        summary, line = result.to_dict() | {"loss_history": None}, result.summary()
        checkpoint = result.checkpoint
    wall = time.perf_counter() - t
    speed = [speed_before, cpu_speed_gflops()]
    print(f"[{name}] {line}; CPU yardstick {speed[0]:.1f} / {speed[1]:.1f} GFLOP/s before / after")
    return {
        "train": summary,
        "plan": plan,
        "train_wall_s": wall,
        "cpu_gflops_before_after": speed,
        "checkpoint": checkpoint,
    }


def _train_ddp(
    store: Path,
    args: argparse.Namespace,
    sets: dict[str, Any],
    out_dir: Path,
    plan: dict[str, Any],
    batch: int,
    keep: bool = False,
) -> dict[str, Any]:
    """`geohat-data train` with --train-devices DDP processes on the CPU (gloo), batch / N per
    rank (the same samples per step as one process), one torch thread each; in a subprocess
    because Lightning's DDP launcher starts the other ranks by rerunning the command. Returns
    the run's train_summary.json (samples/s over all ranks)."""
    import subprocess
    import sys

    n = args.train_devices
    if batch % n:
        raise SystemExit(f"--train-devices {n}: the batch ({batch}) must divide by it")
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "train", "--dataset", str(store),
        "--config", args.config, "--out", str(out_dir), "--batch-size", str(batch // n),
        "--accelerator", "cpu", "--devices", str(n), "--strategy", "ddp", "--no-progress",
        "--max-minutes", str(plan["minutes"]), "--lr-schedule-spans", plan["spans"],
    ]  # fmt: skip
    if plan["max_steps"]:
        cmd += ["--max-steps", str(plan["max_steps"])]
    for key, value in sets.items():
        cmd += ["--set", f"{key}={json.dumps(value)}"]
    if keep:
        cmd.append("--keep-checkpoints")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    subprocess.run(cmd, env=env, check=True)
    return json.loads((out_dir / "train_summary.json").read_text())


def _evaluate_along_run(
    name: str, out: dict[str, Any], final: Any, task: Any, args: argparse.Namespace, work: Path
) -> None:
    """Success at the first checkpoint after every --eval-every-minutes of training (the last
    one is the main evaluation's), on the main evaluation's seeds; a table and a plot."""
    from geohat_data.sim.evaluate_run import (
        CheckpointEval,
        describe_checkpoint,
        evaluate_checkpoints,
        every_minutes,
        format_table,
        plot_success,
        run_checkpoints,
    )

    ckpts = every_minutes(run_checkpoints(work / f"train_{name}"), args.eval_every_minutes)
    last = describe_checkpoint(out["checkpoint"])
    earlier = [c for c in ckpts if c.global_step < last.global_step]
    evals = evaluate_checkpoints(
        earlier,
        task,
        episodes=args.episodes,
        runs=args.runs,
        workers=args.workers,
        progress=not args.no_progress,
        json_out=work / f"eval_along_{name}.json",
    )
    evals.append(CheckpointEval(last, final))
    print(f"[{name}] success against training time:\n{format_table(evals)}")
    plot = plot_success(evals, work / f"success_vs_time_{name}.png")
    out["along_run"] = [
        {
            "global_step": e.checkpoint.global_step,
            "train_minutes": e.checkpoint.train_minutes,
            "mean": e.report.mean,
            "std": e.report.std,
            "per_run": e.report.per_run,
        }
        for e in evals
    ]
    out["along_run_plot"] = str(plot)


def _config_batch(config: str) -> int:
    from geohat_data.training.config import load_train_config

    return int(load_train_config(config)["training"]["batch_size"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="builtin_pick_cube")
    ap.add_argument("--demos", type=int, default=200)
    ap.add_argument("--minutes", type=float, default=30.0, help="Training time per variant.")
    ap.add_argument(
        "--episodes", type=int, default=50, help="Evaluation episodes per run (0: train only)."
    )
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--config", default="geohat_cpu_tiny")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument(
        "--steps",
        type=int,
        default=None,
        help="Train exactly this many steps (the schedule spans them; stopped at 1.2 x --minutes "
        "in any case). Default: the schedule spans --minutes.",
    )
    ap.add_argument("--workers", type=int, default=2, help="Collection / evaluation processes.")
    ap.add_argument("--workdir", type=Path, default=Path("bench_e2e"))
    ap.add_argument(
        "--variants",
        default=DEFAULT_VARIANTS,
        help=f"Comma-separated, of {', '.join(VARIANTS)} (default {DEFAULT_VARIANTS}).",
    )
    ap.add_argument("--videos", type=int, default=2, help="Evaluation videos per variant.")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="Config override for both variants, e.g. training.optimizer.lr=1e-3.",
    )
    ap.add_argument(
        "--keep-checkpoints",
        action="store_true",
        help="Keep every checkpoint of the training runs (to evaluate success against time).",
    )
    ap.add_argument(
        "--action-noise",
        default=None,
        metavar="arm=S,base=S,corr_steps=K,burst_prob=P",
        help="Collect DART demonstrations (collect --action-noise); a store of the workdir "
        "collected with other noise is refused.",
    )
    ap.add_argument(
        "--expert-set",
        action="append",
        default=[],
        metavar="KEY=V[,V...]",
        help="Override a key of the task's expert spec for the collection, e.g. "
        "standoff_noise=0.08,0.08,0.15 (scripted: per-episode base standoff offsets), "
        "base_controller=polar (scripted: the smooth base controller), grasp_yaw=base "
        "(scripted pick: a grasp that does not follow the cube's yaw) or "
        "base_after_approach=hold (scripted: the base stands still while the arm reaches) or "
        "head_pan_range_rad=0.0,1.57 (scripted: the head never pans right, into the arm) or "
        "base_ramp_steps=15 (scripted: the base speeds up over the approach's first steps).",
    )
    ap.add_argument(
        "--privileged-extra",
        action="append",
        default=[],
        metavar="NAME",
        help="Add a privileged term to the recorded state, e.g. obj_pose_wrt_base or its "
        "parts obj_pos_wrt_base, obj_yaw4_wrt_base (an "
        "ablation: it tells not seeing the object from not imitating the motion); with --set "
        "training.aux_state=[...] it is a training-only target of the auxiliary head instead.",
    )
    ap.add_argument(
        "--train-devices",
        type=int,
        default=1,
        help="Train with N DDP processes on the CPU (gloo, one thread each, batch / N per rank).",
    )
    ap.add_argument(
        "--eval-every-minutes",
        type=float,
        default=None,
        metavar="M",
        help="Also evaluate the checkpoint after every M minutes of training (keeps them all): "
        "success against training time, a table and success_vs_time_<variant>.png.",
    )
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", module="lightning")

    from geohat_data.sim.collector import collect, parse_action_noise, rollout_spec_for_task
    from geohat_data.sim.tasks import get_task
    from geohat_data.training import evaluate

    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    task = get_task(args.task)
    # Evaluated on the registered task: `evaluate` adds the privileged extras a checkpoint's
    # state holds, and one trained with them as auxiliary targets only has none.
    eval_task = task
    if args.privileged_extra:
        extras = [*task.privileged_extras, *args.privileged_extra]
        task = task.replace(state={"privileged_extras": extras})
    store = work / f"{task.name}.zarr"
    t = time.perf_counter()
    spec = rollout_spec_for_task(task)
    noise = parse_action_noise(args.action_noise)
    if noise is not None:
        spec = dataclasses.replace(spec, action_noise=noise)
    if args.expert_set:
        from geohat_data.sim.experts import parse_expert_settings

        expert = {**spec.expert, **parse_expert_settings(args.expert_set)}
        spec = dataclasses.replace(spec, expert=expert)
    report = collect(
        spec,
        store,
        episodes=args.demos,
        workers=args.workers,
        progress=not args.no_progress,
    )
    print(f"[collect] {report.summary()} ({time.perf_counter() - t:.0f} s)")
    from geohat_data.store.reader import open_store

    collection = open_store(store).attrs.get("collection", {})
    attempts, failures = collection.get("attempts", 0), collection.get("failures", 0)
    expert_rate = (attempts - failures) / attempts if attempts else None

    results: dict[str, Any] = {
        "task": task.name,
        "demos": args.demos,
        "minutes": args.minutes,
        "sets": args.set,
        "action_noise": args.action_noise,
        "expert_set": args.expert_set,
        "privileged_extras": list(task.privileged_extras),
        "expert_success_rate": expert_rate,
        "variants": {},
    }
    for name in [v for v in args.variants.split(",") if v]:
        out = _train_variant(name, VARIANTS[name], store, args, work)
        if args.episodes < 1:
            results["variants"][name] = out
            (work / "results.json").write_text(json.dumps(results, indent=2, default=str))
            continue
        t = time.perf_counter()
        ev = evaluate(
            out["checkpoint"],
            eval_task,
            episodes=args.episodes,
            runs=args.runs,
            workers=args.workers,
            save_videos=args.videos,
            video_dir=work / f"videos_{name}",
            progress=not args.no_progress,
            json_out=work / f"eval_{name}.json",
        )
        print(f"[{name}] {ev.summary()} ({time.perf_counter() - t:.0f} s)")
        out["eval"] = {
            "mean": ev.mean,
            "std": ev.std,
            "per_run": ev.per_run,
            "predict_ms": ev.predict_ms,
            "videos": ev.videos,
        }
        if args.eval_every_minutes:
            _evaluate_along_run(name, out, ev, eval_task, args, work)
        results["variants"][name] = out
        (work / "results.json").write_text(json.dumps(results, indent=2, default=str))

    print()
    print(
        f"end-to-end: {task.name}, {args.demos} demos, ~{args.minutes:g} min of CPU training "
        f"per variant, {args.runs} x {args.episodes} unseen episodes"
    )
    ref = "-" if expert_rate is None else f"{100 * expert_rate:.1f} %"
    print(f"expert (scripted, during collection): {ref}")
    print(
        f"{'variant':<12} | {'steps':>6} | {'train min':>9} | {'train loss':>10} | "
        f"{'val loss':>8} | {'success %':>13}"
    )
    print("-" * 75)
    for name, out in results["variants"].items():
        if "eval" not in out:
            print(
                f"{name:<12} | {out['train']['global_step']:>6} | "
                f"{out['train_wall_s'] / 60:>9.1f} | (not evaluated)"
            )
            continue
        tr, ev = out["train"], out["eval"]

        def f(x: Any) -> str:
            return "-" if x is None else f"{x:.4f}"

        print(
            f"{name:<12} | {tr['global_step']:>6} | {out['train_wall_s'] / 60:>9.1f} | "
            f"{f(tr['train_loss']):>10} | {f(tr['val_loss']):>8} | "
            f"{100 * ev['mean']:>5.1f} ± {100 * ev['std']:>4.1f}"
        )
    v = results["variants"]
    if "eval" in v.get("geohat", {}) and "eval" in v.get("no_geometry", {}):
        a, b = v["geohat"]["eval"]["mean"], v["no_geometry"]["eval"]["mean"]
        print(f"\nGeoHAT - no-geometry ablation: {100 * (a - b):+.1f} points")
    print(f"results: {work / 'results.json'}")


if __name__ == "__main__":
    main()
