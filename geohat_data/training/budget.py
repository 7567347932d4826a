"""A wall-time budget for a training run: the warmup + cosine schedule spans the budget instead
of a step count fixed in advance.

A step budget planned from a short calibration run is only as good as that calibration: on a
shared CPU the speed of the first minute can be 40 % off the speed of the next thirty, so the
run either stops mid-schedule (at the time limit, with the learning rate still high) or leaves
time unused. Here the run measures its own speed as it goes and re-plans the end of the cosine
(and the trainer's last step) so that the schedule reaches zero at the deadline. Under DDP,
rank 0's plan is broadcast so every rank applies the same learning rate.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

# The plan is redone every this many optimizer steps (a broadcast under DDP: cheap).
REPLAN_EVERY_STEPS = 20
# Kept free at the end of the budget for the last checkpoint and the final validation.
RESERVE_FRACTION = 0.02
# The speed is measured over this recent part of the budget, so a machine that gets busier (or
# quieter) moves the plan within a few minutes, while a validation pass does not jerk it.
RATE_WINDOW_FRACTION = 0.1


class WarmupCosineToTotal:
    """The learning-rate factor of diffusers' "cosine" schedule (linear warmup over
    `warmup_steps`, at most a quarter of the steps, then half a cosine to 0 at `total_steps`),
    with `total_steps` an attribute the budget moves as it re-plans. A LambdaLR keeps its
    lambdas' attributes in its state, so a resumed run starts from the last plan."""

    def __init__(self, warmup_steps: int, total_steps: int) -> None:
        self.warmup_steps = int(warmup_steps)
        self.total_steps = int(total_steps)

    def __call__(self, step: int) -> float:
        # A budget that turns out to fit few steps still gets its cosine: the warmup takes at
        # most a quarter of them.
        warmup = min(self.warmup_steps, self.total_steps // 4)
        if step < warmup:
            return step / max(1, warmup)
        progress = (step - warmup) / max(1, self.total_steps - warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


def planned_total_steps(step: int, steps_timed: int, timed_s: float, remaining_s: float) -> int:
    """The last optimizer step that fits: `step` plus the `remaining_s` seconds at the speed
    measured so far (`steps_timed` steps in `timed_s` seconds), never before `step`."""
    if steps_timed <= 0 or timed_s <= 0:
        raise ValueError("no timed steps to plan from")
    return step + max(0, int(remaining_s * steps_timed / timed_s))


def _schedule_of(trainer: Any) -> WarmupCosineToTotal:
    for config in trainer.lr_scheduler_configs:
        for fn in getattr(config.scheduler, "lr_lambdas", ()):
            if isinstance(fn, WarmupCosineToTotal):
                return fn
    raise RuntimeError("a time budget needs the module's schedule to be WarmupCosineToTotal")


def make_time_budget(budget_s: float, max_steps: int, t_origin: float | None = None) -> Any:
    """A Lightning callback that ends the run when `budget_s` seconds have passed since
    `t_origin` (a `time.perf_counter()` value: the start of `train`, so loading the data
    counts; default: the start of fitting), counted across resumes like Lightning's max_time,
    with the module's WarmupCosineToTotal re-planned to end there, and never after
    `max_steps`."""
    import lightning.pytorch as pl

    class TimeBudget(pl.Callback):
        def __init__(self) -> None:
            self.budget_s = float(budget_s)
            self.elapsed_before_s = 0.0  # this run's earlier processes (restored on resume)
            self.t_start: float | None = t_origin
            self.step_first = 0
            self.marks: deque[tuple[float, int]] = deque()  # (time, step) at each plan
            self.plans: list[tuple[int, int]] = []  # (step, planned total): how the end moved

        def elapsed_s(self) -> float:
            now = time.perf_counter()
            return self.elapsed_before_s + (now - self.t_start if self.t_start else 0.0)

        def on_train_start(self, trainer: Any, pl_module: Any) -> None:
            if self.t_start is None:
                self.t_start = time.perf_counter()
            if self.elapsed_s() >= self.budget_s * (1.0 - RESERVE_FRACTION):
                trainer.should_stop = True  # a resumed run whose budget is spent

        def on_train_batch_end(
            self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
        ) -> None:
            step = int(trainer.global_step)
            now = time.perf_counter()
            # The first step (allocations, loader start-up) is left out of the speed.
            if not self.marks:
                self.step_first = step
                self.marks.append((now, step))
                return
            if (step - self.step_first) % REPLAN_EVERY_STEPS:
                return
            window_s = RATE_WINDOW_FRACTION * self.budget_s
            while len(self.marks) > 1 and now - self.marks[1][0] >= window_s:
                self.marks.popleft()
            t_from, step_from = self.marks[0]
            self.marks.append((now, step))
            total = None
            if trainer.is_global_zero:
                remaining = self.budget_s * (1.0 - RESERVE_FRACTION) - self.elapsed_s()
                total = planned_total_steps(step, step - step_from, now - t_from, remaining)
                total = min(total, int(max_steps))
            total = int(trainer.strategy.broadcast(total, src=0))
            _schedule_of(trainer).total_steps = total
            trainer.fit_loop.epoch_loop.max_steps = total
            self.plans.append((step, total))
            if total <= step:
                trainer.should_stop = True

        def state_dict(self) -> dict[str, Any]:
            return {"elapsed_s": self.elapsed_s()}

        def load_state_dict(self, state_dict: dict[str, Any]) -> None:
            self.elapsed_before_s = float(state_dict.get("elapsed_s", 0.0))

    return TimeBudget()
