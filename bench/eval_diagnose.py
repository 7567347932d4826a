"""Evaluate checkpoints like `geohat-data evaluate` and say why each failed episode failed.

Run: ``OMP_NUM_THREADS=1 taskset -c 1 .venv/bin/python bench/eval_diagnose.py CKPT [CKPT ...]
[--task builtin_pick_cube] [--episodes 20] [--runs 1] [--raw] [--n-action-steps 8]
[--frames 2 --frames-dir DIR] [--json-out FILE]``.

Same protocol as `training.evaluate` (its rollout loop `run_policy_rollouts`, its seeds
`eval_seeds`, predict 16 / execute `n_action_steps`, episode ends at the first success or at the
task's max steps), in this process with one env, the env wrapped to record per step: grasp
flag, cube lifted, gripper-to-object distance, commanded gripper, rest / static / force
checkers. Each failed episode gets the furthest stage it reached:

- force: the cumulative contact force limit was exceeded;
- approach: the gripper never came within --near m of the object;
- grasp: it came near but the object was never grasped (closed: whether it ever commanded the
  gripper shut while near);
- lift: grasped at some step, not at the end (dropped / lost);
- rest: still grasped at the end, but not back at rest / static in time.

On the drawer tasks (the object is the handle): rest (the drawer reached its open / closed
threshold, but the arm was not back at rest / static in time; tested before approach, since a
policy may push the drawer shut without coming near the handle), then approach, grasp (the
gripper was never shut near the handle) and move (the drawer never reached its threshold; the
smallest, largest and final opening fractions say how far it went).

--frames N writes a PNG strip (every 10th step, both cameras RGB + depth) of the first N
episodes into --frames-dir.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def _f(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


class RecordingEnv:
    """Passes everything to `env`; records per-step info and (optionally) frames."""

    def __init__(self, env: Any, spec: Any, frame_every: int = 10) -> None:
        self.env = env
        self.spec = spec
        self.frame_every = frame_every
        self.trace: list[dict[str, float]] = []
        self.frames: list[np.ndarray] = []
        self.keep_frames = False
        self.episodes: list[dict[str, Any]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def _frame(self, obs: Any) -> None:
        from geohat_data.geometry import MAX_DEPTH_M, POINTMAP_SCALE
        from geohat_data.sim.evaluate import _video_frame

        self.frames.append(_video_frame(obs, 0, self.spec.cameras, POINTMAP_SCALE, MAX_DEPTH_M))

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        obs, info = self.env.reset(*args, **kwargs)
        self.trace, self.frames = [], []
        if self.keep_frames:
            self._frame(obs)
        return obs, info

    def step(self, action: Any) -> Any:
        obs, reward, term, trunc, info = self.env.step(action)
        extra = obs["extra"]
        tcp = _f(extra["tcp_pose_wrt_base"])[:3]
        obj = _f(extra["obj_pose_wrt_base"])[:3]
        qpos = _f(obs["agent"]["qpos"])
        rec = {
            "grasped": float(_f(info["is_grasped"])[0]),
            "success": float(_f(info["success"])[0]),
            "ee_rest": float(_f(info["ee_rest"])[0]),
            "robot_rest": float(_f(info["robot_rest"])[0]),
            "static": float(_f(info["is_static"])[0]),
            "force_ok": float(_f(info["cumulative_force_within_limit"])[0]),
            "dist": float(np.linalg.norm(tcp - obj)),
            "obj_x_base": float(obj[0]),
            "obj_y_base": float(obj[1]),
            "obj_z": float(obj[2]),
            "gripper_cmd": float(np.asarray(action, dtype=np.float64).reshape(-1)[7]),
            "fingers": float(qpos[10] + qpos[11]),
        }
        for key in ("cube_lifted", "obj_at_goal", "drawer_done", "open_fraction"):
            if key in info:
                rec[key] = float(_f(info[key])[0])
        self.trace.append(rec)
        if self.keep_frames and len(self.trace) % self.frame_every == 0:
            self._frame(obs)
        return obs, reward, term, trunc, info


def classify(trace: list[dict[str, float]], success: bool, near: float) -> dict[str, Any]:
    """Furthest stage of one episode (see the module docstring) and a few per-episode facts."""
    dist = np.array([r["dist"] for r in trace])
    grasped = np.array([r["grasped"] for r in trace]) > 0.5
    cmd = np.array([r["gripper_cmd"] for r in trace])
    near_mask = dist < near
    facts = {
        "min_dist": float(dist.min()) if len(dist) else None,
        "first_near": int(np.argmax(near_mask)) if near_mask.any() else None,
        "closed_near": bool((near_mask & (cmd < 0)).any()),
        "first_close_cmd": int(np.argmax(cmd < 0)) if (cmd < 0).any() else None,
        "first_grasp": int(np.argmax(grasped)) if grasped.any() else None,
        # Where the object is in the base frame when the gripper is first commanded shut (the
        # scripted pick stops the base with it at (0.60, 0.00) +- 0.03 m): the base's error.
        "obj_base_at_close": (
            [round(trace[int(np.argmax(cmd < 0))][k], 3) for k in ("obj_x_base", "obj_y_base")]
            if (cmd < 0).any()
            else None
        ),
        "grasped_end": bool(grasped[-1]) if len(grasped) else False,
        "ee_rest_end": bool(trace[-1]["ee_rest"]) if trace else False,
        "robot_rest_end": bool(trace[-1]["robot_rest"]) if trace else False,
        "static_end": bool(trace[-1]["static"]) if trace else False,
    }
    drawer = bool(trace) and "drawer_done" in trace[0]
    if drawer:
        frac = np.array([r["open_fraction"] for r in trace])
        facts["open_fraction_min"] = round(float(frac.min()), 3)
        facts["open_fraction_max"] = round(float(frac.max()), 3)
        facts["open_fraction_end"] = round(float(frac[-1]), 3)
    if success:
        stage = "success"
    elif trace and min(r["force_ok"] for r in trace) < 0.5:
        stage = "force"
    elif drawer and (np.array([r["drawer_done"] for r in trace]) > 0.5).any():
        # Before the distance test: a policy may push the drawer shut with the back of its hand.
        stage = "rest"
    elif not near_mask.any():
        stage = "approach"
    elif drawer:
        # Both experts close the hand on the bar before they pull / push. The two-finger grasp
        # test may fail while one finger presses, so "grasp" is: never shut while near.
        stage = "move" if facts["closed_near"] else "grasp"
    elif not grasped.any():
        stage = "grasp"
    elif not grasped[-1]:
        stage = "lift"
    else:
        stage = "rest"
    return {"stage": stage, **facts}


def evaluate_diagnosed(
    checkpoint: str,
    task_name: str,
    episodes: int,
    runs: int,
    use_ema: bool,
    n_action_steps: int | None,
    frames: int,
    frames_dir: Path | None,
    near: float,
    seed_offset: int | None = None,
    base_replan_steps: int | None = None,
) -> dict[str, Any]:
    import imageio.v2 as imageio

    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.evaluate import (
        EVAL_SEED_OFFSET,
        EvalJob,
        _RolloutConfig,
        configure_sampling,
        eval_seeds,
        run_policy_rollouts,
        task_for_policy,
    )
    from geohat_data.sim.runtime import make_env
    from geohat_data.sim.tasks import get_task
    from geohat_data.training.checkpoint import load_policy

    policy = load_policy(checkpoint, device="cpu", use_ema=use_ema)
    task = task_for_policy(get_task(task_name), policy)
    spec = rollout_spec_for_task(task)
    configure_sampling(policy, n_action_steps, base_replan_steps=base_replan_steps)
    seeds = eval_seeds(runs, episodes, EVAL_SEED_OFFSET if seed_offset is None else seed_offset)
    todo = [EvalJob(r, k, s) for r, run in enumerate(seeds) for k, s in enumerate(run)]
    cfg = _RolloutConfig(
        checkpoint=checkpoint, spec=spec, max_steps=task.max_steps, depth_noise_mm=0.0,
        depth_dropout=0.0, video_dir=None, use_ema=use_ema,
    )  # fmt: skip
    env = RecordingEnv(make_env(spec, 1), spec)
    pending = list(todo)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def next_job() -> Any:
        if not pending:
            return None
        job = pending.pop(0)
        env.keep_frames = frames_dir is not None and len(results) < frames
        return job

    def emit(r: Any) -> None:
        info = classify(env.trace, bool(r.success), near)
        results.append(
            {
                "run": r.run,
                "index": r.index,
                "seed": r.seed,
                "success": bool(r.success),
                "steps": r.steps,
                **info,
            }
        )
        if env.keep_frames and env.frames and frames_dir is not None:
            frames_dir.mkdir(parents=True, exist_ok=True)
            per_row = 5
            tiles = list(env.frames)
            while len(tiles) % per_row:
                tiles.append(np.zeros_like(tiles[0]))
            rows = [
                np.concatenate(tiles[i : i + per_row], axis=1)
                for i in range(0, len(tiles), per_row)
            ]
            name = f"{Path(checkpoint).parent.parent.name}_seed{r.seed}_{info['stage']}.png"
            imageio.imwrite(frames_dir / name, np.concatenate(rows, axis=0)[::2, ::2])
        print(
            f"  seed {r.seed}: {info['stage']:<8} steps {r.steps:>3} min_dist "
            f"{info['min_dist']:.3f} first_near {info['first_near']} close_cmd "
            f"{info['first_close_cmd']} grasp {info['first_grasp']} object in base frame at "
            f"close {info['obj_base_at_close']}"
            + (
                f" opening min {info['open_fraction_min']} max {info['open_fraction_max']} end "
                f"{info['open_fraction_end']}"
                if "open_fraction_max" in info
                else ""
            ),
            flush=True,
        )

    try:
        run_policy_rollouts(env, policy, cfg, next_job, emit)
    finally:
        env.env.close()
    per_run = [
        float(np.mean([r["success"] for r in results if r["run"] == k])) for k in range(runs)
    ]
    stages = Counter(r["stage"] for r in results)
    return {
        "checkpoint": checkpoint,
        "global_step": policy.global_step,
        "use_ema": use_ema,
        "n_action_steps": policy.n_action_steps,
        "base_replan_steps": policy.base_replan_steps,
        "episodes": episodes,
        "runs": runs,
        "per_run": per_run,
        "mean": float(np.mean(per_run)),
        "std": float(np.std(per_run)),
        "stages": dict(stages),
        "wall_s": time.perf_counter() - t0,
        "results": results,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--task", default="builtin_pick_cube")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--raw", action="store_true", help="Raw training weights instead of EMA.")
    ap.add_argument("--n-action-steps", type=int, default=None)
    ap.add_argument(
        "--base-replan-steps", type=int, default=None,
        help="Re-plan the base alone every K steps inside a chunk (see `evaluate --help`).",
    )  # fmt: skip
    ap.add_argument("--frames", type=int, default=0)
    ap.add_argument("--frames-dir", type=Path, default=None)
    ap.add_argument("--near", type=float, default=0.04)
    ap.add_argument("--seed-offset", type=int, default=None)
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    reports = []
    for ckpt in args.checkpoints:
        print(f"{ckpt} ({'raw' if args.raw else 'EMA'} weights)", flush=True)
        rep = evaluate_diagnosed(
            ckpt, args.task, args.episodes, args.runs, not args.raw, args.n_action_steps,
            args.frames, args.frames_dir, args.near, args.seed_offset, args.base_replan_steps,
        )  # fmt: skip
        reports.append(rep)
        runs = ", ".join(f"{100 * r:.0f}" for r in rep["per_run"])
        print(
            f"{ckpt}: step {rep['global_step']}, success {100 * rep['mean']:.1f} ± "
            f"{100 * rep['std']:.1f} % ({rep['runs']} x {rep['episodes']}; per run {runs}); "
            f"stages {rep['stages']}; {rep['wall_s']:.0f} s",
            flush=True,
        )
        if args.json_out is not None:
            args.json_out.parent.mkdir(parents=True, exist_ok=True)
            args.json_out.write_text(json.dumps(reports, indent=2))


if __name__ == "__main__":
    main()
