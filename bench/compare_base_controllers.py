"""The scripted expert's two base controllers on the same seeds: success, steps, the largest
step-to-step change of the base commands (what a policy must reproduce) and, for pick, where
the cube sits in the base frame when the gripper closes.

Run: ``.venv/bin/python bench/compare_base_controllers.py [pick|place|open|close] [--seeds 6]``.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import geohat_data.sim.envs  # noqa: F401 (registers the built-in envs)
from geohat_data.sim.envs import BUILTIN_ENV_IDS
from geohat_data.sim.experts.scripted import BASE_CONTROLLERS, ScriptedExpert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", nargs="?", default="pick", choices=sorted(BUILTIN_ENV_IDS))
    ap.add_argument("--seeds", type=int, default=6)
    args = ap.parse_args()
    env = gym.make(BUILTIN_ENV_IDS[args.task], obs_mode="state_dict")
    for ctrl in BASE_CONTROLLERS:
        rows = []
        for seed in range(args.seeds):
            expert = ScriptedExpert(base_controller=ctrl)
            obs, _ = env.reset(seed=seed)
            expert.reset(env, obs, np.array([0]))
            base_cmds, at_close, ok, steps = [], None, False, 0
            for t in range(200):
                action = expert.act(env, obs)
                base_cmds.append(action[0, 11:13].copy())
                if args.task == "pick" and at_close is None and action[0, 7] < 0:
                    at_close = obs["extra"]["obj_pose_wrt_base"][0, :2].cpu().numpy().copy()
                obs, _, _, _, info = env.step(np.clip(action[0], -1, 1))
                steps = t + 1
                if bool(info["success"][0]):
                    ok = True
                    break
            jump = np.abs(np.diff(np.array(base_cmds), axis=0)).max(axis=0)
            rows.append((ok, steps, jump))
            close = "" if at_close is None else f", cube at the close {np.round(at_close, 3)}"
            print(
                f"{ctrl:<8} seed {seed}: {'success' if ok else 'fail'} in {steps} steps, largest "
                f"step change forward {jump[0]:.3f} yaw {jump[1]:.3f}{close}"
            )
        print(
            f"{ctrl:<8} {sum(r[0] for r in rows)}/{len(rows)} success, mean "
            f"{np.mean([r[1] for r in rows]):.1f} steps, median largest yaw step change "
            f"{np.median([r[2][1] for r in rows]):.3f} (of +-1)\n"
        )
    env.close()


if __name__ == "__main__":
    main()
