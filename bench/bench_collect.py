"""Collection overhead: steps/s of `collect` against bare env stepping, same env, obs mode,
expert and seeds, in one run.

Run: ``.venv/bin/python bench/bench_collect.py [--task builtin_pick_cube] [--episodes 5]
[--repeats 2]``.

Bare stepping: make the task's env (RGB-D of both Fetch cameras, as collected), reset each seed,
`expert.act` + `env.step` until the first success, nothing recorded. Collect: `collector.collect`
in this process (`workers=0`, one env) over the same seeds, which additionally buffers the
frames, turns depth into PointMaps, and writes and commits each episode to a zarr store. Both
include building the env. The two alternate `--repeats` times and the best of each is kept, so
a burst of load from other processes hurts neither side more. Target: overhead <= 10 %.

On a GPU machine, ``--gpu-envs 64`` instead measures `collect` over a batch of 64 envs in the
ManiSkill GPU sim (one process, partial resets) and prints its steps/s.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from geohat_data.sim.collector import (  # noqa: E402
    RolloutSpec,
    collect,
    rollout_spec_for_task,
)
from geohat_data.sim.experts import make_expert  # noqa: E402
from geohat_data.sim.runtime import make_env  # noqa: E402
from geohat_data.sim.tasks import get_task  # noqa: E402


def bare_stepping(spec: RolloutSpec, seeds: list[int]) -> tuple[int, float]:
    """(env steps, wall s) of rolling the expert over `seeds` with nothing recorded."""
    t0 = time.perf_counter()
    env = make_env(spec, 1)
    expert = make_expert(spec.expert)
    steps = 0
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            expert.reset(env, obs, np.array([0]))
            for _ in range(spec.max_steps):
                action = np.clip(np.asarray(expert.act(env, obs), np.float32)[0], -1.0, 1.0)
                obs, _, _, _, info = env.step(action)
                steps += 1
                if bool(info["success"][0]):
                    break
    finally:
        env.close()
    return steps, time.perf_counter() - t0


def collected(spec: RolloutSpec, episodes: int, num_envs: int = 1) -> tuple[int, float, int]:
    """(env steps, wall s, episodes committed) of `collect` writing a fresh store."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        report = collect(
            spec,
            Path(tmp) / "bench.zarr",
            episodes=episodes,
            workers=0,
            num_envs=num_envs,
            progress=False,
        )
        return report.env_steps, time.perf_counter() - t0, report.committed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="builtin_pick_cube")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--gpu-envs", type=int, default=0, help="GPU machines: batch this many envs")
    args = ap.parse_args()
    logging.getLogger("mani_skill").setLevel(logging.ERROR)

    if args.gpu_envs:
        spec = rollout_spec_for_task(get_task(args.task), sim_backend="gpu")
        episodes = max(args.episodes, 2 * args.gpu_envs)
        steps, wall, committed = collected(spec, episodes, num_envs=args.gpu_envs)
        print(
            f"collect, GPU sim, {args.gpu_envs} envs: {steps} steps in {wall:.1f} s, "
            f"{steps / wall:.1f} steps/s, {committed} episodes committed"
        )
        return

    spec = rollout_spec_for_task(get_task(args.task))
    seeds = list(range(args.episodes))  # collect's seeds for shard 0 of 1, seed_start 0
    # The first rendering env of a process pays a one-off start-up (lavapipe, shaders).
    warm = make_env(spec, 1)
    warm.reset(seed=0)
    warm.close()
    bare, coll = [], []
    for _ in range(args.repeats):
        bare.append(bare_stepping(spec, seeds))
        coll.append(collected(spec, args.episodes))
    b_steps, b_wall = max(bare, key=lambda r: r[0] / r[1])
    c_steps, c_wall, committed = max(coll, key=lambda r: r[0] / r[1])
    b_sps, c_sps = b_steps / b_wall, c_steps / c_wall
    print(f"task {args.task}, {args.episodes} episodes, obs {spec.env_kwargs.get('obs_mode')}")
    print(f"bare env stepping   {b_steps:5d} steps in {b_wall:6.1f} s  {b_sps:6.2f} steps/s")
    print(
        f"collect (workers 0) {c_steps:5d} steps in {c_wall:6.1f} s  {c_sps:6.2f} steps/s"
        f"  ({committed} episodes committed)"
    )
    print(f"collect / bare = {c_sps / b_sps:.3f}  -> overhead {100 * (1 - c_sps / b_sps):.1f} %")


if __name__ == "__main__":
    main()
