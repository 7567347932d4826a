"""Success against training time: evaluate several checkpoints of a run (each with `evaluate`,
on the same seeds) and plot the success rate against the training minutes at each checkpoint.

A checkpoint's training time is `train_elapsed_s` of its payload (training wall seconds summed
over the run's starts, validation and checkpoint writes included). Checkpoints written before it
was recorded have none; the x axis is then the training step.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geohat_data.sim.evaluate import EvalReport, evaluate

_STEP_FILE = re.compile(r"^step(\d+)\.ckpt$")


@dataclass(frozen=True)
class RunCheckpoint:
    """A checkpoint file and where in its run it was written."""

    path: Path
    global_step: int
    train_elapsed_s: float | None

    @property
    def train_minutes(self) -> float | None:
        return None if self.train_elapsed_s is None else self.train_elapsed_s / 60.0


@dataclass
class CheckpointEval:
    checkpoint: RunCheckpoint
    report: EvalReport

    def to_dict(self) -> dict[str, Any]:
        return {
            "checkpoint": str(self.checkpoint.path),
            "global_step": self.checkpoint.global_step,
            "train_elapsed_s": self.checkpoint.train_elapsed_s,
            "report": self.report.to_dict(),
        }


def describe_checkpoint(path: str | Path) -> RunCheckpoint:
    """The step and training seconds a checkpoint was written at (CheckpointError if it is not
    a GeoHAT training checkpoint)."""
    from geohat_data.training.checkpoint import read_checkpoint

    loaded = read_checkpoint(path)
    return RunCheckpoint(Path(path), loaded.global_step, loaded.train_elapsed_s)


def run_checkpoints(run_dir: str | Path) -> list[RunCheckpoint]:
    """A run folder's checkpoints in step order: the periodic `step*.ckpt` files (kept with
    `keep_checkpoints`) and `last.ckpt` unless its step is one of theirs; `best.ckpt` is left
    out (its step is one of the others')."""
    ckpt_dir = Path(run_dir) / "checkpoints"
    if not ckpt_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: no checkpoints/ folder (not a training run folder?)")
    files = [p for p in ckpt_dir.iterdir() if _STEP_FILE.match(p.name)]
    if (ckpt_dir / "last.ckpt").exists():
        files.append(ckpt_dir / "last.ckpt")
    by_step: dict[int, RunCheckpoint] = {}
    for path in sorted(files, key=lambda p: p.name != "last.ckpt"):  # step files win ties
        ckpt = describe_checkpoint(path)
        by_step[ckpt.global_step] = ckpt
    if not by_step:
        raise FileNotFoundError(f"{ckpt_dir}: no checkpoints")
    return [by_step[s] for s in sorted(by_step)]


def every_minutes(checkpoints: Sequence[RunCheckpoint], minutes: float) -> list[RunCheckpoint]:
    """The first checkpoint at or after each multiple of `minutes` of training, and the last
    one; all of them when any lacks its training time."""
    if minutes <= 0:
        raise ValueError(f"minutes must be > 0, got {minutes}")
    if not checkpoints or any(c.train_elapsed_s is None for c in checkpoints):
        return list(checkpoints)
    chosen: list[RunCheckpoint] = []
    mark = minutes
    for c in checkpoints:
        if c.train_minutes >= mark:
            chosen.append(c)
            while mark <= c.train_minutes:
                mark += minutes
    if checkpoints[-1] not in chosen:
        chosen.append(checkpoints[-1])
    return chosen


def evaluate_checkpoints(
    checkpoints: Sequence[RunCheckpoint | str | Path],
    task: str | Any,
    *,
    json_out: str | Path | None = None,
    **evaluate_kwargs: Any,
) -> list[CheckpointEval]:
    """`evaluate` each checkpoint on the same seeds (`evaluate_kwargs` as for `evaluate`, one
    `json_out` for all: {"checkpoints": [...]}), in training order."""
    ckpts = [c if isinstance(c, RunCheckpoint) else describe_checkpoint(c) for c in checkpoints]
    ckpts.sort(key=lambda c: (c.global_step, str(c.path)))
    out = [CheckpointEval(c, evaluate(c.path, task, **evaluate_kwargs)) for c in ckpts]
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps({"checkpoints": [e.to_dict() for e in out]}, indent=2))
    return out


def format_table(evals: Sequence[CheckpointEval]) -> str:
    """One line per checkpoint: step, training minutes, success mean +- std and per run."""
    lines = [f"{'step':>7} | {'train min':>9} | {'success %':>13} | per run (%)", "-" * 60]
    for e in evals:
        m = e.checkpoint.train_minutes
        runs = ", ".join(f"{100 * r:.0f}" for r in e.report.per_run)
        lines.append(
            f"{e.checkpoint.global_step:>7} | {'-' if m is None else f'{m:.1f}':>9} | "
            f"{100 * e.report.mean:>5.1f} ± {100 * e.report.std:<5.1f} | {runs}"
        )
    return "\n".join(lines)


def plot_success(evals: Sequence[CheckpointEval], path: str | Path) -> Path:
    """Success rate (mean +- std over runs) against training minutes (the step when a
    checkpoint lacks its training time), written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_time = all(e.checkpoint.train_elapsed_s is not None for e in evals)
    xs = [e.checkpoint.train_minutes if by_time else e.checkpoint.global_step for e in evals]
    ys = [100 * e.report.mean for e in evals]
    err = [100 * e.report.std for e in evals]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3)
    ax.set_xlabel("training minutes" if by_time else "training step")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    if evals:
        r = evals[0].report
        ax.set_title(f"{r.task}: {r.runs} run(s) x {r.episodes} episodes", fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
