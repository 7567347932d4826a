"""Dataset edits: each reads a source store and writes a new one through EpisodeWriter.

`delete_episodes`, `keep_episodes`, `split_store`, `trim_episodes` and `rename_task` each turn
their arguments into a plan (which source episodes, which steps of each, what metadata changes)
and check all of it against the store before anything is written: an index out of range, a
selection that leaves nothing, a `--where` that does not parse or names an unknown field, a trim
range outside its episode, are errors, never deletions. One shared core then copies the planned
episodes, every array the source has (sliced on the step axis), into a new store with the
source's embodiment, cameras, task, layout and root attributes; the writer recomputes the
statistics, and `attrs["history"]` gets one entry (op, args, source, time, version, ...).

Never losing data:
  - The output is built in the sibling `.<OUT>.edit-new`, validated, then renamed to OUT: an
    interrupted edit leaves no OUT, and the same command resumes the build where it stopped (the
    sibling's history entry carries the plan's id; another plan's leftovers are removed). An
    existing OUT is an error, unless it is this very edit's finished output (then nothing to do).
  - `in_place=True` builds `.<STORE>.edit-new` the same way, validates it, then swaps it with
    STORE in one atomic `renameat2(RENAME_EXCHANGE)` (Linux), so STORE always holds the old or
    the new complete store; the old one is moved to `.<STORE>.edit-old` and then deleted. Where
    the exchange is unavailable, STORE is renamed to `.edit-old` first and the new one renamed
    in: a kill between the two leaves no STORE for that moment, and the next edit of STORE
    finishes the swap. A rerun of the same in-place edit after it was applied (e.g. after a kill
    during the clean-up) is recognised from the history and not applied twice (`repeat=True`
    applies it again).
The edit holds the writer lock of OUT (in place: of STORE) throughout, so no writer appends to
it meanwhile. `GEOHAT_KILL_AT=edit:built | edit:published | edit:moved-aside | edit:swapped`
(the writer's test hook) stops an edit in each window of publishing.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from geohat_data import __version__
from geohat_data.episode import CameraFrames, Episode
from geohat_data.splits import SPLIT_SEED, val_mask
from geohat_data.store.layout import CAMERA_POSE, array_specs
from geohat_data.store.lock import StoreLock
from geohat_data.store.reader import DatasetStore, StoreError, open_store
from geohat_data.store.validate import validate_store
from geohat_data.store.where import WhereError, compile_where
from geohat_data.store.writer import EpisodeWriter, _failpoint, store_exists

# Root attributes the writer sets itself when it creates the output.
_MANAGED_ATTRS = (
    "geohat_format",
    "task",
    "source",
    "embodiment",
    "control_hz",
    "cameras",
    "pointmap",
    "stats",
    "created",
    "camera_poses",
    "history",
)
# Camera attributes the writer derives from the episodes it is given.
_MANAGED_CAMERA_KEYS = ("frame", "intrinsic_cv", "intrinsics_constant")
NEW, OLD = "edit-new", "edit-old"
# Test hook: forces the two-rename swap of file systems without an atomic exchange.
NO_EXCHANGE_ENV = "GEOHAT_EDIT_NO_EXCHANGE"


class EditError(ValueError):
    """The edit cannot be made as asked (the message names the argument, episode or path)."""


# ----------------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Item:
    """One output episode: source episode `index`, its steps [start, end)."""

    index: int
    start: int
    end: int


MetaFn = Callable[[dict[str, Any], Item, int], dict[str, Any]]


def _same_meta(meta: dict[str, Any], item: Item, length: int) -> dict[str, Any]:
    return meta


@dataclass
class Output:
    path: Path
    items: list[Item]
    role: str = ""  # split: "train" / "val"


@dataclass
class Plan:
    op: str
    args: dict[str, Any]  # normalized: what the history records and a rerun is compared by
    outputs: list[Output]
    task: str
    edit_meta: MetaFn = _same_meta
    notes: list[str] = field(default_factory=list)


@dataclass
class OutputReport:
    path: str
    episodes: int
    steps: int
    role: str = ""
    resumed_episodes: int = 0  # already in the temporary sibling from an interrupted run
    already_done: bool = False  # OUT was this edit's finished output


@dataclass
class EditReport:
    op: str
    source: str
    in_place: bool
    episodes_in: int
    steps_in: int
    args: dict[str, Any] = field(default_factory=dict)
    outputs: list[OutputReport] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    recovered: list[str] = field(default_factory=list)  # what an interrupted edit left, finished
    already_applied: bool = False  # in place: the store's last edit is this one

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        lines = [f"recovered: {r}" for r in self.recovered]
        if self.already_applied:
            lines.append(
                f"{self.source}: nothing to do, its last edit already is this {self.op} "
                f"({json.dumps(self.args)}); pass --repeat to apply it again"
            )
            return "\n".join(lines)
        lines.append(
            f"{self.op}: {self.source} ({self.episodes_in} episodes, {self.steps_in} steps)"
        )
        for out in self.outputs:
            role = f" ({out.role})" if out.role else ""
            how = "replaced in place" if self.in_place else "written"
            if out.already_done:
                how = "already written by this edit, left as it is"
            elif out.resumed_episodes:
                how += f", resumed with {out.resumed_episodes} episodes already copied"
            lines.append(
                f"  -> {out.path}{role}: {out.episodes} episodes, {out.steps} steps; {how}"
            )
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _parse_episodes(text: str | list[int] | None, src: DatasetStore, option: str) -> list[int]:
    from geohat_data.export.common import ExportError, check_episodes, parse_episodes

    try:
        if isinstance(text, str):
            got = parse_episodes(text, src.num_episodes, str(src.path))
        else:
            got = None if text is None else check_episodes(list(text), src.num_episodes)
    except ExportError as exc:
        raise EditError(f"{option}: {exc}".replace("--episodes: ", "")) from None
    if not got:
        raise EditError(f"{option}: no episodes given")
    return got


def _select(
    src: DatasetStore, episodes: str | list[int] | None, where: str | None
) -> tuple[list[int], dict[str, Any]]:
    """The episodes `--episodes` or `--where` (exactly one) name, and the normalized args."""
    if (episodes is None) == (where is None):
        raise EditError("give exactly one of --episodes and --where")
    if episodes is not None:
        chosen = _parse_episodes(episodes, src, "--episodes")
        return sorted(chosen), {"episodes": sorted(chosen)}
    metas = src.all_episode_meta()
    try:
        predicate = compile_where(str(where), {k for m in metas for k in m})
        chosen = [i for i, m in enumerate(metas) if predicate(m)]
    except WhereError as exc:
        raise EditError(str(exc)) from None
    return chosen, {"where": str(where)}


def _whole(src: DatasetStore, indices: list[int]) -> list[Item]:
    lengths = src.episode_lengths
    return [Item(i, 0, int(lengths[i])) for i in indices]


def _plan_delete(src: DatasetStore, out: Path, episodes: Any, where: Any) -> Plan:
    chosen, args = _select(src, episodes, where)
    if not chosen:
        raise EditError(f"--where {where!r} matches no episode: nothing to delete")
    drop = set(chosen)
    kept = [i for i in range(src.num_episodes) if i not in drop]
    if not kept:
        raise EditError(
            f"this would delete all {src.num_episodes} episodes of {src.path}; an edit never "
            "leaves an empty store (remove the folder instead)"
        )
    return Plan("delete", args, [Output(out, _whole(src, kept))], src.attrs["task"])


def _plan_keep(src: DatasetStore, out: Path, episodes: Any, where: Any) -> Plan:
    chosen, args = _select(src, episodes, where)
    if not chosen:
        raise EditError(
            f"--where {where!r} matches no episode of {src.path}: nothing would be kept"
        )
    return Plan("keep", args, [Output(out, _whole(src, chosen))], src.attrs["task"])


def _plan_split(
    src: DatasetStore,
    out: Path,
    val_out: Path,
    val_fraction: float | None,
    split_seed: int,
    episodes: Any,
) -> Plan:
    if (val_fraction is None) == (episodes is None):
        raise EditError("give exactly one of --val-fraction and --episodes (the val episodes)")
    if episodes is not None:
        val = set(_parse_episodes(episodes, src, "--episodes"))
        args: dict[str, Any] = {"val_episodes": sorted(val)}
    else:
        fraction = float(val_fraction)  # type: ignore[arg-type]
        if not 0.0 < fraction < 1.0:
            raise EditError(f"--val-fraction {fraction}: must be between 0 and 1 (exclusive)")
        mask = val_mask(src.num_episodes, fraction, int(split_seed))
        val = {int(i) for i in np.flatnonzero(mask)}
        args = {"val_fraction": fraction, "split_seed": int(split_seed)}
    train = [i for i in range(src.num_episodes) if i not in val]
    if not train or not val:
        empty = "train" if not train else "val"
        raise EditError(
            f"the split of {src.num_episodes} episodes leaves the {empty} store empty; "
            "choose other episodes or another fraction"
        )
    if Path(out).absolute() == Path(val_out).absolute():
        raise EditError(f"-o and --val-out are the same path {out}")
    outputs = [
        Output(Path(out), _whole(src, train), "train"),
        Output(Path(val_out), _whole(src, sorted(val)), "val"),
    ]
    return Plan("split", args, outputs, src.attrs["task"])


def _trimmed(meta: dict[str, Any], item: Item, length: int) -> dict[str, Any]:
    """Metadata of a trimmed episode: the success step shifted by -start, or None when it was
    cut off; `trimmed` relative to the original recording (trims compose)."""
    if item.start == 0 and item.end == length:
        return meta
    meta = dict(meta)
    before = meta.get("trimmed") or {"start": 0, "source_length": length}
    old = meta.get("success_step")
    meta["success_step"] = (
        old - item.start if old is not None and item.start <= old < item.end else None
    )
    meta["trimmed"] = {
        "start": int(before["start"]) + item.start,
        "end": int(before["start"]) + item.end,
        "source_length": int(before["source_length"]),
        "source_success_step": before.get("source_success_step", old),
    }
    return meta


def _plan_trim(
    src: DatasetStore, out: Path, episodes: Any, start: int | None, end: int | None
) -> Plan:
    if start is None and end is None:
        raise EditError("give --start and/or --end (steps kept: start <= t < end)")
    chosen = set(_parse_episodes(episodes, src, "--episodes"))
    lengths = src.episode_lengths
    items, notes = [], []
    for i in range(src.num_episodes):
        n = int(lengths[i])
        if i not in chosen:
            items.append(Item(i, 0, n))
            continue
        s, e = (0 if start is None else int(start)), (n if end is None else int(end))
        if not 0 <= s < e <= n:
            raise EditError(
                f"episode {i} has {n} steps: --start {s} --end {e} must satisfy "
                f"0 <= start < end <= {n}"
            )
        if s == 0 and e == n:
            raise EditError(f"--start {s} --end {e} keep all {n} steps of episode {i}")
        success = src.episode_meta(i).get("success_step")
        if success is not None and not s <= success < e:
            notes.append(f"episode {i}: its success step {success} is cut off (now none)")
        items.append(Item(i, s, e))
    args = {"episodes": sorted(chosen), "start": start, "end": end}
    return Plan("trim", args, [Output(out, items)], src.attrs["task"], _trimmed, notes)


def _plan_rename(src: DatasetStore, out: Path, task: str) -> Plan:
    old = src.attrs["task"]
    if not task or not task.strip():
        raise EditError("--task: empty task name")
    if task == old:
        raise EditError(f"{src.path}: the task already is {task!r}")

    def renamed(meta: dict[str, Any], item: Item, length: int) -> dict[str, Any]:
        return {**meta, "task": task} if meta.get("task") == old else meta

    items = _whole(src, list(range(src.num_episodes)))
    return Plan("rename-task", {"task": task, "from": old}, [Output(out, items)], task, renamed)


# ----------------------------------------------------------------------------- identity
def _source_digest(src: DatasetStore) -> str:
    """What the plan is applied to: the committed episodes and their metadata."""
    h = hashlib.sha256()
    h.update(np.asarray(src.episode_ends, dtype=np.int64).tobytes())
    h.update(json.dumps(src.all_episode_meta(), sort_keys=True).encode())
    h.update(json.dumps([src.attrs.get("task"), src.attrs.get("history", [])]).encode())
    return h.hexdigest()[:16]


def _plan_id(plan: Plan, out: Output, src: DatasetStore, digest: str, in_place: bool) -> str:
    key = [plan.op, plan.args, str(src.path.absolute()), digest, in_place, out.role]
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _last_history(path: Path) -> dict[str, Any] | None:
    """The last history entry of the store at `path` (None: no store, no history, unreadable)."""
    if not store_exists(path):
        return None
    try:
        history = open_store(path).attrs.get("history") or []
    except StoreError:
        return None
    return history[-1] if history else None


def _sibling(path: Path, kind: str) -> Path:
    path = Path(path).absolute()
    return path.parent / f".{path.name}.{kind}"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _remove_tmp(tmp: Path) -> None:
    """A temporary store and what its writer kept beside it (only while OUT's lock is held)."""
    _remove(tmp)
    for stale in tmp.parent.glob(f".{tmp.name}.*"):  # its lock, a killed creation
        _remove(stale)


# ----------------------------------------------------------------------------- the core
def _read_item(
    src: DatasetStore, item: Item, meta_fn: MetaFn
) -> tuple[Episode, dict[str, np.ndarray]]:
    """Steps [start, end) of a source episode: every data array, as an Episode plus the arrays
    the Episode record has no field for."""
    sl = src.episode_slice(item.index)
    a, b = sl.start + item.start, sl.start + item.end
    rows = {key: src.read(key, a, b) for key in src.arrays}
    poses = src.has_camera_poses
    cameras = {
        cam: CameraFrames(
            rgb=rows.pop(f"{cam}/rgb"),
            pointmap=rows.pop(f"{cam}/pointmap"),
            pointmap_valid=rows.pop(f"{cam}/pointmap_valid"),
            intrinsic_cv=rows.pop(f"{cam}/intrinsic_cv"),
            cam_pose_wrt_base=rows.pop(f"{cam}/{CAMERA_POSE}") if poses else None,
        )
        for cam in src.cameras
    }
    meta = meta_fn(dict(src.episode_meta(item.index)), item, sl.stop - sl.start)
    ep = Episode(cameras, rows.pop("state"), rows.pop("action"), meta)
    return ep, rows


def _writer_args(src: DatasetStore, task: str, entry: dict[str, Any]) -> dict[str, Any]:
    cameras = {
        cam: {k: v for k, v in info.items() if k not in _MANAGED_CAMERA_KEYS}
        for cam, info in src.attrs["cameras"].items()
    }
    attrs = {k: v for k, v in src.attrs.items() if k not in _MANAGED_ATTRS}
    attrs["history"] = [*(src.attrs.get("history") or []), entry]
    pm = src.attrs["pointmap"]
    return {
        "embodiment": src.embodiment,
        "cameras": cameras,
        "task": task,
        "source": src.attrs["source"],
        "attrs": attrs,
        "layout": src.attrs["geohat_format"]["layout"],
        "pointmap_scale": float(pm["scale"]),
        "max_depth_m": float(pm["valid_depth_m"][1]),
        "camera_poses": src.has_camera_poses,
    }


def _check_arrays(src: DatasetStore) -> None:
    """Every source array must exist in a store created with the source's layout."""
    cams = {c: i for c, i in src.attrs["cameras"].items()}
    emb = src.embodiment
    optional = (CAMERA_POSE,) if src.has_camera_poses else ()
    layout = src.attrs["geohat_format"]["layout"]
    specs = array_specs(layout, cams, emb.state_dim, emb.action_dim, optional)
    extra = sorted(set(src.arrays) - set(specs))
    if extra:
        raise EditError(
            f"{src.path}: data/{extra[0]} is not in the store's layout, so a new store could "
            "not hold it; an edit never drops an array"
        )


def _build(
    src: DatasetStore, plan: Plan, out: Output, entry: dict[str, Any], progress: bool
) -> tuple[Path, int]:
    """Write `out`'s episodes into its temporary sibling (resuming a build of the same plan),
    validate it; returns the sibling and how many episodes were already there."""
    tmp = _sibling(out.path, NEW)
    if tmp.exists() and (_last_history(tmp) or {}).get("plan_id") != entry["plan_id"]:
        _remove_tmp(tmp)  # another edit's, or this one's before the source changed
    steps = sum(i.end - i.start for i in out.items)
    with EpisodeWriter(tmp, **_writer_args(src, plan.task, entry)) as writer:
        done = writer.num_episodes
        if done > len(out.items):
            raise EditError(f"{tmp}: holds more episodes than the plan; remove it and rerun")
        with tqdm(
            total=steps, unit="step", desc=plan.op, disable=not progress, dynamic_ncols=True
        ) as bar:
            bar.update(sum(i.end - i.start for i in out.items[:done]))
            for item in out.items[done:]:
                ep, extra = _read_item(src, item, plan.edit_meta)
                writer.append(ep, extra)
                bar.update(item.end - item.start)
    _failpoint("edit:built")
    check = validate_store(tmp, images=False)
    built = open_store(tmp)
    if not check.ok or built.num_episodes != len(out.items) or built.num_steps != steps:
        _remove_tmp(tmp)
        raise EditError(
            f"{tmp}: the new store does not validate ({'; '.join(check.errors) or 'wrong size'}); "
            f"{src.path} is untouched"
        )
    return tmp, done


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if os.environ.get(NO_EXCHANGE_ENV):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(err, f"exchanging {a} and {b}: {os.strerror(err)}")


def _swap_in(path: Path, tmp: Path) -> None:
    """Put the validated store `tmp` at `path`; the old store goes to `.edit-old`, then away."""
    old = _sibling(path, OLD)
    if _exchange(tmp, path):
        _failpoint("edit:swapped")
        os.rename(tmp, old)
    else:
        os.rename(path, old)
        _failpoint("edit:moved-aside")
        os.rename(tmp, path)
        _failpoint("edit:swapped")
    _remove(old)
    _remove_tmp(tmp)


def _recover_in_place(path: Path) -> list[str]:
    """Finish what an in-place edit killed while swapping left (the caller holds the lock)."""
    path = Path(path).absolute()
    tmp, old = _sibling(path, NEW), _sibling(path, OLD)
    done: list[str] = []
    if old.exists() and not store_exists(path):
        # Killed between the two renames: the new store was validated before the old one moved.
        if store_exists(tmp) and validate_store(tmp, images=False).ok:
            os.rename(tmp, path)
            done.append(f"{path}: the interrupted swap finished (the new store put in place)")
        else:
            os.rename(old, path)
            done.append(f"{path}: the old store put back (the new one was not complete)")
    if old.exists():
        _remove(old)
        done.append(f"{path}: removed the old store an interrupted edit left at {old.name}")
    if not tmp.exists():
        _remove_tmp(tmp)  # the lock file of a finished swap's temporary store
    elif store_exists(path) and store_exists(tmp):
        # After an exchange, tmp holds the old store: its history is the new one's less one.
        try:
            new_history = open_store(path).attrs.get("history") or []
            tmp_history = open_store(tmp).attrs.get("history") or []
        except StoreError:
            return done
        if new_history and new_history[-1].get("in_place") and tmp_history == new_history[:-1]:
            _remove_tmp(tmp)
            done.append(f"{path}: removed the old store an interrupted edit left at {tmp.name}")
    return done


def _run(
    source: str | Path,
    op: str,
    request: dict[str, Any],
    planner: Callable[[DatasetStore, Path], Plan],
    out: str | Path | None,
    in_place: bool,
    repeat: bool,
    progress: bool,
) -> EditReport:
    source = Path(source)
    if in_place and out is not None:
        raise EditError("give -o OUT or --in-place, not both")
    if not in_place and out is None:
        raise EditError("give -o OUT (a new store) or --in-place (replace the store)")
    locks: list[StoreLock] = []
    try:
        recovered: list[str] = []
        if in_place:
            locks.append(StoreLock(source).acquire())
            recovered = _recover_in_place(source)
        src = open_store(source)
        # The same command again (e.g. after a kill during the clean-up of a swap) finds its
        # own entry last in the history: never applied twice unless asked.
        request = json.loads(json.dumps(request, default=str))
        last = (src.attrs.get("history") or [None])[-1] or {}
        same = last.get("op") == op and last.get("request") == request
        if in_place and not repeat and last.get("in_place") and same:
            report = EditReport(op, str(src.path), True, src.num_episodes, src.num_steps)
            report.args, report.recovered = last.get("args", {}), recovered
            report.already_applied = True
            return report
        if src.num_episodes == 0:
            raise EditError(f"{source}: the store has no committed episodes")
        plan = planner(src, source if in_place else Path(out))  # type: ignore[arg-type]
        _check_arrays(src)
        report = EditReport(
            plan.op, str(src.path), in_place, src.num_episodes, src.num_steps, plan.args
        )
        report.recovered, report.notes = recovered, plan.notes
        digest = _source_digest(src)
        resolved = {src.path.absolute()}
        for o in plan.outputs:
            if not in_place and o.path.absolute() in resolved:
                raise EditError(f"{o.path} is the source; write a new store or use --in-place")
            if not o.path.absolute().parent.is_dir():
                raise EditError(f"{o.path}: its folder {o.path.absolute().parent} does not exist")
        entries = []
        for o in plan.outputs:
            entry = {
                "op": plan.op,
                "args": plan.args,
                "request": request,
                "source": str(src.path.absolute()),
                "source_digest": digest,
                "source_episodes": [it.index for it in o.items],
                "episodes_in": src.num_episodes,
                "episodes_out": len(o.items),
                "steps_in": src.num_steps,
                "steps_out": sum(it.end - it.start for it in o.items),
                "in_place": in_place,
                "role": o.role or None,
                "plan_id": _plan_id(plan, o, src, digest, in_place),
                "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "geohat_data": __version__,
            }
            entries.append(entry)
            if in_place:
                continue
            locks.append(StoreLock(o.path).acquire())
            exists = o.path.exists() or o.path.is_symlink()
            if exists and (_last_history(o.path) or {}).get("plan_id") != entry["plan_id"]:
                raise EditError(
                    f"{o.path}: already exists; an edit never overwrites (choose another "
                    "path, or --in-place to replace the store itself)"
                )
        for o, entry in zip(plan.outputs, entries, strict=True):
            rep = OutputReport(str(o.path), entry["episodes_out"], entry["steps_out"], o.role)
            report.outputs.append(rep)
            if not in_place and o.path.exists():
                rep.already_done = True  # finished by an earlier run of this very command
                _remove_tmp(_sibling(o.path, NEW))  # what it may have left: its lock
                continue
            tmp, rep.resumed_episodes = _build(src, plan, o, entry, progress)
            if in_place:
                _swap_in(source, tmp)
            else:
                os.rename(tmp, o.path)
                _failpoint("edit:published")
                _remove_tmp(tmp)
        return report
    finally:
        for lock in locks:
            lock.release()


# ----------------------------------------------------------------------------- operations
def delete_episodes(
    store: str | Path,
    *,
    episodes: str | list[int] | None = None,
    where: str | None = None,
    out: str | Path | None = None,
    in_place: bool = False,
    repeat: bool = False,
    progress: bool = True,
) -> EditReport:
    """A copy of `store` without the episodes `episodes` ('3,7-9' or indices) or `where`
    (an expression, `geohat_data.store.where`) selects, written to `out` or in place."""
    request = {"episodes": episodes, "where": where}

    def planner(src: DatasetStore, o: Path) -> Plan:
        return _plan_delete(src, o, episodes, where)

    return _run(store, "delete", request, planner, out, in_place, repeat, progress)


def keep_episodes(
    store: str | Path,
    *,
    where: str | None = None,
    episodes: str | list[int] | None = None,
    out: str | Path | None = None,
    in_place: bool = False,
    repeat: bool = False,
    progress: bool = True,
) -> EditReport:
    """A copy of `store` with only the episodes `where` (or `episodes`) selects, in order."""
    request = {"episodes": episodes, "where": where}

    def planner(src: DatasetStore, o: Path) -> Plan:
        return _plan_keep(src, o, episodes, where)

    return _run(store, "keep", request, planner, out, in_place, repeat, progress)


def split_store(
    store: str | Path,
    out: str | Path,
    val_out: str | Path,
    *,
    val_fraction: float | None = None,
    split_seed: int = SPLIT_SEED,
    episodes: str | list[int] | None = None,
    progress: bool = True,
) -> EditReport:
    """Two stores: `val_out` with the val episodes (GeoHATDataset's split of `store` by
    `val_fraction` / `split_seed`, or `episodes`), `out` with the rest, both in store order."""

    def planner(src: DatasetStore, o: Path) -> Plan:
        return _plan_split(src, o, Path(val_out), val_fraction, split_seed, episodes)

    request = {"val_fraction": val_fraction, "split_seed": split_seed, "episodes": episodes}
    return _run(store, "split", request, planner, out, False, False, progress)


def trim_episodes(
    store: str | Path,
    *,
    episodes: str | list[int],
    start: int | None = None,
    end: int | None = None,
    out: str | Path | None = None,
    in_place: bool = False,
    repeat: bool = False,
    progress: bool = True,
) -> EditReport:
    """Keep steps [start, end) of the episodes `episodes` (the others whole): each trimmed
    episode's success step shifts by -start (None when cut off) and `trimmed` records the
    range relative to the original recording."""
    request = {"episodes": episodes, "start": start, "end": end}

    def planner(src: DatasetStore, o: Path) -> Plan:
        return _plan_trim(src, o, episodes, start, end)

    return _run(store, "trim", request, planner, out, in_place, repeat, progress)


def rename_task(
    store: str | Path,
    task: str,
    *,
    out: str | Path | None = None,
    in_place: bool = False,
    repeat: bool = False,
    progress: bool = True,
) -> EditReport:
    """The store with its `task` attribute (and each episode's `task` that equalled the old
    name) set to `task`."""

    def planner(src: DatasetStore, o: Path) -> Plan:
        return _plan_rename(src, o, task)

    return _run(store, "rename-task", {"task": task}, planner, out, in_place, repeat, progress)
