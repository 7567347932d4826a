"""tf2_msgs/TFMessage transforms -> the pose of one frame in another at any time: a small TF buffer.

A transform parent -> child (geometry_msgs/TransformStamped: `header.frame_id` the parent,
`child_frame_id` the child) is the child frame's pose in the parent frame: p_parent = R p_child +
t, metres. Static transforms (`/tf_static`, latched) hold at any time, the latest one per edge
winning; dynamic ones (`/tf`) are known at their stamps. A lookup walks the tree from one frame
to the other (up and down: an edge may be traversed child -> parent, inverted) and, per dynamic
edge, interpolates between the two neighbouring stamps (translation linearly, rotation by slerp)
when they are at most `max_gap_s` apart; within one message period before the first or after the
last stamp the end value is held; anything else is no transform, named with the frames and the
time. Poses are (x, y, z, qw, qx, qy, qz) as in `geohat_data/pose.py`; ROS writes quaternions
x, y, z, w.

`TFRecords` gathers a recording's TF messages in bag order; `TFRecords.buffer` puts the dynamic
stamps on the recorder clock (`align`'s rules, per edge) and builds the `TransformBuffer`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geohat_data.pose import pose_inv, pose_mul, pose_to_matrix, quat_normalize, quat_slerp
from geohat_data.sources.bags import align
from geohat_data.sources.bags.align import NS

TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


class TFError(ValueError):
    """A transform the buffer cannot give; the message names the frames (and the time)."""


def frame_name(frame_id: str) -> str:
    """A frame id as tf2 compares them: without ROS1's leading slash."""
    return str(frame_id).lstrip("/")


def transform_pose(transform: Any) -> np.ndarray:
    """(7,) pose of a geometry_msgs/Transform (its quaternion x, y, z, w reordered to w first,
    normalized: recorders round them)."""
    t, r = transform.translation, transform.rotation
    q = quat_normalize(np.array([r.w, r.x, r.y, r.z], dtype=np.float64))
    return np.array([t.x, t.y, t.z, *q], dtype=np.float64)


@dataclass
class Edge:
    """One parent -> child transform: constant (static) or sampled at sorted unique stamps."""

    parent: str
    child: str
    static: bool
    times_ns: np.ndarray  # (N,) int64, sorted, unique; empty for a static edge
    poses: np.ndarray  # (N, 7) child in parent; (1, 7) for a static edge
    period_ns: int = 0  # median spacing of the stamps: how long an end value is held

    @property
    def label(self) -> str:
        return f"{self.parent} -> {self.child}"

    def at(self, times_ns: np.ndarray, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(poses (Q, 7), ok (Q,)) at the query times; a pose is IDENTITY where not ok."""
        q = np.asarray(times_ns, dtype=np.int64)
        if self.static:
            return np.broadcast_to(self.poses[0], (q.size, 7)).copy(), np.ones(q.size, bool)
        t, n = self.times_ns, len(self.times_ns)
        out = np.broadcast_to(IDENTITY, (q.size, 7)).copy()
        i = np.searchsorted(t, q, side="right") - 1  # the last stamp at or before each query
        hold_ns = min(self.period_ns, max_gap_ns)
        exact = (i >= 0) & (t[np.clip(i, 0, n - 1)] == q)
        before = i < 0
        after = (i == n - 1) & ~exact
        inside = ~exact & ~before & ~after
        ok = exact.copy()
        ok[before] = t[0] - q[before] <= hold_ns
        ok[after] = q[after] - t[-1] <= hold_ns
        out[exact] = self.poses[i[exact]]
        out[before & ok] = self.poses[0]
        out[after & ok] = self.poses[-1]
        lo = i[inside]
        hi = lo + 1
        span = t[hi] - t[lo]
        near = span <= max_gap_ns
        lo, hi, span = lo[near], hi[near], span[near]
        w = (q[inside][near] - t[lo]) / span
        a, b = self.poses[lo], self.poses[hi]
        mid = np.empty((lo.size, 7))
        mid[:, :3] = a[:, :3] + w[:, None] * (b[:, :3] - a[:, :3])
        mid[:, 3:] = quat_slerp(a[:, 3:], b[:, 3:], w)
        where = np.flatnonzero(inside)[near]
        out[where] = mid
        ok[where] = True
        return out, ok

    def why_not(self, time_ns: int, max_gap_ns: int, origin_ns: int) -> str:
        """Why the edge has no transform at `time_ns` (seconds relative to `origin_ns`)."""
        t = self.times_ns

        def s(x: int) -> str:
            return f"{(int(x) - origin_ns) / NS:.3f} s"  # into the recording (its origin)

        if time_ns < t[0] or time_ns > t[-1]:
            return (
                f"TF {self.label}: no transform at {s(time_ns)}, outside its recorded span "
                f"{s(t[0])}..{s(t[-1])} ({len(t)} messages; an end is held for one message "
                f"period, {min(self.period_ns, max_gap_ns) / 1e6:.1f} ms)"
            )
        i = int(np.searchsorted(t, time_ns, side="right")) - 1
        return (
            f"TF {self.label}: no transform at {s(time_ns)}, inside a gap of "
            f"{(int(t[i + 1]) - int(t[i])) / NS:.3f} s between messages at {s(t[i])} and "
            f"{s(t[i + 1])} (longer than tf.max_gap_s {max_gap_ns / NS:g} s)"
        )


class TransformBuffer:
    """A recording's TF tree (every child has one parent) with lookups at any times."""

    def __init__(self, *, max_gap_s: float = 0.1, origin_ns: int = 0) -> None:
        self.max_gap_ns = int(round(max_gap_s * NS))
        self.origin_ns = int(origin_ns)  # error messages give times relative to this
        self.edges: dict[str, Edge] = {}  # child -> its edge from the parent

    def _claim(self, parent: str, child: str, static: bool) -> None:
        if parent == child:
            raise TFError(f"TF {parent} -> {child}: a frame cannot be its own parent")
        have = self.edges.get(child)
        if have is not None and (have.parent != parent or have.static != static):
            kind = {True: "static", False: "dynamic"}
            raise TFError(
                f"TF frame {child} has two parents: {have.parent} ({kind[have.static]}) and "
                f"{parent} ({kind[static]}); a TF tree gives every frame one parent"
            )

    def add_static(self, parent: str, child: str, pose: np.ndarray) -> None:
        """A static transform (the latest one of an edge wins, as with a latched topic)."""
        parent, child = frame_name(parent), frame_name(child)
        self._claim(parent, child, True)
        self.edges[child] = Edge(
            parent, child, True, np.zeros(0, np.int64), np.asarray(pose, np.float64).reshape(1, 7)
        )

    def add_dynamic(self, parent: str, child: str, times_ns: np.ndarray, poses: np.ndarray) -> None:
        """A dynamic transform sampled at `times_ns` (any order; of equal stamps the last
        given wins, as a republished transform replaces the earlier one)."""
        parent, child = frame_name(parent), frame_name(child)
        self._claim(parent, child, False)
        times = np.asarray(times_ns, dtype=np.int64)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 7)
        if times.size == 0:
            raise TFError(f"TF {parent} -> {child}: no messages")
        order = np.argsort(times, kind="stable")
        times, poses = times[order], poses[order]
        last = np.append(times[1:] != times[:-1], True)  # the last of each run of equal stamps
        times, poses = times[last], poses[last]
        period = int(np.median(np.diff(times))) if times.size >= 2 else 0
        self.edges[child] = Edge(parent, child, False, times, poses, period)

    # ------------------------------------------------------------------------- the tree
    def frames(self) -> list[str]:
        return sorted(
            {e.child for e in self.edges.values()} | {e.parent for e in self.edges.values()}
        )

    def chain(self, target: str, source: str) -> list[tuple[Edge, bool]]:
        """The edges from `target` to `source` frame, each with True where walked parent ->
        child (its transform as recorded) and False where walked child -> parent (inverted)."""
        target, source = frame_name(target), frame_name(source)
        frames = self.frames()
        for frame in (target, source):
            if frame not in frames:
                raise TFError(
                    f"TF frame {frame} is not in the recording's TF tree (frames: {frames})"
                )
        links: dict[str, list[tuple[str, Edge, bool]]] = {}
        for e in self.edges.values():
            links.setdefault(e.parent, []).append((e.child, e, True))
            links.setdefault(e.child, []).append((e.parent, e, False))
        came: dict[str, tuple[str, Edge, bool] | None] = {target: None}
        todo = deque([target])
        while todo and source not in came:
            here = todo.popleft()
            for there, edge, forward in links.get(here, []):
                if there not in came:
                    came[there] = (here, edge, forward)
                    todo.append(there)
        if source not in came:
            raise TFError(
                f"TF frames {target} and {source} are not connected: {target}'s tree holds "
                f"{sorted(came)}, the other frames are {sorted(set(frames) - set(came))}"
            )
        path: list[tuple[Edge, bool]] = []
        here = source
        while came[here] is not None:
            prev, edge, forward = came[here]  # type: ignore[misc]
            path.append((edge, forward))
            here = prev
        return path[::-1]

    # ----------------------------------------------------------------------- lookups
    def try_lookup(
        self, target: str, source: str, times_ns: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, str | None]:
        """(poses (Q, 4, 4) of `source` in `target` (p_target = T p_source; identity where
        not known), known mask (Q,), why the first unknown one is not known or None). A frame
        missing from the tree or frames not connected raise TFError."""
        q = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        pose = np.broadcast_to(IDENTITY, (q.size, 7)).copy()
        ok = np.ones(q.size, dtype=bool)
        first_bad: tuple[int, Edge] | None = None
        for edge, forward in self.chain(target, source):
            p, good = edge.at(q, self.max_gap_ns)
            pose = pose_mul(pose, p if forward else pose_inv(p))
            bad = ok & ~good
            if bad.any():
                i = int(np.argmax(bad))
                if first_bad is None or i < first_bad[0]:
                    first_bad = (i, edge)
            ok &= good
        pose[~ok] = IDENTITY
        why = None
        if first_bad is not None:
            i, edge = first_bad
            why = edge.why_not(int(q[i]), self.max_gap_ns, self.origin_ns)
        return pose_to_matrix(pose), ok, why

    def lookup(self, target: str, source: str, times_ns: np.ndarray) -> np.ndarray:
        """(Q, 4, 4) poses of `source` in `target` at every query time, or a TFError naming
        the edge and the time of the first one that is not known."""
        mats, _, why = self.try_lookup(target, source, times_ns)
        if why is not None:
            raise TFError(f"no transform {target} -> {source}: {why}")
        return mats

    def describe(self) -> list[dict[str, Any]]:
        """Every edge: parent, child, static or dynamic, messages, rate, span and longest
        interval (s, relative to origin)."""
        out = []
        for e in sorted(self.edges.values(), key=lambda e: (e.parent, e.child)):
            row: dict[str, Any] = {"parent": e.parent, "child": e.child, "static": e.static}
            if not e.static:
                t = e.times_ns
                row.update(
                    messages=int(t.size),
                    rate_hz=round(NS / e.period_ns, 3) if e.period_ns else None,
                    first_s=round((int(t[0]) - self.origin_ns) / NS, 3),
                    last_s=round((int(t[-1]) - self.origin_ns) / NS, 3),
                    max_interval_s=round(int(np.diff(t).max()) / NS, 3) if t.size > 1 else None,
                )
            out.append(row)
        return out


# ---------------------------------------------------------------------------- from a bag
@dataclass
class _Samples:
    stamps: list[int] = field(default_factory=list)
    bags: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)


@dataclass
class TFRecords:
    """A recording's TF messages as read, in bag order: static transforms (latest per edge)
    and each dynamic edge's stamps, bag times and poses."""

    static: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    dynamic: dict[tuple[str, str], _Samples] = field(default_factory=dict)
    messages: int = 0

    def message(self, msg: Any, bag_ns: int, *, static: bool) -> None:
        """One TFMessage (rosbags' or `lowdim`'s: `transforms[i].header.stamp`, `.frame_id`,
        `.child_frame_id`, `.transform.translation` / `.rotation`)."""
        self.messages += 1
        for tr in msg.transforms:
            key = (frame_name(tr.header.frame_id), frame_name(tr.child_frame_id))
            pose = transform_pose(tr.transform)
            if static:
                self.static[key] = pose
                continue
            s = self.dynamic.setdefault(key, _Samples())
            s.stamps.append(int(tr.header.stamp.sec) * NS + int(tr.header.stamp.nanosec))
            s.bags.append(int(bag_ns))
            s.poses.append(pose)

    def buffer(
        self,
        *,
        use_header_stamps: bool,
        max_clock_offset_ns: int,
        max_jump_ns: int,
        reference_latency_ns: int,
        max_gap_s: float,
        origin_ns: int = 0,
    ) -> tuple[TransformBuffer, dict[str, Any]]:
        """(the TransformBuffer, per dynamic edge its clock fit) with every dynamic stamp put on
        the recorder clock as any other stream's (`align`: usable stamps as they are, zero /
        backwards / jumping ones at bag time minus the edge's latency, a foreign clock
        re-based onto the recording's `reference_latency_ns`). TFError on a tree that is not
        one (a frame with two parents)."""
        buf = TransformBuffer(max_gap_s=max_gap_s, origin_ns=origin_ns)
        for (parent, child), pose in self.static.items():
            buf.add_static(parent, child, pose)
        clocks: dict[str, Any] = {}
        for (parent, child), s in self.dynamic.items():
            stamps = np.asarray(s.stamps, np.int64)
            bags = np.asarray(s.bags, np.int64)
            fit = align.fit_clock(
                stamps,
                bags,
                has_header=use_header_stamps,
                max_clock_offset_ns=max_clock_offset_ns,
                max_jump_ns=max_jump_ns,
            )
            align.set_reference_latency([fit], reference_latency_ns)
            times, flags = align.corrected_times(stamps, bags, fit)
            buf.add_dynamic(parent, child, times, np.stack(s.poses))
            clocks[f"{parent} -> {child}"] = {
                **fit.to_dict(),
                "time_sources": align.flag_counts(flags),
            }
        return buf, clocks
