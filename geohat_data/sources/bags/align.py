"""Put every stream of a recording on one 10 Hz grid: per-stream clocks, nearest images,
as-of joints, held base commands, dropped steps and gaps.

Rules (the README's "alignment rules" section says the same):
* Times are int64 nanoseconds on the recorder's clock (bag time). A message's time is its header
  stamp when it has a header and the stamp is usable, else its bag time minus the stream's typical
  latency. A stamp is unusable when it is zero, goes backwards (below an earlier usable stamp of
  the stream), or jumps (its bag-minus-stamp latency differs from the stream's typical latency by
  more than `max_stamp_jump_s`).
* A stream's typical latency is the 5th percentile of bag time minus stamp over its first second.
  If it exceeds `max_clock_offset_s`, the stream's header clock is foreign (e.g. a camera's own
  clock base) and its stamps are re-based onto the recorder clock, assuming the same latency as
  the recording's streams of the same kind whose clocks agree with the recorder's.
* The grid is every multiple of 1/hz (epoch-aligned) inside the window all required streams
  cover: from the latest first message to the earliest last message.
* Images: the frame nearest to a grid time, if within `image_tolerance` frame periods (0.5 = half
  a frame); ties go to the earlier frame. Joints and gripper state: the latest message at or
  before the grid time (as-of) no older than `max_age_s`. Commands: as-of with their own
  `max_age_s`; where stale, the follower's state one grid step later is the action. Base commands
  are held until `timeout_s` after the last message, then zero, and clipped to the limits.
* A grid step lacking any required value is dropped. Kept steps more than `max_gap_s` apart split
  the episode (or reject it, per `gap_policy`); pieces shorter than `min_episode_steps` are
  dropped.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

NS = 1_000_000_000
LATENCY_QUANTILE = 5.0  # percent; robust to a few glitched stamps, near the minimum latency

# Per-message time source flags.
TIME_HEADER = 0
TIME_NO_HEADER = 1
TIME_ZERO_STAMP = 2
TIME_BACKWARDS = 3
TIME_JUMP = 4
TIME_SOURCE_NAMES = ("header", "no_header", "zero_stamp", "backwards", "jump")


# -------------------------------------------------------------------------------- clocks
@dataclass
class ClockFit:
    """How one stream's header stamps relate to the recorder clock.

    latency_ns: typical bag time minus header stamp (on the stream's own clock).
    foreign: the header clock is not the recorder's (|latency| > max_clock_offset).
    correction_ns: added to header stamps to put them on the recorder clock.
    period_ns: median spacing of the stamps (0 if unknown).
    """

    has_header: bool
    latency_ns: int = 0
    foreign: bool = False
    correction_ns: int = 0
    period_ns: int = 0
    max_jump_ns: int = NS

    def to_dict(self) -> dict[str, Any]:
        return {
            "time_source": "header" if self.has_header else "bag",
            "latency_ms": round(self.latency_ns / 1e6, 3),
            "foreign_clock": self.foreign,
            "correction_s": round(self.correction_ns / NS, 6),
            "period_ms": round(self.period_ns / 1e6, 3),
        }


def fit_clock(
    stamp_ns: np.ndarray,
    bag_ns: np.ndarray,
    *,
    has_header: bool,
    max_clock_offset_ns: int,
    max_jump_ns: int,
    window_ns: int = NS,
) -> ClockFit:
    """Fit a stream's clock from its messages in the first `window_ns` of bag time (all given
    messages are used if they span less). The correction of a foreign clock is set later by
    `set_reference_latency`."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    bag_ns = np.asarray(bag_ns, dtype=np.int64)
    fit = ClockFit(has_header=has_header, max_jump_ns=int(max_jump_ns))
    if bag_ns.size == 0:
        return fit
    first = bag_ns < bag_ns[0] + window_ns
    times = stamp_ns[first] if has_header else bag_ns[first]
    if has_header:
        usable = stamp_ns[first] > 0
        if np.any(usable):
            lat = bag_ns[first][usable] - stamp_ns[first][usable]
            fit.latency_ns = int(np.percentile(lat, LATENCY_QUANTILE, method="lower"))
            fit.foreign = abs(fit.latency_ns) > max_clock_offset_ns
            times = stamp_ns[first][usable]
        else:
            fit.has_header = False  # every stamp zero: the stream has no usable header clock
            times = bag_ns[first]
    if times.size >= 2:
        diffs = np.diff(np.sort(times))
        diffs = diffs[diffs > 0]
        fit.period_ns = int(np.median(diffs)) if diffs.size else 0
    return fit


def set_reference_latency(fits: list[ClockFit], reference_latency_ns: int) -> None:
    """Re-base foreign clocks: correction = their latency minus the latency of streams on the
    recorder clock (so a re-based stream is as late as its synced siblings)."""
    for fit in fits:
        if fit.has_header and fit.foreign:
            fit.correction_ns = int(fit.latency_ns - reference_latency_ns)


def reference_latency(fits: list[ClockFit]) -> int:
    """Median latency of the synced, stamped streams among `fits` (0 if none)."""
    lats = [f.latency_ns for f in fits if f.has_header and not f.foreign]
    return int(np.median(lats)) if lats else 0


def corrected_times(
    stamp_ns: np.ndarray, bag_ns: np.ndarray, fit: ClockFit
) -> tuple[np.ndarray, np.ndarray]:
    """(times_ns on the recorder clock, per-message TIME_* flag) for a whole stream."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    bag_ns = np.asarray(bag_ns, dtype=np.int64)
    fallback = bag_ns - fit.latency_ns + fit.correction_ns
    if not fit.has_header:
        return bag_ns.copy(), np.full(bag_ns.shape, TIME_NO_HEADER, dtype=np.int8)
    flags = np.full(bag_ns.shape, TIME_HEADER, dtype=np.int8)
    zero = stamp_ns <= 0
    jump = ~zero & (np.abs((bag_ns - stamp_ns) - fit.latency_ns) > fit.max_jump_ns)
    ok = ~zero & ~jump
    # Running maximum of earlier usable stamps: a stamp below it goes backwards. Including the
    # backwards stamps themselves in the maximum changes nothing (they are below it).
    run = np.maximum.accumulate(np.where(ok, stamp_ns, np.iinfo(np.int64).min))
    prev = np.concatenate([[np.iinfo(np.int64).min], run[:-1]])
    back = ok & (stamp_ns < prev)
    flags[zero] = TIME_ZERO_STAMP
    flags[jump] = TIME_JUMP
    flags[back] = TIME_BACKWARDS
    good = flags == TIME_HEADER
    times = np.where(good, stamp_ns + fit.correction_ns, fallback)
    return times, flags


class StreamClock:
    """`corrected_times` one message at a time (for image streams that are never held whole)."""

    def __init__(self, fit: ClockFit) -> None:
        self.fit = fit
        self._last_good = np.iinfo(np.int64).min
        self.counts = [0] * len(TIME_SOURCE_NAMES)

    def time(self, stamp_ns: int, bag_ns: int) -> int:
        fit = self.fit
        if not fit.has_header:
            flag = TIME_NO_HEADER
        elif stamp_ns <= 0:
            flag = TIME_ZERO_STAMP
        elif abs((bag_ns - stamp_ns) - fit.latency_ns) > fit.max_jump_ns:
            flag = TIME_JUMP
        elif stamp_ns < self._last_good:
            flag = TIME_BACKWARDS
        else:
            flag = TIME_HEADER
            self._last_good = stamp_ns
        self.counts[flag] += 1
        if flag == TIME_HEADER:
            return stamp_ns + fit.correction_ns
        if flag == TIME_NO_HEADER:
            return bag_ns
        return bag_ns - fit.latency_ns + fit.correction_ns


def flag_counts(flags: np.ndarray) -> dict[str, int]:
    counts = np.bincount(np.asarray(flags, dtype=np.int64), minlength=len(TIME_SOURCE_NAMES))
    return {name: int(c) for name, c in zip(TIME_SOURCE_NAMES, counts, strict=True) if c}


# ---------------------------------------------------------------------------------- grid
def make_grid(start_ns: int, end_ns: int, period_ns: int) -> np.ndarray:
    """Epoch-aligned multiples of `period_ns` in [start_ns, end_ns] (int64 ns)."""
    first = -(-int(start_ns) // period_ns)  # ceil
    last = int(end_ns) // period_ns
    if last < first:
        return np.zeros(0, dtype=np.int64)
    return np.arange(first, last + 1, dtype=np.int64) * period_ns


def _sorted(times_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(times_ns, kind="stable")
    return np.asarray(times_ns, dtype=np.int64)[order], order


def nearest(times_ns: np.ndarray, grid_ns: np.ndarray, tol_ns: int) -> np.ndarray:
    """Per grid time, the index of the nearest message within `tol_ns` (ties: the earlier
    message), -1 if none."""
    out = np.full(grid_ns.shape, -1, dtype=np.int64)
    if len(times_ns) == 0 or len(grid_ns) == 0:
        return out
    t, order = _sorted(times_ns)
    right = np.searchsorted(t, grid_ns, side="left")
    left = right - 1
    r_ok = right < len(t)
    l_ok = left >= 0
    d_right = np.where(r_ok, t[np.minimum(right, len(t) - 1)] - grid_ns, np.iinfo(np.int64).max)
    d_left = np.where(l_ok, grid_ns - t[np.maximum(left, 0)], np.iinfo(np.int64).max)
    # Equal times sort stably; the earlier of two equidistant frames is on the left.
    pick = np.where(d_left <= d_right, left, right)
    dist = np.minimum(d_left, d_right)
    ok = dist <= tol_ns
    out[ok] = order[pick[ok]]
    return out


def asof(times_ns: np.ndarray, grid_ns: np.ndarray, max_age_ns: int) -> np.ndarray:
    """Per grid time, the index of the latest message at or before it and no older than
    `max_age_ns`, -1 if none."""
    out = np.full(grid_ns.shape, -1, dtype=np.int64)
    if len(times_ns) == 0 or len(grid_ns) == 0:
        return out
    t, order = _sorted(times_ns)
    idx = np.searchsorted(t, grid_ns, side="right") - 1
    ok = idx >= 0
    age = grid_ns - t[np.maximum(idx, 0)]
    ok &= age <= max_age_ns
    out[ok] = order[idx[ok]]
    return out


def held(
    times_ns: np.ndarray,
    values: np.ndarray,
    grid_ns: np.ndarray,
    timeout_ns: int,
    limits: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Commands held from each message until the next one or until `timeout_ns` has passed,
    then zero, clipped to +-limits. Returns (values at the grid (G, D), held mask (G,), number
    of clipped values)."""
    values = np.asarray(values, dtype=np.float64).reshape(len(times_ns), -1)
    dim = values.shape[1] if values.ndim == 2 else 1
    out = np.zeros((len(grid_ns), dim), dtype=np.float64)
    idx = asof(times_ns, grid_ns, timeout_ns)
    live = idx >= 0
    out[live] = values[idx[live]]
    clipped = 0
    if limits is not None:
        lim = np.asarray(limits, dtype=np.float64)
        clipped = int(np.count_nonzero(np.abs(out) > lim))
        out = np.clip(out, -lim, lim)
    return out, live, clipped


# ----------------------------------------------------------------------------- streaming
@dataclass
class _Candidate:
    dist: int
    time_ns: int
    item: Any


@dataclass
class NearestSelector:
    """Streaming `nearest` on the epoch grid of `period_ns`: offer messages in arrival order,
    get back (grid index k, item) once no later message can be nearer to k*period. Only the
    best candidate per grid time is held, so a stream is never kept whole in memory.

    Messages may arrive out of time order by up to `reorder_ns` (bag order vs. stamp order).
    """

    period_ns: int
    tol_ns: int
    reorder_ns: int = NS // 4
    _pending: dict[int, _Candidate] = field(default_factory=dict)
    _latest_ns: int = np.iinfo(np.int64).min
    offered: int = 0

    def offer(self, time_ns: int, item: Any) -> list[tuple[int, Any]]:
        self.offered += 1
        p, tol = self.period_ns, self.tol_ns
        for k in range(-(-(time_ns - tol) // p), (time_ns + tol) // p + 1):
            dist = abs(time_ns - k * p)
            if dist > tol:
                continue
            best = self._pending.get(k)
            if best is None or (dist, time_ns) < (best.dist, best.time_ns):
                self._pending[k] = _Candidate(dist, time_ns, item)
        self._latest_ns = max(self._latest_ns, time_ns)
        return self._finalize(self._latest_ns - self.reorder_ns)

    def _finalize(self, horizon_ns: int) -> list[tuple[int, Any]]:
        done = [k for k in self._pending if k * self.period_ns + self.tol_ns < horizon_ns]
        return [(k, self._pending.pop(k)) for k in sorted(done)]

    def flush(self) -> list[tuple[int, Any]]:
        out = [(k, self._pending.pop(k)) for k in sorted(self._pending)]
        return out

    @staticmethod
    def unwrap(done: list[tuple[int, Any]]) -> Iterator[tuple[int, int, Any]]:
        """(k, chosen message time, item) of finalized candidates."""
        for k, cand in done:
            yield k, cand.time_ns, cand.item


# ---------------------------------------------------------------------------------- gaps
def find_gaps(
    times_ns: np.ndarray, start_ns: int, end_ns: int, max_gap_ns: int
) -> list[dict[str, float]]:
    """Intervals longer than `max_gap_ns` without a message inside [start_ns, end_ns] (seconds
    relative to start_ns)."""
    t = np.sort(np.asarray(times_ns, dtype=np.int64))
    t = t[(t >= start_ns) & (t <= end_ns)]
    edges = np.concatenate([[start_ns], t, [end_ns]])
    d = np.diff(edges)
    big = np.flatnonzero(d > max_gap_ns)
    return [
        {"at_s": round((int(edges[i]) - start_ns) / NS, 3), "length_s": round(int(d[i]) / NS, 3)}
        for i in big
    ]


def dropped_frames(times_ns: np.ndarray, period_ns: int) -> int:
    """Frames missing between consecutive messages, assuming a constant `period_ns`."""
    if period_ns <= 0 or len(times_ns) < 2:
        return 0
    d = np.diff(np.sort(np.asarray(times_ns, dtype=np.int64)))
    missing = np.rint(d / period_ns).astype(np.int64) - 1
    return int(np.clip(missing, 0, None).sum())


def segments(grid_ns: np.ndarray, keep: np.ndarray, max_gap_ns: int) -> list[np.ndarray]:
    """Indices of kept grid steps, split where consecutive kept steps are > max_gap_ns apart."""
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return []
    t = grid_ns[idx]
    cuts = np.flatnonzero(np.diff(t) > max_gap_ns) + 1
    return [part for part in np.split(idx, cuts) if part.size]
