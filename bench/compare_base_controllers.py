"""Scripted expert settings on the same seeds: success, steps, the largest step-to-step change
of the base commands (what a policy must reproduce), how far the base travels from the end of
the approach to the gripper's close (pick, open, close) and, for pick, where the cube sits in
the base frame at the close (its spread over the seeds is how much of the reach the arm makes
up).

Run: ``.venv/bin/python bench/compare_base_controllers.py [pick|place|open|close] [--seeds 6]``
(the two base controllers), or compare other settings, one ``--compare`` per row, keys as in
the task's ``expert`` (e.g. ``--compare "base_controller=polar" --compare
"base_controller=polar base_after_approach=hold approach_tolerance=0.05,0.1"``).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import geohat_data.sim.envs  # noqa: F401 (registers the built-in envs)
from geohat_data.sim.envs import BUILTIN_ENV_IDS
from geohat_data.sim.experts import parse_expert_settings
from geohat_data.sim.experts.scripted import BASE_CONTROLLERS, make_scripted_expert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", nargs="?", default="pick", choices=sorted(BUILTIN_ENV_IDS))
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument(
        "--compare",
        action="append",
        default=None,
        help="Expert settings of one row, 'KEY=VALUE ...' (default: each base controller).",
    )
    args = ap.parse_args()
    settings = args.compare or [f"base_controller={c}" for c in BASE_CONTROLLERS]
    env = gym.make(BUILTIN_ENV_IDS[args.task], obs_mode="state_dict")
    for label in settings:
        spec = {"type": "scripted", "name": "compare", **parse_expert_settings(label.split())}
        rows = []
        for seed in range(args.seeds):
            expert = make_scripted_expert(spec)
            obs, _ = env.reset(seed=seed)
            expert.reset(env, obs, np.array([0]))
            base_cmds, at_close, ok, steps, travel = [], None, False, 0, 0.0
            closed = False  # the gripper has closed on the cube / handle
            for t in range(300):
                approaching = expert._plans[0].phase == "approach"
                action = expert.act(env, obs)
                base_cmds.append(action[0, 11:13].copy())
                if not approaching and not closed and action[0, 7] < 0:
                    closed = True
                    if args.task == "pick":
                        at_close = obs["extra"]["obj_pose_wrt_base"][0, :2].cpu().numpy().copy()
                xy = env.unwrapped.agent.robot.get_qpos()[0, :2].cpu().numpy().copy()
                obs, _, _, _, info = env.step(np.clip(action[0], -1, 1))
                if not approaching and not closed:
                    xy_next = env.unwrapped.agent.robot.get_qpos()[0, :2].cpu().numpy()
                    travel += float(np.linalg.norm(xy_next - xy))
                steps = t + 1
                if bool(info["success"][0]):
                    ok = True
                    break
            jump = np.abs(np.diff(np.array(base_cmds), axis=0)).max(axis=0)
            rows.append((ok, steps, jump, at_close))
            close = "" if at_close is None else f", cube at the close {np.round(at_close, 3)}"
            print(
                f"{label}: seed {seed}: {'success' if ok else 'fail'} in {steps} steps, largest "
                f"step change forward {jump[0]:.3f} yaw {jump[1]:.3f}, base travel after the "
                f"approach {100 * travel:.1f} cm{close}"
            )
        closes = np.array([r[3] for r in rows if r[3] is not None]).reshape(-1, 2)
        spread = (
            f", cube at the close: x {100 * np.ptp(closes[:, 0]):.1f} cm / y "
            f"{100 * np.ptp(closes[:, 1]):.1f} cm peak-to-peak"
            if len(closes)
            else ""
        )
        print(
            f"{label}: {sum(r[0] for r in rows)}/{len(rows)} success, mean "
            f"{np.mean([r[1] for r in rows]):.1f} steps, median largest yaw step change "
            f"{np.median([r[2][1] for r in rows]):.3f} (of +-1){spread}\n"
        )
    env.close()


if __name__ == "__main__":
    main()
