"""What every export shares: the format registry, the selection of episodes and cameras, atomic
creation of the output (built in a temporary sibling, renamed into place at the end) and the
report of what was written and what was left out.

A format is an `ExportFormat`: a name, whether its output is a folder or one file, a suffix
suggestion and a `write(plan, where, report)` function that writes the selected episodes of
`plan` into `where` (a fresh temporary folder or file path) and records each key it wrote
(`report.add_key`) and each thing the format cannot hold (`report.leave_out`).
"""

from __future__ import annotations

import importlib
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from geohat_data.episode import CameraFrames, Episode
from geohat_data.splits import SPLIT_SEED, VAL_FRACTION, val_mask
from geohat_data.store.layout import CAMERA_POSE
from geohat_data.store.reader import DatasetStore, open_store


class ExportError(ValueError):
    """The export cannot be made as asked (the message names the file, key or option)."""


# ------------------------------------------------------------------------------- the report
def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


@dataclass
class KeyReport:
    """One written key: its full shape over the export, dtype and bytes on disk (compressed)."""

    shape: list[int]
    dtype: str
    bytes: int = 0
    note: str = ""


@dataclass
class ExportReport:
    format: str
    out: str
    source: str
    episodes: list[int] = field(default_factory=list)  # the store's indices, in export order
    cameras: list[str] = field(default_factory=list)
    steps: int = 0
    bytes: int = 0  # size on disk of OUT
    source_bytes: int = 0  # size on disk of the store
    seconds: float = 0.0  # wall
    cpu_seconds: float = 0.0  # this process, user + system
    keys: dict[str, KeyReport] = field(default_factory=dict)
    left_out: list[tuple[str, str]] = field(default_factory=list)  # (what, why / where instead)

    def add_key(
        self, key: str, shape: tuple[int, ...], dtype: Any, nbytes: int = 0, note: str = ""
    ) -> None:
        kind = "-" if dtype in (None, "") else str(np.dtype(dtype))
        self.keys[key] = KeyReport([int(s) for s in shape], kind, int(nbytes), note)

    def leave_out(self, what: str, reason: str) -> None:
        self.left_out.append((what, reason))

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["left_out"] = [{"what": w, "reason": r} for w, r in self.left_out]
        return out

    def summary(self) -> str:
        lines = [
            f"{self.out}: {self.format} export of {self.source}: {len(self.episodes)} episodes, "
            f"{self.steps} steps, cameras {', '.join(self.cameras) or '-'}; "
            f"{human_bytes(self.bytes)} (the store: {human_bytes(self.source_bytes)}) in "
            f"{self.seconds:.1f} s",
            "written (key, dtype, shape, bytes on disk):",
        ]
        width = max((len(k) for k in self.keys), default=0)
        for key, k in self.keys.items():
            size = human_bytes(k.bytes) if k.bytes else "-"
            note = f"  ({k.note})" if k.note else ""
            lines.append(
                f"  {key:<{width}}  {k.dtype:<8} {str(tuple(k.shape)):<20} {size:>10}{note}"
            )
        if self.left_out:
            lines.append("left out / changed:")
            lines += [f"  {what}: {why}" for what, why in self.left_out]
        return "\n".join(lines)


# ------------------------------------------------------------------------------- the plan
@dataclass
class ExportPlan:
    """The store, the episodes and cameras to export, and how to read them."""

    store: DatasetStore
    episodes: list[int]
    cameras: list[str]
    progress: bool = True
    val_fraction: float = VAL_FRACTION
    split_seed: int = SPLIT_SEED
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def lengths(self) -> np.ndarray:
        return self.store.episode_lengths[self.episodes]

    @property
    def steps(self) -> int:
        return int(self.lengths.sum())

    @property
    def pointmap_scale(self) -> float:
        return float(self.store.attrs["pointmap"]["scale"])

    def camera_size(self, cam: str) -> tuple[int, int]:
        info = self.store.attrs["cameras"][cam]
        return int(info["height"]), int(info["width"])

    def is_val(self) -> np.ndarray:
        """Per exported episode: True where the store's train/val split (GeoHATDataset's, over
        the whole store, with val_fraction / split_seed) puts it in validation."""
        mask = val_mask(self.store.num_episodes, self.val_fraction, self.split_seed)
        return mask[self.episodes]

    def load(self, index: int) -> Episode:
        """Episode `index` of the store, with the selected cameras only."""
        sl = self.store.episode_slice(index)
        read = self.store.read
        cams = {
            cam: CameraFrames(
                rgb=read(f"{cam}/rgb", sl.start, sl.stop),
                pointmap=read(f"{cam}/pointmap", sl.start, sl.stop),
                pointmap_valid=read(f"{cam}/pointmap_valid", sl.start, sl.stop),
                intrinsic_cv=read(f"{cam}/intrinsic_cv", sl.start, sl.stop),
                cam_pose_wrt_base=(
                    read(f"{cam}/{CAMERA_POSE}", sl.start, sl.stop)
                    if self.store.has_camera_poses
                    else None
                ),
            )
            for cam in self.cameras
        }
        return Episode(
            cameras=cams,
            state=read("state", sl.start, sl.stop),
            action=read("action", sl.start, sl.stop),
            meta=self.store.episode_meta(index),
        )

    def iter_episodes(self, desc: str) -> Iterator[tuple[int, int, Episode]]:
        """(position in the export, store index, episode), with a progress bar in steps."""
        with tqdm(
            total=self.steps, unit="step", desc=desc, disable=not self.progress, dynamic_ncols=True
        ) as bar:
            for pos, index in enumerate(self.episodes):
                ep = self.load(index)
                yield pos, index, ep
                bar.update(ep.length)

    def metres(self, pointmap: np.ndarray) -> np.ndarray:
        """A stored (scaled) PointMap in metres, float32; invalid pixels stay 0."""
        return (pointmap.astype(np.float64) / self.pointmap_scale).astype(np.float32)

    def export_attrs(self, fmt: str) -> dict[str, Any]:
        """What every export records about its origin and the meaning of its numbers."""
        emb = self.store.embodiment
        cams = self.store.attrs["cameras"]
        return {
            "format": fmt,
            "source_store": str(self.store.path),
            "source_episodes": [int(i) for i in self.episodes],
            "embodiment": emb.name,
            "robot_type": emb.name,
            "control_hz": emb.control_hz,
            "state_names": emb.state_names,
            "action_names": emb.action_names,
            "action_kinds": emb.action_kinds,
            "action_subspaces": {"arm": emb.arm_dims, "base": emb.base_dims},
            "task": self.store.attrs.get("task"),
            "cameras": {
                cam: {
                    "height": cams[cam]["height"],
                    "width": cams[cam]["width"],
                    "frame": cams[cam].get("frame"),
                    "intrinsic_cv": cams[cam].get("intrinsic_cv"),
                }
                for cam in self.cameras
            },
            "pointmap": {
                "unit": "m",
                "frame": "camera opencv (x right, y down, z forward)",
                "invalid_value": 0.0,
                "store_scale_undone": self.pointmap_scale,
                "pixel_center": self.store.attrs["pointmap"].get("pixel_center"),
            },
            "split": {"val_fraction": self.val_fraction, "split_seed": self.split_seed},
        }


# ------------------------------------------------------------------------------- registry
WriteFn = Callable[[ExportPlan, Path, ExportReport], None]


@dataclass(frozen=True)
class ExportFormat:
    name: str
    write: WriteFn
    is_dir: bool  # the output is a folder (else one file)
    suffix: str  # conventional suffix of OUT
    description: str = ""


_REGISTRY: dict[str, ExportFormat] = {}
# Built-in formats load on first use, so one format's optional dependencies never block another.
_BUILTIN = {
    "diffusion_policy": "geohat_data.export.diffusion_policy",
    "robomimic": "geohat_data.export.robomimic",
    "lerobot": "geohat_data.export.lerobot",
    "mcap": "geohat_data.export.mcap",
}


def register_format(fmt: ExportFormat) -> ExportFormat:
    _REGISTRY[fmt.name] = fmt
    return fmt


def format_names() -> list[str]:
    return sorted(set(_REGISTRY) | set(_BUILTIN))


def get_format(name: str) -> ExportFormat:
    if name not in _REGISTRY and name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    if name not in _REGISTRY:
        raise ExportError(f"unknown export format {name!r} (known: {', '.join(format_names())})")
    return _REGISTRY[name]


# ------------------------------------------------------------------------------- selection
def parse_episodes(text: str | None, num_episodes: int, where: str = "") -> list[int] | None:
    """'0,2-5' -> [0, 2, 3, 4, 5] (ranges inclusive, order kept, duplicates refused)."""
    if text is None or not str(text).strip():
        return None
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ExportError(
                f"--episodes: {part!r} is not an episode index or a range like 2-5"
            ) from None
    return check_episodes(out, num_episodes, where)


def check_episodes(episodes: list[int], num_episodes: int, where: str = "") -> list[int]:
    bad = [i for i in episodes if not 0 <= i < num_episodes]
    prefix = f"{where}: " if where else ""
    if bad:
        raise ExportError(
            f"{prefix}episode {bad[0]} out of range (the store has episodes 0..{num_episodes - 1})"
        )
    dup = sorted({i for i in episodes if episodes.count(i) > 1})
    if dup:
        raise ExportError(f"{prefix}episode {dup[0]} selected twice")
    if not episodes:
        raise ExportError(f"{prefix}no episodes selected")
    return [int(i) for i in episodes]


def parse_cameras(text: str | None) -> list[str] | None:
    if text is None or not str(text).strip():
        return None
    return [c.strip() for c in str(text).split(",") if c.strip()]


# ------------------------------------------------------------------------------- export
def dir_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_siblings(out: Path) -> None:
    """Temporary siblings that exports killed before their rename left behind."""
    for stale in out.parent.glob(f".{out.name}.exporting-*"):
        try:
            pid = int(stale.name.rsplit(".exporting-", 1)[1].split("-")[0])
        except ValueError:
            continue
        if not _pid_alive(pid):
            _remove(stale)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _refuse_existing(out: Path) -> None:
    if out.exists() or out.is_symlink():
        what = "folder" if out.is_dir() else "file"
        raise ExportError(
            f"{out}: already exists (a {what}); an export never overwrites: choose another -o "
            "or remove it"
        )


def _publish(tmp: Path, out: Path, is_dir: bool) -> None:
    """Move the finished export into place without replacing anything that appeared there."""
    _refuse_existing(out)
    if is_dir:
        os.rename(tmp, out)  # fails on a non-empty folder that appeared meanwhile
        return
    try:
        os.link(tmp, out)  # no-clobber: fails if OUT appeared meanwhile
    except FileExistsError:
        _refuse_existing(out)
        raise
    except OSError:  # a file system without hard links
        os.rename(tmp, out)
        return
    tmp.unlink()


def export_store(
    store: str | Path | DatasetStore,
    fmt: str,
    out: str | Path,
    episodes: list[int] | str | None = None,
    cameras: list[str] | str | None = None,
    progress: bool = True,
    *,
    val_fraction: float = VAL_FRACTION,
    split_seed: int = SPLIT_SEED,
    options: dict[str, Any] | None = None,
) -> ExportReport:
    """Export the committed episodes of `store` (all, or `episodes`: indices or '0,2-5') with
    `cameras` (all, or a subset) to `out` in format `fmt` (`format_names()`).

    The output is built in a temporary sibling (`.<name>.exporting-<pid>-*`) and renamed to
    `out` at the end, so an interrupted export never leaves something that looks complete; an
    existing `out` is refused. `val_fraction` / `split_seed`: the train/val split (GeoHATDataset's
    defaults) for formats that record one. Returns what was written and what was left out.
    """
    spec = get_format(fmt)
    ds = store if isinstance(store, DatasetStore) else open_store(store)
    out = Path(out)
    _refuse_existing(out)
    if not out.absolute().parent.is_dir():
        raise ExportError(f"{out}: its folder {out.absolute().parent} does not exist")
    if isinstance(episodes, str):
        episodes = parse_episodes(episodes, ds.num_episodes, str(ds.path))
    if episodes is None:
        if ds.num_episodes == 0:
            raise ExportError(f"{ds.path}: the store has no committed episodes")
        episodes = list(range(ds.num_episodes))
    episodes = check_episodes(list(episodes), ds.num_episodes, str(ds.path))
    if isinstance(cameras, str):
        cameras = parse_cameras(cameras)
    if cameras is None:
        cameras = ds.cameras
    unknown = [c for c in cameras if c not in ds.cameras]
    if unknown:
        raise ExportError(
            f"{ds.path}: no camera {unknown[0]!r} (the store has: {', '.join(ds.cameras)})"
        )
    cameras = list(dict.fromkeys(cameras))
    plan = ExportPlan(
        ds, episodes, cameras, progress, float(val_fraction), int(split_seed), dict(options or {})
    )
    report = ExportReport(
        format=spec.name,
        out=str(out),
        source=str(ds.path),
        episodes=list(episodes),
        cameras=list(cameras),
        steps=plan.steps,
    )
    for cam in ds.cameras:
        if cam not in cameras:
            report.leave_out(f"camera {cam}", "not selected (--cameras)")
    _remove_stale_siblings(out.absolute())
    tmp = out.absolute().parent / f".{out.name}.exporting-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    if spec.is_dir:
        tmp.mkdir()
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        spec.write(plan, tmp, report)
        _publish(tmp, out, spec.is_dir)
    except BaseException:
        _remove(tmp)
        raise
    report.seconds = time.perf_counter() - wall
    report.cpu_seconds = time.process_time() - cpu
    report.bytes = dir_bytes(out)
    report.source_bytes = dir_bytes(ds.path)
    return report
