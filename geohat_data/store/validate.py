"""Check a store against `schemas/dataset.schema.json` and the format's invariants.

Every finding names the array (and index) or attribute at fault. Errors mean the store is not a
valid dataset; notes describe harmless states such as the uncommitted tail an interrupted writer
leaves (trimmed by the next writer) or a statistics snapshot that readers recompute.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from geohat_data.config import key_path, schema_errors
from geohat_data.pose import rigid_transforms
from geohat_data.store.integrity import (
    BadChunk,
    CorruptChunkError,
    checked_read,
    episodes_of_rows,
    has_checksums,
    scan_chunks,
)
from geohat_data.store.layout import CAMERA_POSE
from geohat_data.store.reader import (
    EPISODE_ENDS,
    EPISODE_META,
    DatasetStore,
    StoreError,
    all_arrays,
)
from geohat_data.store.stats import dataset_stats

REQUIRED_EPISODE_KEYS = ("source", "task", "length", "index", "start")
# Quantized PointMap storage (2e-4 steps) may round a point at the depth limit slightly past it.
_Z_LIMIT_SLACK = 1e-4


@dataclass
class ValidationReport:
    path: str
    errors: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    corrupted_chunks: list[BadChunk] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "errors": self.errors,
            "notes": self.notes,
            "summary": self.summary,
            "corrupted_chunks": [b.to_dict() for b in self.corrupted_chunks],
        }


def describe(store: DatasetStore) -> dict[str, Any]:
    """The JSON document the dataset schema validates: root attributes and array shapes/dtypes."""
    arrays = {}
    for group in ("data", "meta"):
        for key, arr in all_arrays(store.root[group]).items():
            arrays[f"{group}/{key}"] = {"shape": list(arr.shape), "dtype": str(arr.dtype)}
    arrays[EPISODE_META]["dtype"] = "string"
    return {"attributes": store.attrs, "arrays": arrays}


def _check_structure(store: DatasetStore, report: ValidationReport) -> None:
    emb = store.embodiment
    expect = {"state": (emb.state_dim,), "action": (emb.action_dim,)}
    for cam, info in store.attrs["cameras"].items():
        h, w = info["height"], info["width"]
        expect.update(
            {
                f"{cam}/rgb": (h, w, 3),
                f"{cam}/pointmap": (h, w, 3),
                f"{cam}/pointmap_valid": (h, w),
                f"{cam}/intrinsic_cv": (3, 3),
            }
        )
    poses = {f"{cam}/{CAMERA_POSE}" for cam in store.attrs["cameras"]}
    present = poses & set(store.arrays)
    if present or "camera_poses" in store.attrs:
        if store.attrs["geohat_format"].get("version", 1) < 2:
            report.errors.append(f"data/*/{CAMERA_POSE}: camera poses in a format version 1 store")
        if "camera_poses" not in store.attrs:
            report.errors.append(
                f"data/*/{CAMERA_POSE} present, root attribute camera_poses missing"
            )
        expect.update({key: (4, 4) for key in poses})
    for key, step_shape in expect.items():
        if key not in store.arrays:
            report.errors.append(f"data/{key}: missing")
        elif tuple(store.arrays[key].shape[1:]) != step_shape:
            report.errors.append(
                f"data/{key}: per-step shape {tuple(store.arrays[key].shape[1:])}, expected {step_shape}"
            )
    for key in sorted(set(store.arrays) - set(expect)):
        report.notes.append(f"data/{key}: extra array not described by the format")
    for key, arr in store.arrays.items():
        if arr.shape[0] > store.num_steps:
            report.notes.append(
                f"data/{key}: {arr.shape[0] - store.num_steps} rows past the last committed end "
                f"(uncommitted tail of an interrupted append; the next writer trims it)"
            )


def _check_commits(store: DatasetStore, report: ValidationReport) -> None:
    raw, n = store.raw_episode_ends, store.num_episodes
    tail = raw[n:]
    if tail.size and np.any(tail != 0):
        i = n + int(np.argmax(tail != 0))
        prev = int(raw[i - 1]) if i else 0
        report.errors.append(
            f"meta/episode_ends[{i}] = {int(raw[i])}: not a valid end after {prev} (ends must "
            f"increase strictly and not pass the shortest data array)"
        )
    elif tail.size:
        report.notes.append(
            f"meta/episode_ends: {tail.size} uncommitted trailing element(s) (interrupted append)"
        )


def _check_episode_meta(store: DatasetStore, report: ValidationReport) -> None:
    n = store.num_episodes
    raw = checked_read(store.path, store.root[EPISODE_META], 0, n) if n else []
    lengths, starts = store.episode_lengths, store.episode_starts
    for i, text in enumerate(raw):
        where = f"meta/episodes[{i}]"
        try:
            meta = json.loads(str(text))
        except ValueError as exc:
            report.errors.append(f"{where}: not JSON ({exc})")
            continue
        missing = [k for k in REQUIRED_EPISODE_KEYS if k not in meta]
        if missing:
            report.errors.append(f"{where}: missing keys {missing}")
            continue
        if (
            meta["length"] != int(lengths[i])
            or meta["start"] != int(starts[i])
            or meta["index"] != i
        ):
            report.errors.append(
                f"{where}: says index {meta['index']}, start {meta['start']}, length {meta['length']}; "
                f"episode_ends give index {i}, start {int(starts[i])}, length {int(lengths[i])}"
            )
        step = meta.get("success_step")
        if step is not None and not 0 <= step < meta["length"]:
            report.errors.append(
                f"{where}: success_step {step} outside the episode (length {meta['length']})"
            )


def _check_values(
    store: DatasetStore, report: ValidationReport, images: bool, progress: bool
) -> None:
    n_steps = store.num_steps
    for key in ("state", "action"):
        x = store.read(key)
        bad = np.argwhere(~np.isfinite(x))
        if bad.size:
            report.errors.append(
                f"data/{key}[{int(bad[0, 0])}, {int(bad[0, 1])}]: not finite ({bad.shape[0]} values)"
            )
    bounds = store.embodiment.spec["action"].get("bounds")
    if bounds:
        a = store.read("action")
        out = np.argwhere((a < bounds[0] - 1e-6) | (a > bounds[1] + 1e-6))
        if out.size:
            report.errors.append(
                f"data/action[{int(out[0, 0])}, {int(out[0, 1])}] = {a[out[0, 0], out[0, 1]]:.4f}: outside the "
                f"embodiment's bounds {bounds} ({out.shape[0]} values)"
            )
    if not images or n_steps == 0:
        return
    pm_attrs = store.attrs["pointmap"]
    z_max = pm_attrs["scale"] * pm_attrs["valid_depth_m"][1] + _Z_LIMIT_SLACK
    acc = store.pointmap_accumulators()
    starts, ends = store.episode_starts, store.episode_ends
    bar = tqdm(
        total=store.num_episodes * len(store.cameras),
        desc="validate",
        unit="ep",
        disable=not progress,
    )
    for cam in store.cameras:
        for i, (s, e) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
            pm = store.read(f"{cam}/pointmap", s, e)
            valid = store.read(f"{cam}/pointmap_valid", s, e)
            k = store.read(f"{cam}/intrinsic_cv", s, e)
            bar.update(1)
            where = f"data/{cam}/pointmap"
            nonfinite = ~np.isfinite(pm).all(axis=-1)
            if nonfinite.any():
                t = int(np.argwhere(nonfinite)[0, 0])
                report.errors.append(f"{where}[{s + t}] (episode {i}, step {t}): non-finite values")
            nonzero = np.any(pm != 0, axis=-1)
            stray = nonzero & ~valid
            if stray.any():
                t = int(np.argwhere(stray)[0, 0])
                report.errors.append(
                    f"{where}[{s + t}] (episode {i}, step {t}): non-zero at {int(stray[t].sum())} invalid pixel(s)"
                )
            z = pm[..., 2]
            bad_z = valid & ((z <= 0) | (z > z_max))
            if bad_z.any():
                t = int(np.argwhere(bad_z)[0, 0])
                report.errors.append(
                    f"{where}[{s + t}] (episode {i}, step {t}): valid point with z outside (0, {z_max:.4f}]"
                )
            if not np.all(np.isfinite(k)) or np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0):
                report.errors.append(
                    f"data/{cam}/intrinsic_cv[{s}:{e}] (episode {i}): non-finite or non-positive focal length"
                )
            if store.has_camera_poses:
                _check_poses(
                    store.read(f"{cam}/{CAMERA_POSE}", s, e),
                    f"data/{cam}/{CAMERA_POSE}",
                    s,
                    i,
                    report,
                )
            if int(acc[cam]["count"][i]) != int(valid.sum()):
                report.errors.append(
                    f"meta/pointmap_acc/{cam}/count[{i}] = {int(acc[cam]['count'][i])}, but episode {i} "
                    f"has {int(valid.sum())} valid pixels"
                )
    bar.close()


def _check_poses(
    pose: np.ndarray, where: str, start: int, episode: int, report: ValidationReport
) -> None:
    """Rigid transforms: finite, last row (0, 0, 0, 1), a rotation block with R R^T = I, det 1."""
    bad = ~rigid_transforms(pose)
    if bad.any():
        t = int(np.argwhere(bad)[0, 0])
        report.errors.append(
            f"{where}[{start + t}] (episode {episode}, step {t}): not a rigid transform "
            f"({int(bad.sum())} steps)"
        )


def _check_stats(store: DatasetStore, report: ValidationReport) -> None:
    snap = store.attrs.get("stats") or {}
    if not store.stats_current():
        report.notes.append(
            f"stats: snapshot covers {snap.get('num_episodes')} episodes, the store has "
            f"{store.num_episodes} (interrupted writer); readers recompute it, the next writer refreshes it"
        )
        return
    with np.errstate(invalid="ignore"):  # non-finite data is reported by _check_values
        fresh = dataset_stats(
            store.read("state"),
            store.read("action"),
            store.pointmap_accumulators(),
            store.num_episodes,
        )
    for key in ("state", "action"):
        for stat in ("min", "max", "mean", "std"):
            if fresh[key].get(stat) is None:
                continue
            if not np.allclose(snap[key][stat], fresh[key][stat], rtol=1e-5, atol=1e-6):
                report.errors.append(f"stats/{key}/{stat}: does not match the data")
    for cam, pm in fresh["pointmap"].items():
        if snap["pointmap"].get(cam, {}).get("count") != pm["count"]:
            report.errors.append(
                f"stats/pointmap/{cam}/count: does not match the per-episode accumulators"
            )


def _check_chunks(store: DatasetStore, report: ValidationReport, progress: bool) -> None:
    """--deep: read every committed chunk of every array; each one that fails its checksum or
    no longer decodes is an error naming the episodes it touches."""
    n_eps, n_steps = store.num_episodes, store.num_steps
    arrays: list[tuple[str, Any, int]] = []
    for group in ("data", "meta"):
        for key, arr in all_arrays(store.root[group]).items():
            name = f"{group}/{key}"
            rows = n_steps if group == "data" else n_eps
            arrays.append((name, arr, arr.shape[0] if name == EPISODE_ENDS else rows))
    unchecked = sorted(name for name, arr, _ in arrays if not has_checksums(arr))
    if unchecked:
        report.notes.append(
            f"--deep: {len(unchecked)} array(s) store no checksums (layout "
            f"{store.attrs['geohat_format']['layout'].get('name')}): chunks that no longer decode "
            f"are found, changed bytes that still decode are not"
        )
    total = sum(-(-rows // int(arr.chunks[0])) for _, arr, rows in arrays)
    bar = tqdm(total=total, desc="validate --deep", unit="chunk", disable=not progress)
    for name, arr, rows in arrays:
        for bad in scan_chunks(arr, rows, bar):
            bad.array = name
            if name.startswith("data/"):
                bad.episodes = episodes_of_rows(store.episode_ends, bad.rows)
            elif name != EPISODE_ENDS:
                bad.episodes = list(range(bad.rows[0], min(bad.rows[1], n_eps)))
            report.corrupted_chunks.append(bad)
            report.errors.append(bad.describe())
    bar.close()
    if report.corrupted_chunks:
        hit = sorted({e for b in report.corrupted_chunks for e in b.episodes})
        report.notes.append(
            f"--deep: {len(report.corrupted_chunks)} damaged chunk(s) touch {len(hit)} of "
            f"{n_eps} episodes; restore the files from a copy, or rebuild the dataset without "
            f"those episodes"
        )


def validate_store(
    path: str | Path, *, images: bool = True, deep: bool = False, progress: bool = False
) -> ValidationReport:
    """Validate a store; `images=False` skips the per-pixel checks, `deep=True` also reads
    every chunk of every array (checksums, decoding)."""
    report = ValidationReport(path=str(path))
    try:
        store = DatasetStore(path)
    except StoreError as exc:
        report.errors.append(str(exc))
        return report
    try:
        for err in schema_errors(describe(store), "dataset"):
            report.errors.append(f"schema: at {key_path(err)}: {err.message}")
        if report.errors:
            return report
        _check_structure(store, report)
        _check_commits(store, report)
        if deep:
            _check_chunks(store, report, progress)
        # The checks that read would only stop at the first damaged chunk the deep scan listed.
        if not report.corrupted_chunks:
            _check_episode_meta(store, report)
            if not any(e.startswith("data/") and "missing" in e for e in report.errors):
                _check_values(store, report, images, progress)
                _check_stats(store, report)
    except CorruptChunkError as exc:
        report.errors.append(str(exc))
    except Exception as exc:  # a damaged store can fail in many ways; report, never crash
        report.errors.append(f"{path}: could not be read: {type(exc).__name__}: {exc}")
    report.summary = {
        "episodes": store.num_episodes,
        "steps": store.num_steps,
        "cameras": store.cameras,
    }
    return report
