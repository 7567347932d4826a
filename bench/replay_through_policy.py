"""Replay demonstrations through a checkpoint's action path: is the way a policy's output
reaches the env (normalize -> unnormalize per arm / base subspace -> clip to the action
bounds) able to reproduce the expert at all?

Run: ``OMP_NUM_THREADS=1 .venv/bin/python bench/replay_through_policy.py CKPT [--store PATH]
[--episodes 3]``.

Each stored episode is reset from its seed and stepped twice: with its recorded actions, and
with the same actions normalized and sent through `RunnablePolicy.env_actions`, the
method that turns every predicted chunk into env actions. Printed per episode:
the step of the first success of each replay (the store's episodes end at their first
success) and the largest change the action path made to an action. A replay through the
policy's path that fails where the recorded one succeeds points at the action path, not at
learning.
"""

from __future__ import annotations

import argparse
import logging
import warnings
from pathlib import Path

import numpy as np


def _replay(env: object, seed: int, actions: np.ndarray) -> int | None:
    env.reset(seed=seed)
    for t, action in enumerate(actions):
        *_, info = env.step(action[None])
        success = info.get("success")
        if success is not None and bool(np.asarray(success).reshape(-1)[0]):
            return t
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--store", type=Path, default=None)
    ap.add_argument("--task", default=None, help="default: the store's task")
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    logging.getLogger("geohat_data.policy.geohat").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")

    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.evaluate import task_for_policy
    from geohat_data.sim.runtime import make_env
    from geohat_data.sim.tasks import get_task
    from geohat_data.store.reader import open_store
    from geohat_data.training.checkpoint import load_policy

    policy = load_policy(args.checkpoint, device="cpu")
    store = open_store(args.store or Path(policy.meta["datasets"][0]["path"]))
    task = task_for_policy(get_task(args.task or store.attrs["task"]), policy)
    norm = policy.action_normalization
    env = make_env(rollout_spec_for_task(task))
    try:
        for e in range(min(args.episodes, store.num_episodes)):
            seed = int(store.episode_meta(e)["seed"])
            steps = store.episode_slice(e)
            recorded = np.asarray(store.read("action", steps.start, steps.stop), np.float32)
            arm = norm.arm.normalize(recorded[:, norm.arm_dims])
            base = norm.base.normalize(recorded[:, norm.base_dims])
            through = policy.env_actions(arm, base)
            print(
                f"episode {e} (seed {seed}, {len(recorded)} steps): recorded actions succeed at "
                f"step {_replay(env, seed, recorded)}, through the policy's action path at step "
                f"{_replay(env, seed, through)}; largest change to an action "
                f"{np.abs(through - recorded).max():.2e}",
                flush=True,
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
