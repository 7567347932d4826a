"""Merge stores (e.g. the shards of one collection) into one: episodes renumbered, statistics
recomputed by the writer, refusal with a clear message when the stores' layouts differ."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from geohat_data.store.reader import DatasetStore, open_store
from geohat_data.store.writer import EpisodeWriter


class MergeError(ValueError):
    """The stores cannot be merged into one dataset."""


@dataclass
class MergeReport:
    out: str
    copied: int = 0
    duplicates: int = 0
    per_input: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        parts = ", ".join(f"{Path(p).name}: {n}" for p, n in self.per_input.items())
        return f"{self.out}: {self.copied} episodes merged ({parts}); {self.duplicates} duplicates skipped"


def episode_identity(meta: dict[str, Any]) -> tuple[Any, ...]:
    """What makes two episodes the same recording, whichever store holds them."""
    if meta.get("source") == "sim":
        return ("sim", meta.get("env_id"), meta.get("seed"))
    if "source_digest" in meta:
        return ("file", meta.get("source_digest"), meta.get("trajectory"))
    return (
        "other",
        meta.get("source"),
        meta.get("source_file"),
        meta.get("seed"),
        meta.get("trajectory"),
    )


def _stored_layout(store: DatasetStore) -> dict[str, Any]:
    """The layout of the arrays every store has (the optional ones are compared by presence)."""
    layout = store.attrs["geohat_format"]["layout"]
    return {k: v for k, v in layout.items() if k != "optional_camera_arrays"}


def _compatibility(a: DatasetStore, b: DatasetStore) -> list[str]:
    problems = []
    for key in ("embodiment", "pointmap", "control_hz"):
        if a.attrs.get(key) != b.attrs.get(key):
            problems.append(f"'{key}' differs")
    cams_a = {c: (v["height"], v["width"]) for c, v in a.attrs["cameras"].items()}
    cams_b = {c: (v["height"], v["width"]) for c, v in b.attrs["cameras"].items()}
    if cams_a != cams_b:
        problems.append(f"cameras differ ({cams_a} vs {cams_b})")
    if _stored_layout(a) != _stored_layout(b):
        problems.append("on-disk layouts differ (chunks, codecs or dtypes)")
    if a.has_camera_poses != b.has_camera_poses:
        with_poses = a.path if a.has_camera_poses else b.path
        problems.append(f"only {with_poses} has camera poses (cam_pose_wrt_base)")
    return problems


def merge_stores(
    inputs: list[str | Path], out: str | Path, *, task: str | None = None, progress: bool = True
) -> MergeReport:
    """Copy every committed episode of `inputs`, in order, into `out` (created or appended)."""
    if not inputs:
        raise MergeError("nothing to merge: give at least one store")
    stores = [open_store(p) for p in inputs]
    if Path(out).resolve() in {s.path.resolve() for s in stores}:
        raise MergeError(f"{out} is one of the inputs; merge into a new store")
    first = stores[0]
    for other in stores[1:]:
        problems = _compatibility(first, other)
        if problems:
            raise MergeError(
                f"cannot merge {other.path} into a dataset with {first.path}: "
                + "; ".join(problems)
            )
    tasks = {s.attrs["task"] for s in stores}
    if task is None and len(tasks) > 1:
        raise MergeError(
            f"the stores hold different tasks {sorted(tasks)}; pass --task to name the merged dataset"
        )
    task = task or first.attrs["task"]
    sources = sorted({s.attrs["source"] for s in stores})
    report = MergeReport(out=str(out))
    cameras = {
        c: {"height": v["height"], "width": v["width"]} for c, v in first.attrs["cameras"].items()
    }
    merged_from = [
        {"path": str(s.path), "episodes": s.num_episodes, "collection": s.attrs.get("collection")}
        for s in stores
    ]
    with EpisodeWriter(
        out,
        embodiment=first.embodiment,
        cameras=cameras,
        task=task,
        source=sources[0] if len(sources) == 1 else "mixed",
        layout=first.attrs["geohat_format"]["layout"],
        camera_poses=first.has_camera_poses,
    ) as writer:
        problems = _compatibility(first, open_store(out)) if writer.num_episodes else []
        if problems:
            raise MergeError(f"cannot merge into {out}: " + "; ".join(problems))
        seen = {episode_identity(m) for m in writer.episode_meta()}
        total = sum(s.num_episodes for s in stores)
        bar = tqdm(total=total, desc="merge", unit="ep", disable=not progress)
        for store in stores:
            report.per_input[str(store.path)] = 0
            for i in range(store.num_episodes):
                bar.update(1)
                meta = store.episode_meta(i)
                ident = episode_identity(meta)
                if ident in seen:
                    report.duplicates += 1
                    continue
                seen.add(ident)
                ep = store.load_episode(i)
                ep.meta = {**meta, "merged_from": {"path": str(store.path), "index": i}}
                writer.append(ep)
                report.copied += 1
                report.per_input[str(store.path)] += 1
        bar.close()
        writer.set_attr("merged_from", merged_from)
    return report
