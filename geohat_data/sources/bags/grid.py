"""A recording's streams on its 10 Hz time grid: the window every required stream covers, the
chosen image per grid time, state (as-of the followers' arm and gripper, base state), actions
(commands as-of, the next state where stale, held base commands) and, with TF, each camera's
pose at its chosen frame's time, dropping the steps that lack a required value. The rules
themselves (as-of, nearest, held) are `align`'s; TF lookups are `tf`'s."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.sources.bags import align
from geohat_data.sources.bags.align import NS
from geohat_data.sources.bags.images import ImageStream
from geohat_data.sources.bags.reader import BagError
from geohat_data.sources.bags.streams import LowDim, RecordingStreams
from geohat_data.sources.bags.tf import TFError
from geohat_data.sources.bags.topic_map import BagMap


@dataclass
class Grid:
    """Grid times and which steps still have every required value (with the reasons)."""

    times: np.ndarray
    start_ns: int
    end_ns: int
    keep: np.ndarray = field(init=False)
    dropped: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keep = np.ones(len(self.times), dtype=bool)

    def require(self, reason: str, ok: np.ndarray) -> None:
        """Drop the steps where `ok` is False, counting each dropped step once (first reason)."""
        miss = self.keep & ~np.asarray(ok, dtype=bool)
        if miss.any():
            self.dropped[reason] = self.dropped.get(reason, 0) + int(miss.sum())
        self.keep &= ~miss


@dataclass
class Follower:
    """A follower stream (arm joints or gripper) with its values in dataset units."""

    stream: LowDim
    values: np.ndarray
    max_age_s: float
    velocities: np.ndarray | None = None
    velocity_source: str = ""


def normalize_gripper(raw: np.ndarray, rng: list[float]) -> np.ndarray:
    """Raw gripper values -> 0 (closed) .. 1 (open) from the map's [closed, open] range."""
    closed, opened = float(rng[0]), float(rng[1])
    return np.clip((raw - closed) / (opened - closed), 0.0, 1.0)


def make_grid(
    path: Path, images: dict[str, ImageStream], required: list[LowDim], period_ns: int
) -> Grid:
    """The grid over the window every required stream covers."""
    firsts, lasts = [], []
    for st in images.values():
        if st.first_ns is None:
            raise BagError(path, f"no frame of {st.role} could be timed", st.topic)
        firsts.append(st.first_ns)
        lasts.append(st.last_ns)
    for ld in required:
        firsts.append(int(ld.times.min()))
        lasts.append(int(ld.times.max()))
    start_ns, end_ns = max(firsts), min(lasts)
    grid = align.make_grid(start_ns, end_ns, period_ns)
    if grid.size == 0:
        spans = ", ".join(
            f"{s.role} {(s.first_ns - start_ns) / NS:+.2f}..{(s.last_ns - start_ns) / NS:+.2f} s"
            for s in images.values()
        )
        raise BagError(
            path,
            f"the required streams never overlap in time (no common window): {spans}",
        )
    return Grid(grid, start_ns, end_ns)


def images_on_grid(
    path: Path, images: dict[str, ImageStream], g: Grid, period_ns: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(rgb per camera, small depth per camera, chosen frame time per stream) on the grid."""
    ks = (g.times // period_ns).tolist()
    rgb: dict[str, np.ndarray] = {}
    depth: dict[str, np.ndarray] = {}
    chosen: dict[str, np.ndarray] = {}
    for role, st in images.items():
        if not st.frames:
            raise BagError(path, f"no {role} frame near any grid time", st.topic)
        hits = [st.frames.get(k) for k in ks]
        g.require(f"no {role} frame within tolerance", np.array([h is not None for h in hits]))
        chosen[role] = np.array([h[0] if h else 0 for h in hits], dtype=np.int64)
        sample = next(iter(st.frames.values()))[1]
        arr = np.zeros((len(ks), *sample.shape), dtype=sample.dtype)
        for i, hit in enumerate(hits):
            if hit is not None:
                arr[i] = hit[1]
        (rgb if st.kind == "color" else depth)[st.camera] = arr
    return rgb, depth, chosen


def asof_values(
    ld: LowDim, values: np.ndarray, times: np.ndarray, max_age_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """(values as-of `times`, 0 where missing; found mask)."""
    i = align.asof(ld.times, times, int(float(max_age_s) * NS))
    ok = i >= 0
    out = np.zeros((len(times), *values.shape[1:]))
    out[ok] = values[i[ok]]
    return out, ok


def followers(spec: dict[str, Any], lowdim: dict[str, LowDim]) -> dict[str, Follower]:
    """The follower's arm and gripper streams with their values (state and fallbacks)."""
    js = lowdim["arm.state"]
    q_all = np.asarray(js.values, dtype=np.float64)
    dq_all = np.asarray(js.extra, dtype=np.float64)
    vel_source = "recorded"
    if not np.all(np.isfinite(dq_all)):
        # The driver left JointState.velocity empty: differentiate the positions.
        vel_source = "differentiated"
        order = np.argsort(js.times, kind="stable")
        t_s = js.times[order] / NS
        dq_sorted = np.zeros_like(q_all)
        if len(t_s) >= 2 and np.all(np.diff(t_s) > 0):
            dq_sorted = np.gradient(q_all[order], t_s, axis=0)
        dq_all = np.empty_like(dq_sorted)
        dq_all[order] = dq_sorted
    grip_spec = spec["gripper"]["state"]
    gs = lowdim["gripper.state"]
    g_all = normalize_gripper(np.asarray(gs.values, np.float64)[:, 0], grip_spec["range"])
    return {
        "arm": Follower(js, q_all, spec["arm"]["state"].get("max_age_s", 0.05), dq_all, vel_source),
        "gripper": Follower(gs, g_all, grip_spec.get("max_age_s", 0.2)),
    }


def state_on_grid(
    spec: dict[str, Any], lowdim: dict[str, LowDim], g: Grid, follow: dict[str, Follower]
) -> tuple[np.ndarray, dict[str, Any]]:
    """(state (G, 2n + 3): joint positions, gripper, joint velocities, base velocity;
    report)."""
    arm, grip_f = follow["arm"], follow["gripper"]
    q, ok = asof_values(arm.stream, arm.values, g.times, arm.max_age_s)
    g.require("arm state older than max_age_s", ok)
    dq, _ = asof_values(arm.stream, arm.velocities, g.times, arm.max_age_s)
    grip, ok = asof_values(grip_f.stream, grip_f.values, g.times, grip_f.max_age_s)
    g.require("gripper state older than max_age_s", ok)

    base_state, source = np.zeros((len(g.times), 2)), "none (zeros)"
    if "base.state" in lowdim:
        bs = lowdim["base.state"]
        age = spec["base"]["state"].get("max_age_s", 0.2)
        base_state, ok = asof_values(bs, np.asarray(bs.values, np.float64), g.times, age)
        g.require("base state older than max_age_s", ok)
        source = bs.topic
    state = np.concatenate([q, grip[:, None], dq, base_state], axis=1)
    return state, {"base_state": source, "joint_velocity": arm.velocity_source}


def actions_on_grid(
    path: Path,
    bag_map: BagMap,
    lowdim: dict[str, LowDim],
    g: Grid,
    follow: dict[str, Follower],
) -> tuple[np.ndarray, dict[str, Any]]:
    """(action (G, n + 3): joint targets, gripper target, base velocity; report)."""
    nxt_times = g.times + bag_map.grid_period_ns
    parts, report = _follower_actions(bag_map.spec, lowdim, g, follow, nxt_times)
    base_action, report["base"] = _base_actions(path, bag_map.spec, lowdim, g, nxt_times)
    return np.concatenate([*parts, base_action], axis=1), report


def _follower_actions(
    spec: dict[str, Any],
    lowdim: dict[str, LowDim],
    g: Grid,
    follow: dict[str, Follower],
    nxt_times: np.ndarray,
) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Arm and gripper actions (each (G, d)): the command as-of, else the next state."""
    report: dict[str, Any] = {}
    parts = []
    for part in ("arm", "gripper"):
        f = follow[part]
        nxt, nxt_ok = asof_values(f.stream, f.values, nxt_times, f.max_age_s)
        cmd_spec = spec[part].get("command") or {}
        ld = lowdim.get(f"{part}.command")
        if spec["actions"][part] == "next_state" or ld is None:
            why = "configured" if ld is not None else "no command topic in the bag"
            action, ok = nxt, nxt_ok
            report[part] = {"source": f"next_state ({why})", "fallback_steps": int(ok.sum())}
        else:
            values = np.asarray(ld.values, dtype=np.float64)
            if part == "gripper":
                values = normalize_gripper(values[:, 0], cmd_spec["range"])
            action, fresh = asof_values(ld, values, g.times, cmd_spec.get("max_age_s", 0.2))
            # A stale command: the follower's state one step later is what was reached.
            use_next = ~fresh & nxt_ok
            action[use_next] = nxt[use_next]
            ok = fresh | nxt_ok
            report[part] = {"source": ld.topic, "fallback_steps": int(use_next.sum())}
        g.require(f"no {part} action (command stale and no next state)", ok)
        parts.append(action.reshape(len(g.times), -1))
    return parts, report


def _base_actions(
    path: Path, spec: dict[str, Any], lowdim: dict[str, LowDim], g: Grid, nxt_times: np.ndarray
) -> tuple[np.ndarray, dict[str, Any]]:
    """Base action (G, 2): the next base state, the held command, or zeros; its report."""
    base = spec["base"]
    limits = np.array([base["max_linear_mps"], base["max_angular_radps"]])
    if spec["actions"]["base"] == "next_state":
        if "base.state" not in lowdim:
            raise BagError(path, "actions.base is next_state but the bag has no base state topic")
        bs = lowdim["base.state"]
        raw, ok = asof_values(
            bs,
            np.asarray(bs.values, np.float64),
            nxt_times,
            base["state"].get("max_age_s", 0.2),
        )
        g.require("no base action (no next base state)", ok)
        clipped = int(np.count_nonzero(np.abs(raw) > limits))
        base_action = np.clip(raw, -limits, limits)
        return base_action, {"source": f"next_state ({bs.topic})", "clipped_values": clipped}
    if "base.command" in lowdim:
        bc = lowdim["base.command"]
        timeout_ns = int(float(base["command"].get("timeout_s", 0.5)) * NS)
        base_action, live, clipped = align.held(
            bc.times, np.asarray(bc.values, dtype=np.float64), g.times, timeout_ns, limits
        )
        return base_action, {
            "source": bc.topic,
            "held_steps": int((live & g.keep).sum()),
            "zero_after_timeout_steps": int((~live & g.keep).sum()),
            "clipped_values": clipped,
        }
    return np.zeros((len(g.times), 2)), {
        "source": "none (zeros): no base command topic in the bag",
        "clipped_values": 0,
    }


def camera_poses_on_grid(
    path: Path,
    bag_map: BagMap,
    streams: RecordingStreams,
    chosen: dict[str, np.ndarray],
    g: Grid,
) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, np.ndarray]]:
    """(camera -> (G, 4, 4) pose of its optical frame in the base frame at the time of the
    colour frame each grid step took (identity where dropped), the TF report, "tf <edge>" ->
    the times of each dynamic edge the poses use, for the gap report). The dynamic stamps go on
    the recorder clock like the low-dimensional streams' (call after `time_lowdim`). A step
    without a pose is dropped; a frame missing from the TF tree, frames not connected, or a
    camera without a pose at any step is a BagError naming the frames."""
    tf, records = bag_map.tf, streams.tf
    assert tf is not None and records is not None
    where = "/".join(topic for topic, _, _ in streams.tf_topics)
    lowdim_fits = [ld.fit for ld in streams.lowdim.values() if ld.fit is not None]
    try:
        buf, clocks = records.buffer(
            use_header_stamps=bag_map.use_header_stamps,
            max_clock_offset_ns=bag_map.max_clock_offset_ns,
            max_jump_ns=bag_map.max_stamp_jump_ns,
            reference_latency_ns=align.reference_latency(lowdim_fits),
            max_gap_s=float(tf["max_gap_s"]),
            origin_ns=streams.start_ns,
        )
    except TFError as exc:
        raise BagError(path, str(exc), where) from exc
    base = tf["base_frame"]
    poses: dict[str, np.ndarray] = {}
    cameras: dict[str, Any] = {}
    used: dict[str, np.ndarray] = {}
    for cam, frame in bag_map.optical_frames().items():
        try:
            chain = buf.chain(base, frame)
        except TFError as exc:
            raise BagError(path, f"no pose of the {cam} camera: {exc}", where) from exc
        want = g.keep.copy()
        mats = np.broadcast_to(np.eye(4), (len(g.times), 4, 4)).copy()
        found = np.zeros(len(g.times), dtype=bool)
        m, ok, why = buf.try_lookup(base, frame, chosen[f"{cam}.color"][want])
        mats[want], found[want] = m, ok
        if want.any() and not ok.any():
            raise BagError(
                path, f"no grid step has a {cam} camera pose ({base} -> {frame}): {why}", where
            )
        g.require(f"no {cam} camera pose from TF ({base} -> {frame})", found)
        poses[cam] = mats
        cameras[cam] = {
            "frame": frame,
            "chain": [e.label + ("" if fwd else " (inverted)") for e, fwd in chain],
            "missing_steps": int(want.sum() - ok.sum()),
            "first_missing": why,
        }
        used.update({f"tf {e.label}": e.times_ns for e, _ in chain if not e.static})
    report = {
        "base_frame": base,
        "topics": [topic for topic, _, _ in streams.tf_topics],
        "messages": records.messages,
        "cameras": cameras,
        "edges": buf.describe(),
        "clocks": clocks,
    }
    return poses, report, used
