"""The alignment rules on their own: clocks, grid, nearest / as-of / held lookups, the
streaming selector (same choices as the batch rule), gaps and segments.

Each rule is checked against a brute-force reading of its definition on random streams.
"""

from __future__ import annotations

import numpy as np
import pytest

from geohat_data.sources.bags import align

NS = align.NS
MS = 1_000_000


def _brute_nearest(times: np.ndarray, t: int, tol: int) -> int:
    best, best_key = -1, None
    for i, x in enumerate(times):
        d = abs(int(x) - t)
        if d <= tol and (best_key is None or (d, int(x), i) < best_key):
            best, best_key = i, (d, int(x), i)
    return best


def _brute_asof(times: np.ndarray, t: int, max_age: int) -> int:
    best = -1
    for i, x in enumerate(times):
        if x <= t and t - x <= max_age and (best < 0 or x >= times[best]):
            best = i
    return best


def test_grid_is_epoch_aligned_inside_the_window() -> None:
    g = align.make_grid(1_000_000_123 * NS + 40 * MS, 1_000_000_124 * NS + 960 * MS, 100 * MS)
    assert g[0] % (100 * MS) == 0 and g[0] >= 1_000_000_123 * NS + 40 * MS
    assert g[-1] <= 1_000_000_124 * NS + 960 * MS and np.all(np.diff(g) == 100 * MS)
    assert len(g) == 19
    assert align.make_grid(10 * MS, 50 * MS, 100 * MS).size == 0


@pytest.mark.parametrize("seed", range(5))
def test_nearest_and_asof_follow_their_definitions(seed: int) -> None:
    rng = np.random.default_rng(seed)
    times = np.sort(rng.integers(0, 2 * NS, 60)).astype(np.int64)
    times = rng.permutation(np.concatenate([times, times[:3]]))  # unsorted, with duplicates
    grid = align.make_grid(0, 2 * NS, 100 * MS)
    tol, age = 17 * MS, 40 * MS
    near = align.nearest(times, grid, tol)
    got = align.asof(times, grid, age)
    for j, t in enumerate(grid):
        bn = _brute_nearest(times, int(t), tol)
        assert (near[j] == -1) == (bn == -1)
        if bn >= 0:
            assert abs(times[near[j]] - t) == abs(times[bn] - t) and times[near[j]] <= times[bn]
        ba = _brute_asof(times, int(t), age)
        assert (got[j] == -1) == (ba == -1)
        if ba >= 0:
            assert times[got[j]] == times[ba]


def test_nearest_breaks_ties_towards_the_earlier_frame() -> None:
    times = np.array([90, 110], dtype=np.int64) * MS
    assert align.nearest(times, np.array([100 * MS]), 10 * MS)[0] == 0


@pytest.mark.parametrize("seed", range(6))
def test_streaming_selector_matches_batch_nearest(seed: int) -> None:
    rng = np.random.default_rng(seed)
    period = NS // 30
    n = 150
    t = np.arange(n) * period + rng.normal(0, 3 * MS, n).astype(np.int64)
    t = t[rng.random(n) > 0.1]  # dropped frames
    # arrival order differs from time order by latency jitter
    arrival = np.argsort(t + rng.integers(0, 25 * MS, len(t)), kind="stable")
    tol = period // 2
    sel = align.NearestSelector(100 * MS, tol)
    chosen: dict[int, int] = {}
    for i in arrival:
        for k, _, item in align.NearestSelector.unwrap(sel.offer(int(t[i]), int(i))):
            assert k not in chosen
            chosen[k] = item
    for k, _, item in align.NearestSelector.unwrap(sel.flush()):
        chosen[k] = item
    grid = align.make_grid(int(t.min()) - NS, int(t.max()) + NS, 100 * MS)
    ref = align.nearest(t, grid, tol)
    for k_time, r in zip(grid, ref, strict=True):
        k = int(k_time // (100 * MS))
        assert chosen.get(k, -1) == (int(r) if r >= 0 else -1), k


def test_held_commands_time_out_to_zero_and_are_clipped() -> None:
    times = np.array([0, 50, 100, 900], dtype=np.int64) * MS
    values = np.array([[0.1, 0.2], [0.3, -0.5], [0.05, 0.0], [-0.4, 0.1]])
    grid = np.array([0, 60, 100, 550, 650, 1000, 1500], dtype=np.int64) * MS
    out, live, clipped = align.held(times, values, grid, 500 * MS, np.array([0.2, 0.3]))
    assert np.allclose(
        out,
        [[0.1, 0.2], [0.2, -0.3], [0.05, 0.0], [0.05, 0.0], [0, 0], [-0.2, 0.1], [0, 0]],
    )
    assert live.tolist() == [True, True, True, True, False, True, False]
    assert clipped == 3  # 0.3 and -0.5 at 60 ms, -0.4 at 1000 ms


def test_clock_fit_detects_a_foreign_clock_and_rebases_it() -> None:
    rng = np.random.default_rng(0)
    true = np.arange(90) * (NS // 30) + 10 * NS
    lat = rng.integers(15 * MS, 35 * MS, 90)
    bag = true + lat
    synced = align.fit_clock(
        true, bag, has_header=True, max_clock_offset_ns=NS // 2, max_jump_ns=NS
    )
    foreign = align.fit_clock(
        true + 2500 * MS, bag, has_header=True, max_clock_offset_ns=NS // 2, max_jump_ns=NS
    )
    assert not synced.foreign and 15 * MS <= synced.latency_ns <= 20 * MS
    assert foreign.foreign and abs(foreign.latency_ns + 2500 * MS - synced.latency_ns) < 5 * MS
    assert abs(synced.period_ns - NS // 30) < MS
    align.set_reference_latency([foreign], align.reference_latency([synced, foreign]))
    times, flags = align.corrected_times(true + 2500 * MS, bag, foreign)
    assert np.all(flags == align.TIME_HEADER)
    assert np.abs(times - true).max() < 5 * MS  # back on the recorder clock


def test_unusable_stamps_fall_back_to_bag_time() -> None:
    true = np.arange(40, dtype=np.int64) * 10 * MS + 5 * NS
    bag = true + 2 * MS
    stamps = true.copy()
    stamps[5] = 0  # no stamp
    stamps[10:13] -= 3 * NS  # clock stepped back for three messages
    stamps[20] += 2 * NS  # a glitch forward
    fit = align.fit_clock(stamps, bag, has_header=True, max_clock_offset_ns=NS // 2, max_jump_ns=NS)
    times, flags = align.corrected_times(stamps, bag, fit)
    assert flags[5] == align.TIME_ZERO_STAMP and flags[20] == align.TIME_JUMP
    assert set(flags[10:13]) == {align.TIME_JUMP}  # 3 s back is also a jump of the latency
    assert np.abs(times - true).max() <= 1 * MS
    # a small step back (under the jump limit) is caught by the running maximum
    stamps2 = true.copy()
    stamps2[30] = true[28]
    times2, flags2 = align.corrected_times(stamps2, bag, fit)
    assert flags2[30] == align.TIME_BACKWARDS and abs(times2[30] - true[30]) <= MS
    # the streaming clock agrees message by message
    clock = align.StreamClock(fit)
    assert [clock.time(int(s), int(b)) for s, b in zip(stamps, bag, strict=True)] == times.tolist()
    assert clock.counts[align.TIME_ZERO_STAMP] == 1
    # no header: bag time
    t, f = align.corrected_times(stamps, bag, align.ClockFit(has_header=False))
    assert np.array_equal(t, bag) and np.all(f == align.TIME_NO_HEADER)


def test_gaps_dropped_frames_and_segments() -> None:
    period = NS // 30
    t = np.arange(60, dtype=np.int64) * period
    t = np.delete(t, [10, 11, 30])
    assert align.dropped_frames(t, period) == 3
    t2 = np.concatenate([t[t < NS // 2], t[t >= NS // 2] + NS])  # a 1 s hole
    gaps = align.find_gaps(t2, 0, int(t2.max()), NS // 2)
    assert len(gaps) == 1 and gaps[0]["length_s"] == pytest.approx(1.0 + period / NS, abs=0.01)
    grid = np.arange(30, dtype=np.int64) * 100 * MS
    keep = np.ones(30, dtype=bool)
    keep[[3]] = False  # one dropped step: no split (200 ms apart)
    keep[10:17] = False  # 800 ms without data: split
    parts = align.segments(grid, keep, NS // 2)
    assert [p.tolist()[:2] for p in parts] == [[0, 1], [17, 18]] and [p.size for p in parts] == [
        9,
        13,
    ]
