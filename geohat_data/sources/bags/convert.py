"""ROS bag recordings -> Episodes and a folder of recordings -> a dataset: the orchestrator.

One recording is read once, in bag order (`streams`, with `images` keeping and decoding only the
frames the 10 Hz grid needs), put on the grid (`grid`) and cut into Episodes with a sync report
(`episodes`); the topic map is `topic_map`'s. A folder converts in parallel over recordings
(spawned workers decode and align while this process writes), resumable by content hash, with
a summary. Alignment rules: `align`; encodings and resampling: `decode`.
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from geohat_data.episode import CAMERA_NAMES, Episode
from geohat_data.sim.runtime import usable_cpus
from geohat_data.sources.bags import decode
from geohat_data.sources.bags.align import NS
from geohat_data.sources.bags.episodes import SOURCE_NAME, build_episodes
from geohat_data.sources.bags.reader import (
    BagError,
    Recording,
    find_recordings,
    open_reader,
    recording_digest,
)
from geohat_data.sources.bags.streams import read_streams
from geohat_data.sources.bags.topic_map import BagMap, load_bag_map

# Fewer recordings to convert: the default works in one process. Measured with
# `bench/bench_bags.py --formats mcap:zstd --workers-sweep 2,3,4,5,6` (10 s recordings, 2 usable
# CPUs, load average 4-6): the pool of one worker beside the writer took 0.71x / 0.86x / 0.90x
# / 0.84x the one-process speed (wall) for 2 / 3 / 4 / 5 recordings and 1.11x for 6, at 1.2-1.3x
# the CPU seconds (the spawned worker's start); two workers on 2 CPUs were slower still
# (0.55x-1.06x). Starting a worker costs more than a recording's overlap of decoding and
# writing gains until about six of them.
MIN_POOL_RECORDINGS = 6
CROP_RESIZE_VARIES = "varies"  # the root crop_resize when recordings differ (see each episode)


class BagConvertError(ValueError):
    """The inputs or the map cannot give a dataset at all (e.g. no recordings found)."""


# ------------------------------------------------------------------------------- one recording
@dataclass
class RecordingResult:
    """What converting one recording gave: its episodes, or the error that stopped it."""

    recording: Recording
    digest: str
    episodes: list[Episode] = field(default_factory=list)
    sync: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    seconds: float = 0.0
    recorded_s: float = 0.0  # the recording's own length (first to last message)

    @property
    def ok(self) -> bool:
        return self.error is None


def convert_recording(
    recording: Recording, bag_map: BagMap | None = None, *, digest: str | None = None
) -> RecordingResult:
    """Read one recording into its Episodes (more than one where gaps split it); a bad
    recording gives a result with `error` set (naming file and topic), never a raise."""
    bag_map = bag_map or load_bag_map()
    t0 = time.perf_counter()
    digest = digest or recording_digest(recording)
    try:
        episodes, sync, recorded_s = _episodes_of(recording, bag_map, digest)
    except BagError as exc:
        return RecordingResult(recording, digest, error=str(exc), seconds=time.perf_counter() - t0)
    except MemoryError:
        raise
    except Exception as exc:  # an unforeseen failure inside one bag must not stop the others
        return RecordingResult(
            recording,
            digest,
            error=f"{recording.path}: unexpected {type(exc).__name__}: {exc}",
            seconds=time.perf_counter() - t0,
        )
    return RecordingResult(
        recording,
        digest,
        episodes,
        sync,
        seconds=time.perf_counter() - t0,
        recorded_s=recorded_s,
    )


def _episodes_of(
    recording: Recording, bag_map: BagMap, digest: str
) -> tuple[list[Episode], dict[str, Any], float]:
    """Read one recording and build its Episodes and sync report (plus the recording's length
    in s); every failure is a BagError."""
    t0 = time.perf_counter()
    with open_reader(recording) as reader:
        recorded_s = max(0, int(reader.end_time) - int(reader.start_time)) / NS
        streams = read_streams(reader, recording, bag_map)
        read_s = time.perf_counter() - t0
        episodes, report = build_episodes(recording, bag_map, digest, streams)
    report["timing_s"] = {
        "read_decode": round(read_s, 3),
        "total": round(time.perf_counter() - t0, 3),
    }
    return episodes, report, recorded_s


def worker_init() -> None:
    """Set a converting process up for one core: one OpenMP and one OpenCV thread."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    decode.use_one_thread()  # one process per core: no nested thread pools


def _worker(recording: Recording, spec: dict[str, Any], digest: str) -> RecordingResult:
    return convert_recording(recording, load_bag_map(spec), digest=digest)


def _ray_worker(job: tuple[Recording, dict[str, Any], str]) -> RecordingResult:
    worker_init()
    return _worker(*job)


# ------------------------------------------------------------------------------- the folder
@dataclass
class BagConvertReport:
    """What happened to every recording of one `convert_bags` run."""

    out_path: str
    recordings: int = 0
    converted: int = 0
    skipped_existing: int = 0
    failed: int = 0
    episodes: int = 0
    steps: int = 0
    steps_s: float = 0.0  # the steps written, at the grid rate (steps / control_hz)
    recorded_s: float = 0.0  # the converted recordings' own lengths
    wall_s: float = 0.0
    lines: list[str] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    syncs: dict[str, dict[str, Any]] = field(default_factory=dict)
    store_created: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The report without its screen lines and per-recording sync details (in the store)."""
        out = asdict(self)
        for key in ("lines", "syncs", "store_created"):
            out.pop(key)
        return out | {
            key: round(getattr(self, key), 3) for key in ("steps_s", "recorded_s", "wall_s")
        }

    def summary(self) -> str:
        head = (
            f"{self.out_path}: {self.converted} of {self.recordings} recordings converted "
            f"({self.episodes} episodes, {self.steps} steps = {self.steps_s:.1f} s at the grid "
            f"rate, of {self.recorded_s:.1f} s recorded; {self.wall_s:.1f} s wall); "
            f"{self.skipped_existing} already in the dataset, {self.failed} failed"
        )
        out = [head, *self.lines]
        for f in self.failures:
            out.append(f"  FAILED {f['error']}")
        return "\n".join(out)


# What the dataset holds instead when an optional topic is not in a recording.
_ABSENT = {
    "arm.command": "arm actions are the follower's next state",
    "gripper.command": "gripper actions are the gripper's next state",
    "base.command": "base actions are 0",
    "base.state": "the state's base velocities are 0",
}


def _sync_line(result: RecordingResult, hz: float) -> str:
    sync, name, n_eps = result.sync, result.recording.name, len(result.episodes)
    skew = sync.get("camera_skew_ms", {})
    dropped_frames = ", ".join(
        f"{cam} {sync['streams'][f'{cam}.color']['dropped_frames']}" for cam in CAMERA_NAMES
    )
    foreign = [r for r, s in sync["streams"].items() if s["clock"].get("foreign_clock")]
    parts = [
        f"  {name}: {n_eps} episode(s), {sync['kept_steps']} of {sync['grid_steps']} steps kept "
        f"({sync['kept_steps'] / hz:.1f} s of {result.recorded_s:.1f} s recorded)",
        f"head-wrist skew max {skew.get('max_abs', '-')} ms",
        f"colour frames missing in the bag: {dropped_frames}",
    ]
    if sync["dropped_steps"]:
        parts.append(
            "steps dropped: " + ", ".join(f"{v} {k}" for k, v in sync["dropped_steps"].items())
        )
    if sync["stream_gaps"]:
        parts.append(f"gaps in {sorted(sync['stream_gaps'])}")
    if foreign:
        parts.append(f"re-based foreign clocks: {foreign}")
    topics = result.episodes[0].meta["topics"] if result.episodes else {}
    absent = [f"{role} ({what})" for role, what in _ABSENT.items() if topics.get(role, "") is None]
    if absent:
        parts.append("not recorded: " + ", ".join(absent))
    return "; ".join(parts)


def _existing_segments(meta: Iterable[dict[str, Any]]) -> dict[str, tuple[set[int], int]]:
    done: dict[str, tuple[set[int], int]] = {}
    for m in meta:
        if m.get("source") != SOURCE_NAME or not m.get("source_digest"):
            continue
        segs, total = done.get(m["source_digest"], (set(), int(m.get("segments_total", 1))))
        segs.add(int(m.get("segment", 0)))
        done[m["source_digest"]] = (segs, total)
    return done


def _default_task(out: Path, paths: list[str | Path], bag_map: BagMap) -> str:
    """The existing dataset's task when appending, else the one input folder's name, else the
    map's name."""
    from geohat_data.store.writer import store_exists

    if store_exists(out):
        from geohat_data.store.reader import open_store

        return str(open_store(out).attrs.get("task"))
    first = Path(paths[0]).expanduser().resolve()
    return (
        first.name
        if len(paths) == 1 and first.is_dir() and not (first / "metadata.yaml").is_file()
        else bag_map.name
    )


def _todo(
    recordings: list[Recording],
    done: dict[str, tuple[set[int], int]],
    report: BagConvertReport,
    *,
    full_hash: bool,
) -> list[tuple[Recording, str]]:
    """(recording, digest) of each recording to convert: not every segment already in the
    dataset, not the same content as an earlier input (both counted as skipped in `report`)."""
    todo: list[tuple[Recording, str]] = []
    seen: dict[str, str] = {}
    for rec in recordings:
        digest = recording_digest(rec, full=full_hash)
        segs = done.get(digest)
        if segs is not None and len(segs[0]) >= segs[1]:
            report.skipped_existing += 1
            report.skipped.append({"recording": str(rec.path), "reason": "already in the dataset"})
            continue
        if digest in seen:
            report.skipped_existing += 1
            report.skipped.append(
                {"recording": str(rec.path), "reason": f"same content as {seen[digest]}"}
            )
            continue
        seen[digest] = str(rec.path)
        todo.append((rec, digest))
    return todo


class _Sink:
    """The dataset side of `convert_bags`: opens an existing store (and what it already holds),
    writes each converted recording's missing segments in turn, creating the store on the first
    one, and counts every result in the report."""

    def __init__(self, out: Path, bag_map: BagMap, task: str, report: BagConvertReport) -> None:
        from geohat_data.store.writer import EpisodeWriter, store_exists

        self.out, self.map, self.task, self.report = out, bag_map, task, report
        self.writer: EpisodeWriter | None = None
        self.done: dict[str, tuple[set[int], int]] = {}
        if store_exists(out):
            self.writer = EpisodeWriter(
                out, embodiment=bag_map.embodiment, cameras=bag_map.camera_sizes(), task=task
            )
            self.done = _existing_segments(self.writer.episode_meta())
            self._check_camera_poses()

    def _check_camera_poses(self) -> None:
        """An existing dataset and the map agree on camera poses: a dataset holds them for
        every episode or for none."""
        from geohat_data.store.layout import CAMERA_POSE

        assert self.writer is not None
        has = "camera_poses" in self.writer.attrs  # the writer's record of the pose arrays
        if has != self.map.camera_poses:
            self.writer.close()
            self.writer = None
            raise BagConvertError(
                f"{self.out}: the dataset has {'' if has else 'no '}camera poses "
                f"(data/<camera>/{CAMERA_POSE}) and the topic map {self.map.path} has "
                f"{'no ' if not self.map.camera_poses else ''}tf section; a dataset holds "
                "poses for every episode or for none: use a map "
                f"{'with' if has else 'without'} tf, or another output"
            )

    def write(self, result: RecordingResult) -> None:
        from geohat_data.store.writer import EpisodeWriter

        report, bag_map = self.report, self.map
        if not result.ok:
            report.failed += 1
            report.failures.append({"recording": str(result.recording.path), "error": result.error})
            return
        have = self.done.get(result.digest, (set(), 0))[0]
        if self.writer is None:
            self.writer = EpisodeWriter(
                self.out,
                embodiment=bag_map.embodiment,
                cameras={
                    cam: {**info, "crop_resize": result.episodes[0].meta["cameras"][cam]}
                    for cam, info in bag_map.camera_sizes().items()
                },
                task=self.task,
                source=SOURCE_NAME,
                attrs={"conversion": {SOURCE_NAME: bag_map.spec}},
                camera_poses=bag_map.camera_poses,
            )
            report.store_created = True
        written = 0
        for ep in result.episodes:
            if int(ep.meta["segment"]) in have:
                continue
            ep.meta["task"] = self.task
            self.writer.append(ep)
            written += 1
            report.steps += ep.length
            report.steps_s += ep.length / bag_map.embodiment.control_hz
        report.converted += 1
        report.episodes += written
        report.recorded_s += result.recorded_s
        report.syncs[str(result.recording.path)] = result.sync
        report.lines.append(_sync_line(result, bag_map.embodiment.control_hz))
        self._note_crop_resize(result)

    def _note_crop_resize(self, result: RecordingResult) -> None:
        """The store's `cameras.<cam>.crop_resize` is the recordings' crop and resize while they
        all share it, "varies" once one differs (e.g. 640x480 and 424x240 recordings in one
        folder); each episode's metadata and per-step intrinsics hold its own."""
        assert self.writer is not None
        for cam, info in self.writer.attrs["cameras"].items():
            have = info.get("crop_resize")
            mine = json.loads(json.dumps(result.episodes[0].meta["cameras"][cam]))
            if have is not None and have != CROP_RESIZE_VARIES and have != mine:
                self.writer.set_camera_attr(cam, "crop_resize", CROP_RESIZE_VARIES)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def convert_bags(
    inputs: str | Path | Sequence[str | Path],
    out_path: str | Path,
    *,
    config: str | Path | dict[str, Any] | None = None,
    task: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    full_hash: bool = False,
    ray: Any = None,
) -> BagConvertReport:
    """Convert every recording under `inputs` into the dataset at `out_path` (created on the
    first converted episode, or appended to).

    Recordings already in the dataset (same content digest, every segment present) are skipped,
    so a rerun after a crash or with new bags converts only what is missing. A bad recording is
    reported (file, topic, reason) and skipped; the others still convert. `workers` spawned
    processes decode and align while this process writes (default, `plan_workers`: one per
    usable CPU but one, at least one, once there are MIN_POOL_RECORDINGS or more recordings to
    convert; 1: everything in this process, no pool). `ray` (a cluster.RayOptions): one Ray task per recording instead (the recordings
    must be at the same paths on every node), written here in input order as locally.
    `task` defaults to the existing dataset's task, else to the input folder's name.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    bag_map = load_bag_map(config)
    paths = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    recordings, problems = find_recordings(paths)
    report = BagConvertReport(out_path=str(out_path))
    for p in problems:
        report.failed += 1
        report.failures.append({"recording": p.path, "error": str(p)})
    if not recordings:
        looked = ", ".join(str(p) for p in paths)
        raise BagConvertError(
            f"{looked}: no recordings found (looked for .bag files, ROS2 bag folders with "
            "metadata.yaml, .db3 and .mcap files)"
            + (f"; problems: {'; '.join(str(p) for p in problems)}" if problems else "")
        )
    out = Path(out_path)
    if task is None:
        task = _default_task(out, paths, bag_map)
    report.recordings = len(recordings) + len(problems)

    sink = _Sink(out, bag_map, task, report)
    try:
        todo = _todo(recordings, sink.done, report, full_hash=full_hash)
        n_workers = plan_workers(len(todo), workers)
        bar = tqdm(total=len(todo), desc="bags", unit="rec", disable=not progress)

        def consume(result: RecordingResult) -> None:
            bar.update(1)
            sink.write(result)
            bar.set_postfix(ok=report.converted, failed=report.failed, refresh=False)

        if ray is not None:
            from geohat_data.cluster import map_ordered

            jobs = [(rec, bag_map.spec, digest) for rec, digest in todo]
            for result in map_ordered(_ray_worker, jobs, ray):
                consume(result)
        elif not n_workers:
            worker_init()
            for rec, digest in todo:
                consume(convert_recording(rec, bag_map, digest=digest))
        else:
            _run_pool(todo, bag_map, n_workers, consume)
        bar.close()
    finally:
        sink.close()
    report.wall_s = time.perf_counter() - t_start
    return report


def plan_workers(n_recordings: int, workers: int | None = None) -> int:
    """Decoding worker processes for `n_recordings` to convert; 0: decode and write in this
    process. `workers` 1 means this process, N > 1 that many workers; the default (None) is
    one process for fewer than MIN_POOL_RECORDINGS recordings or a single usable CPU, else a
    worker per usable CPU but one (the writer's). Usable CPUs are this process's affinity
    (`os.sched_getaffinity`: taskset, containers and SLURM restrict it; `os.cpu_count()` does
    not see that)."""
    if workers is not None:
        return 0 if workers <= 1 or n_recordings <= 1 else min(workers, n_recordings)
    cpus = usable_cpus()
    if cpus < 2 or n_recordings < MIN_POOL_RECORDINGS:
        return 0
    return min(cpus - 1, n_recordings)


def _run_pool(
    todo: list[tuple[Recording, str]],
    bag_map: BagMap,
    n_workers: int,
    consume: Callable[[RecordingResult], None],
) -> None:
    """Spawned workers decode and align; results are written in input order (a deterministic
    dataset) with at most n_workers + 1 recordings in flight (bounded memory)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=n_workers, mp_context=ctx, initializer=worker_init
    ) as pool:
        queue: deque = deque()
        items = iter(todo)
        try:
            for rec, digest in items:
                queue.append(pool.submit(_worker, rec, bag_map.spec, digest))
                if len(queue) > n_workers:
                    consume(queue.popleft().result())
            while queue:
                consume(queue.popleft().result())
        except BaseException:
            for fut in queue:
                fut.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
