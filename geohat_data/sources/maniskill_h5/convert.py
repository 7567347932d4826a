"""ManiSkill RecordEpisode / MS-HAB h5 recordings -> Episodes (streaming) and into a store.

`H5EpisodeStream` reads one trajectory at a time (MS-HAB files are ~10 GB): the file and its
datasets through `read`, the first-success cut through `truncate`, the Episode through `build`;
`convert_h5` writes the stream into a store, resuming where an earlier run stopped.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from geohat_data.embodiment import Embodiment
from geohat_data.episode import Episode
from geohat_data.sources.maniskill_h5.build import (
    SOURCE_NAME,
    build_episode,
    camera_poses_recorded,
    dataset_state_names,
)
from geohat_data.sources.maniskill_h5.options import H5ConvertOptions, load_options
from geohat_data.sources.maniskill_h5.read import H5Recording


# ---------------------------------------------------------------------------------- report
@dataclass
class H5ConvertReport:
    """What happened to each trajectory of one recording."""

    source_file: str
    source_digest: str
    trajectories: int = 0
    converted: int = 0
    skipped_failed: int = 0
    skipped_bad: int = 0
    skipped_existing: int = 0
    steps: int = 0
    actions_clipped: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)
    out_path: str | None = None

    def record_skip(self, trajectory: str, kind: str, reason: str) -> None:
        """Count one skipped trajectory: kind \"failed\", \"bad\" or \"existing\"."""
        if kind == "failed":
            self.skipped_failed += 1
        elif kind == "bad":
            self.skipped_bad += 1
        else:
            self.skipped_existing += 1
        self.skipped.append({"trajectory": trajectory, "kind": kind, "reason": reason})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def add(self, other: H5ConvertReport) -> None:
        """Count `other`'s trajectories (a block converted elsewhere) into this report."""
        for name in ("converted", "skipped_failed", "skipped_bad", "steps", "actions_clipped"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.skipped.extend(item for item in other.skipped if item["kind"] != "existing")

    def summary(self) -> str:
        lines = [
            f"{self.source_file}: {self.converted} of {self.trajectories} trajectories converted "
            f"({self.steps} steps, {self.actions_clipped} action values clipped); skipped "
            f"{self.skipped_failed} never successful, {self.skipped_bad} bad, "
            f"{self.skipped_existing} already in the store"
        ]
        for item in self.skipped:
            if item["kind"] == "bad":
                lines.append(f"  {item['trajectory']}: {item['reason']}")
        return "\n".join(lines)


# -------------------------------------------------------------------------------- the stream
class H5EpisodeStream:
    """Episodes of one recording, read one trajectory at a time.

    Iterating yields converted Episodes (an Iterator[Episode]); `trajectories()` yields
    (trajectory key, Episode or None) for every trajectory, None where it was skipped. The
    `report` counts what happened so far. `state_names` and `dataset_embodiment()` describe the
    state vectors before any trajectory is read. Use as a context manager or call `close()`.
    """

    def __init__(
        self,
        h5_path: str | Path,
        options: H5ConvertOptions | None = None,
        *,
        task: str | None = None,
        skip_trajectories: Collection[str] = (),
    ) -> None:
        self.path = Path(h5_path).expanduser().resolve()
        self.options = options or load_options()
        self._skip = frozenset(skip_trajectories)
        self.recording = rec = H5Recording(self.path)
        self.json_path = rec.json_path
        self.sidecar: dict[str, Any] = rec.sidecar
        self.env_info: dict[str, Any] = rec.env_info
        self.env_id: str | None = rec.env_id
        self.task: str = task or self.env_id or self.path.stem
        self.source_digest = rec.source_digest
        self.embodiment = Embodiment.load(self.options.embodiment)
        rec.open()
        try:
            self.trajectory_keys: list[str] = rec.trajectory_keys
            rec.check_control_mode(self.embodiment)
            first = rec.trajectory(self.trajectory_keys[0])
            first.check_structure(self.options, self.embodiment)
            self.state_names: list[str] = dataset_state_names(first, self.embodiment, self.options)
            # Decided by the first trajectory: a recording is recorded one way throughout.
            self.camera_poses: bool = camera_poses_recorded(first, self.options)
        except BaseException:
            rec.close()
            raise
        self.report = H5ConvertReport(
            source_file=str(self.path),
            source_digest=self.source_digest,
            trajectories=len(self.trajectory_keys),
        )
        self._episodes = self._converted_only()

    def skip(self, trajectories: Collection[str]) -> None:
        """Also skip these trajectory keys (counted as already converted); call before iterating."""
        self._skip = self._skip | frozenset(trajectories)

    @property
    def camera_sizes(self) -> dict[str, dict[str, int]]:
        """Dataset camera name -> {"height", "width"} (what EpisodeWriter wants)."""
        h, w = self.options.image_size
        return {name: {"height": h, "width": w} for name in self.options.cameras.values()}

    def dataset_embodiment(self) -> Embodiment:
        """The configured embodiment with this stream's state names (extras appended)."""
        return self.embodiment.with_state_names(self.state_names)

    def is_done(self, key: str) -> bool:
        """Whether trajectory `key` is skipped as already converted (and count it so)."""
        if key not in self._skip:
            return False
        self.report.record_skip(key, "existing", "already converted into the store")
        return True

    def trajectories(self) -> Iterator[tuple[str, Episode | None]]:
        """(key, Episode or None) for every trajectory in file order; None where skipped."""
        for key in self.trajectory_keys:
            if self.is_done(key):
                yield key, None
                continue
            episode = self.read(key)
            yield key, episode
            # Drop our reference before reading the next trajectory: otherwise two episodes'
            # images and PointMaps are alive at once.
            del episode

    def read(self, key: str) -> Episode | None:
        """The Episode of trajectory `key`, or None where it is skipped (counted in `report`)."""
        episode = self._read(key)
        if episode is not None:
            self.report.converted += 1
            self.report.steps += episode.length
            self.report.actions_clipped += int(episode.meta["actions_clipped"])
        return episode

    def _read(self, key: str) -> Episode | None:
        def skip(kind: str, reason: str) -> None:
            self.report.record_skip(key, kind, reason)

        return build_episode(
            self.recording.trajectory(key),
            options=self.options,
            embodiment=self.embodiment,
            names=self.state_names,
            task=self.task,
            skip=skip,
        )

    def _converted_only(self) -> Iterator[Episode]:
        for _, episode in self.trajectories():
            if episode is not None:
                yield episode
            del episode

    def __iter__(self) -> H5EpisodeStream:
        return self

    def __next__(self) -> Episode:
        return next(self._episodes)

    def close(self) -> None:
        self._episodes.close()
        self.recording.close()

    def __enter__(self) -> H5EpisodeStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def iter_h5_episodes(
    h5_path: str | Path,
    options: H5ConvertOptions | None = None,
    *,
    task: str | None = None,
    skip_trajectories: Collection[str] = (),
    **overrides: Any,
) -> H5EpisodeStream:
    """Stream the Episodes of a recording, one trajectory read at a time.

    `options` defaults to `load_options(**overrides)`; `task` (default: the recording's env_id)
    goes into every episode's meta. The returned stream is an iterator of
    Episodes that also carries `.state_names`, `.dataset_embodiment()`, `.camera_sizes` and the
    running `.report` (converted / skipped-failed / skipped-bad counts with reasons).
    """
    if options is None:
        options = load_options(**overrides)
    elif overrides:
        raise TypeError("pass either options or keyword overrides, not both")
    return H5EpisodeStream(h5_path, options, task=task, skip_trajectories=skip_trajectories)


# ----------------------------------------------------------------------------- converting
def convert_h5(
    h5_path: str | Path,
    out_path: str | Path,
    *,
    task: str | None = None,
    progress: bool = True,
    config: str | Path | None = None,
    ray: Any = None,
    block_trajectories: int = 4,
    **overrides: Any,
) -> H5ConvertReport:
    """Convert a recording into the store at `out_path` (created, or appended to).

    Appending resumes: trajectories whose (source_digest, trajectory) an episode of the store
    already records are skipped. `task` defaults to the recording's env_id. Keyword overrides
    replace keys of the conversion config (see `load_options`). `ray` (a cluster.RayOptions):
    blocks of `block_trajectories` trajectories are read and built as Ray tasks (the file must be
    at the same path on every node) and written here in file order, so the store equals a local
    run's.
    """
    from tqdm import tqdm

    from geohat_data.store.writer import EpisodeWriter

    options = load_options(config, **overrides)
    with H5EpisodeStream(h5_path, options, task=task) as stream:
        with EpisodeWriter(
            out_path,
            embodiment=stream.dataset_embodiment(),
            cameras=stream.camera_sizes,
            task=stream.task,
            source=SOURCE_NAME,
            attrs={"conversion": {SOURCE_NAME: options.to_dict()}},
            camera_poses=stream.camera_poses,
        ) as writer:
            done = {
                m.get("trajectory")
                for m in writer.episode_meta()
                if m.get("source") == SOURCE_NAME and m.get("source_digest") == stream.source_digest
            }
            stream.skip(done)
            episodes = (
                _trajectories_on_ray(stream, ray, block_trajectories)
                if ray is not None
                else stream.trajectories()
            )
            bar = tqdm(
                episodes,
                total=len(stream.trajectory_keys),
                desc=stream.path.name,
                unit="traj",
                disable=not progress,
            )
            for _, episode in bar:
                if episode is not None:
                    writer.append(episode)
                del episode  # not alive while the next trajectory is read
                bar.set_postfix(
                    ok=stream.report.converted,
                    failed=stream.report.skipped_failed,
                    bad=stream.report.skipped_bad,
                    refresh=False,
                )
        stream.report.out_path = str(Path(out_path))
        return stream.report


def _trajectories_on_ray(
    stream: H5EpisodeStream, ray: Any, block: int
) -> Iterator[tuple[str, Episode | None]]:
    """stream.trajectories(), read and built by Ray tasks of `block` trajectories each, in order;
    the blocks' reports are counted into `stream.report`."""
    from geohat_data.cluster import map_ordered

    todo = []
    for key in stream.trajectory_keys:
        if stream.is_done(key):
            yield key, None
        else:
            todo.append(key)
    jobs = [
        (str(stream.path), stream.options, stream.task, todo[i : i + block])
        for i in range(0, len(todo), max(1, block))
    ]
    for pairs, report in map_ordered(_convert_block, jobs, ray):
        stream.report.add(report)
        for key, episode in pairs:
            yield key, episode
        del pairs


def _convert_block(
    job: tuple[str, H5ConvertOptions, str, list[str]],
) -> tuple[list[tuple[str, Episode | None]], H5ConvertReport]:
    """One Ray task: the Episodes of trajectories `keys` of the recording at `path`."""
    path, options, task, keys = job
    with H5EpisodeStream(path, options, task=task) as stream:
        return [(key, stream.read(key)) for key in keys], stream.report
