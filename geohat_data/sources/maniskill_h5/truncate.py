"""The first-success cut: from a trajectory's success flags, which transitions its Episode keeps
(up to and including the first success, or all), or that it is skipped as never successful.
Decided before any image is read."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geohat_data.sources.maniskill_h5.options import H5ConvertOptions
from geohat_data.sources.maniskill_h5.read import H5ConvertError, Skip, Trajectory


@dataclass(frozen=True)
class Cut:
    """What of a trajectory of `original_length` transitions an Episode keeps: `steps`
    transitions (observation rows 0..steps-1, one per action)."""

    original_length: int
    success_step: int | None  # the first step whose success flag is set
    truncated: bool  # the episode ends at success_step
    steps: int

    @property
    def obs_rows(self) -> int:
        """Rows every `obs/...` dataset of the trajectory has (T + 1)."""
        return self.original_length + 1


def first_success_cut(
    traj: Trajectory, original_length: int, options: H5ConvertOptions, skip: Skip
) -> Cut | None:
    """The cut `options` ask for (truncate_at_success, keep_failed); None where skipped."""
    success_step: int | None = None
    group = traj.group
    if "success" in group:
        success = np.asarray(group["success"][:], dtype=bool).reshape(-1)
        if success.shape[0] != original_length:
            skip("bad", f"success has {success.shape[0]} rows, actions {original_length}")
            return None
        hits = np.flatnonzero(success)
        success_step = int(hits[0]) if hits.size else None
    elif options.truncate_at_success or not options.keep_failed:
        raise H5ConvertError(
            f"{traj.where('success')} missing: the env defines no success, so "
            "truncate_at_success and dropping failed episodes are impossible (set "
            "truncate_at_success=false, keep_failed=true)"
        )
    if success_step is None and not options.keep_failed:
        skip("failed", "never successful")
        return None
    cut = options.truncate_at_success and success_step is not None
    steps = success_step + 1 if cut else original_length
    return Cut(original_length, success_step, bool(cut), steps)
