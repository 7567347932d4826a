"""The one batched episode loop of `collect` and `evaluate`: which env slot runs which job, the
resets (the whole batch at once, or each env as its episode ends), the steps, and when an
episode is over. What happens at each point (acting, recording, judging, videos) is the
caller's, through `RolloutHooks`.

Resets: with `full_resets` (MS-HAB), every episode runs `max_steps` steps and the batch resets
as a whole, slots without work running idle (their steps are not counted); otherwise an episode
ends at max_steps, or at its first success with `stop_at_success`, and that env alone resets
(no env idles while others finish). A planner (`collector.make_planner`) chooses each reset's
episodes through reset options and says where each came from (`origin`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from geohat_data.sim.runtime import batch_flags, num_envs_of, reset_envs


@dataclass
class Slot:
    """An env slot's current episode: its job, steps taken, the index of its first successful
    step (0-based: the step whose result set the success flag) and its origin (planner)."""

    job: Any = None
    steps: int = 0
    first_success: int | None = None
    origin: dict[str, Any] | None = None


class RolloutHooks(Protocol):
    """What a loop's caller does at each point; every method sees the (batched) raw obs."""

    def on_start(self, obs: Any, reset_ids: list[int], started: dict[int, Slot]) -> None:
        """The envs `reset_ids` were reset; `started` (env -> its slot, a subset) begin an
        episode of their slot's job."""

    def act(self, obs: Any, active: list[int]) -> np.ndarray:
        """(num_envs, A) float32 actions to execute (rows of envs without work are ignored)."""

    def on_step(
        self, actions: np.ndarray, obs: Any, info: Any, success: np.ndarray, active: list[int]
    ) -> None:
        """After the env step: the executed actions and the observation / info it led to."""

    def on_end(self, i: int, slot: Slot, obs: Any) -> None:
        """Env i's episode is over (obs: the last observation)."""

    def on_continue(self, obs: Any, still: list[int]) -> None:
        """The envs `still` go on from `obs`."""


def run_episodes(
    env: Any,
    hooks: RolloutHooks,
    next_job: Callable[[], Any],
    seed_of: Callable[[Any], int],
    *,
    max_steps: int,
    stop_at_success: bool,
    full_resets: bool,
    planner: Any = None,
) -> int:
    """Run episodes on every env of a (batched) env until `next_job` returns None and every
    running episode is over. Returns the env steps taken by envs with work."""
    import torch

    num_envs = num_envs_of(env)
    full = full_resets and num_envs > 1
    slots = [Slot(job=next_job()) for _ in range(num_envs)]

    def reset(env_ids: list[int] | None) -> Any:
        ids = list(range(num_envs)) if env_ids is None else env_ids
        seeds = [seed_of(slots[i].job) if slots[i].job is not None else None for i in ids]
        options = planner.reset_options(env, seeds, env_ids) if planner is not None else None
        obs = reset_envs(env, seeds, env_ids, options)
        started = [i for i in ids if slots[i].job is not None]
        for i in started:
            slots[i].steps, slots[i].first_success = 0, None
            slots[i].origin = planner.episode_meta(env, i) if planner is not None else None
        hooks.on_start(obs, ids, {i: slots[i] for i in started})
        return obs

    if all(s.job is None for s in slots):
        return 0
    obs = reset(None)
    active = [i for i in range(num_envs) if slots[i].job is not None]
    total = 0
    while active:
        actions = hooks.act(obs, active)
        obs, _, _, _, info = env.step(torch.from_numpy(actions) if num_envs > 1 else actions[0])
        success = batch_flags(info["success"], num_envs)
        for i in active:
            if success[i] and slots[i].first_success is None:
                slots[i].first_success = slots[i].steps
            slots[i].steps += 1
        total += len(active)
        hooks.on_step(actions, obs, info, success, active)
        done = [
            i
            for i in active
            if slots[i].steps >= max_steps
            or (stop_at_success and not full and slots[i].first_success is not None)
        ]
        for i in done:
            hooks.on_end(i, slots[i], obs)
        still = [i for i in active if i not in done]
        if still:
            hooks.on_continue(obs, still)
        if not done:
            continue
        if full:
            if still:  # cannot happen: same start, same length
                raise RuntimeError(f"envs {still} still running at a full reset")
            slots = [Slot(job=next_job()) for _ in range(num_envs)]
            if all(s.job is None for s in slots):
                break
            obs = reset(None)
            active = [i for i in range(num_envs) if slots[i].job is not None]
            continue
        fresh = []
        for i in done:
            slots[i] = Slot(job=next_job())
            if slots[i].job is not None:
                fresh.append(i)
        if fresh:
            obs = reset(fresh)
        active = still + fresh
    return total
