"""Success rate and speed of the scripted experts on the built-in scenes.

Run: ``.venv/bin/python bench/bench_experts.py [--tasks pick,place,open,close] [--seeds 50]
[--render [--render-seeds 3]]``.

State observations (``obs_mode="state_dict"``) for speed; ``--render`` reruns the first few
seeds with both Fetch RGB-D cameras (``obs_mode="rgbd"``) and checks that the expert behaves
the same (same success and success step). Prints, per task, the success rate, the mean / max
steps to the first success and env steps per second (expert included).
"""

from __future__ import annotations

import os

# Single-threaded figures (and lavapipe on one thread), comparable across loaded machines.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from geohat_data.sim.envs import BUILTIN_ENV_IDS  # noqa: E402
from geohat_data.sim.experts.scripted import ScriptedExpert  # noqa: E402

MAX_STEPS = 200


def run_episode(env: Any, expert: ScriptedExpert, seed: int) -> tuple[int | None, int]:
    """(first success step or None, steps taken): stops at the first success, like the
    collector does for the built-in scenes."""
    obs, _ = env.reset(seed=seed)
    expert.reset(env, obs, np.array([0]))
    for t in range(1, MAX_STEPS + 1):
        action = np.clip(expert.act(env, obs)[0], -1.0, 1.0)
        obs, _, _, _, info = env.step(action)
        if bool(info["success"][0]):
            return t, t
    return None, MAX_STEPS


def bench_task(task: str, seeds: list[int], obs_mode: str) -> dict[str, Any]:
    """Roll the task's expert over `seeds`; returns per-seed results and timing."""
    env = gym.make(BUILTIN_ENV_IDS[task], obs_mode=obs_mode, reward_mode="none")
    expert = ScriptedExpert(task=task)
    results: dict[int, int | None] = {}
    steps = 0
    t0 = time.perf_counter()
    for seed in seeds:
        first, n = run_episode(env, expert, seed)
        results[seed] = first
        steps += n
    wall = time.perf_counter() - t0
    env.close()
    return {"results": results, "steps": steps, "wall": wall}


def summary(task: str, obs_mode: str, out: dict[str, Any]) -> str:
    firsts = [v for v in out["results"].values() if v is not None]
    n = len(out["results"])
    failed = [s for s, v in out["results"].items() if v is None]
    mean = f"{np.mean(firsts):6.1f}" if firsts else "   n/a"
    worst = f"{max(firsts):4d}" if firsts else " n/a"
    line = (
        f"{task:6s} {obs_mode:10s} success {len(firsts):3d}/{n:<3d} ({100 * len(firsts) / n:5.1f} %)"
        f"  steps to success mean {mean} max {worst}"
        f"  {out['steps'] / out['wall']:7.1f} steps/s"
    )
    if failed:
        line += f"  failed seeds {failed}"
    return line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="pick,place,open,close")
    ap.add_argument("--seeds", type=int, default=50, help="seeds 0 .. N-1 per task")
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--render", action="store_true", help="also rerun a few seeds with rgbd obs")
    ap.add_argument("--render-seeds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    tasks = [t for t in args.tasks.split(",") if t]
    seeds = list(range(args.seed_start, args.seed_start + args.seeds))
    for task in tasks:
        state = bench_task(task, seeds, "state_dict")
        print(summary(task, "state_dict", state), flush=True)
        if args.render:
            few = seeds[: args.render_seeds]
            rgbd = bench_task(task, few, "rgbd")
            same = all(rgbd["results"][s] == state["results"][s] for s in few)
            print(summary(task, "rgbd", rgbd) + f"  same as state: {same}", flush=True)


if __name__ == "__main__":
    main()
