"""Summarize a store: episodes, steps, arrays (shape, dtype, chunks, bytes on disk), bytes per
step, episode-length and success-step statistics."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.store.reader import DatasetStore, all_arrays


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def _summary(x: np.ndarray) -> dict[str, float] | None:
    if x.size == 0:
        return None
    return {
        "min": float(x.min()),
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "max": float(x.max()),
    }


def store_info(path: str | Path) -> dict[str, Any]:
    """A JSON-serializable description of the store at `path`."""
    store = DatasetStore(path)
    steps = store.num_steps
    arrays = []
    total_disk = 0
    total_raw = 0
    for group in ("data", "meta"):
        for key, arr in all_arrays(store.root[group]).items():
            disk = _dir_bytes(store.path / group / key)
            raw = int(np.prod(arr.shape)) * (
                arr.dtype.itemsize if hasattr(arr.dtype, "itemsize") else 0
            )
            total_disk += disk
            if group == "data":
                total_raw += raw
            arrays.append(
                {
                    "key": f"{group}/{key}",
                    "shape": list(arr.shape),
                    "dtype": str(arr.dtype),
                    "chunks": list(arr.chunks),
                    "shards": list(arr.shards) if arr.shards else None,
                    "bytes_on_disk": disk,
                    "bytes_raw": raw,
                    "ratio": (raw / disk) if disk and raw else None,
                }
            )
    arrays.sort(key=lambda a: a["key"])
    lengths = store.episode_lengths
    metas = store.all_episode_meta()
    success = np.array([m["success_step"] for m in metas if m.get("success_step") is not None])
    sources = sorted({m.get("source", "?") for m in metas})
    return {
        "path": str(store.path),
        "task": store.attrs.get("task"),
        "source": store.attrs.get("source"),
        "embodiment": store.embodiment.name,
        "state_dim": store.embodiment.state_dim,
        "action_dim": store.embodiment.action_dim,
        "cameras": {
            c: {k: store.attrs["cameras"][c][k] for k in ("height", "width", "intrinsics_constant")}
            for c in store.cameras
        },
        "episodes": store.num_episodes,
        "steps": steps,
        "episode_sources": sources,
        "episode_length": _summary(lengths),
        "success_step": _summary(success),
        "episodes_with_success_step": int(success.size),
        "bytes_on_disk": total_disk,
        "bytes_raw_data": total_raw,
        "bytes_per_step": (total_disk / steps) if steps else None,
        "raw_bytes_per_step": (total_raw / steps) if steps else None,
        "arrays": arrays,
        "history": store.attrs.get("history") or [],  # the edits that made it (store/edit.py)
        "uncommitted_tail": any(a.shape[0] > steps for a in store.arrays.values()),
        "stats_current": store.stats_current(),
    }


def format_info(info: dict[str, Any]) -> str:
    """Human-readable text of `store_info`."""

    def kb(x: float | None) -> str:
        return "-" if x is None else f"{x / 1000:.1f} KB"

    lines = [
        f"{info['path']}",
        f"  task {info['task']}  source {info['source']}  embodiment {info['embodiment']} "
        f"(state {info['state_dim']}, action {info['action_dim']})",
        f"  episodes {info['episodes']}  steps {info['steps']}  on disk {info['bytes_on_disk'] / 1e6:.2f} MB  "
        f"per step {kb(info['bytes_per_step'])} (raw {kb(info['raw_bytes_per_step'])})",
    ]
    for name, key in (("episode length", "episode_length"), ("success step", "success_step")):
        s = info[key]
        if s:
            lines.append(
                f"  {name}: min {s['min']:.0f}  mean {s['mean']:.1f}  median {s['median']:.0f}  max {s['max']:.0f}"
            )
    lines.append(
        "  cameras: "
        + ", ".join(f"{c} {v['height']}x{v['width']}" for c, v in info["cameras"].items())
    )
    lines.append(
        f"  {'array':34s} {'shape':22s} {'dtype':8s} {'chunks':18s} {'disk':>10s} {'ratio':>6s}"
    )
    for a in info["arrays"]:
        ratio = f"{a['ratio']:.1f}x" if a["ratio"] else "-"
        chunks = "x".join(map(str, a["chunks"])) + (" (sharded)" if a["shards"] else "")
        lines.append(
            f"  {a['key']:34s} {str(tuple(a['shape'])):22s} {a['dtype']:8s} {chunks:18s} "
            f"{a['bytes_on_disk'] / 1e6:8.2f}MB {ratio:>6s}"
        )
    if info.get("history"):
        last = info["history"][-1]
        lines.append(
            f"  history: {len(info['history'])} edit(s), the last {last.get('op')} "
            f"{json.dumps(last.get('args'))} at {last.get('time')}"
        )
    if info["uncommitted_tail"]:
        lines.append(
            "  note: an uncommitted tail from an interrupted writer is present (trimmed on next write)"
        )
    return "\n".join(lines)


def episode_table(path: str | Path) -> list[dict[str, Any]]:
    """One row per committed episode (`info --episodes`): what a user picks edits or views by."""
    store = DatasetStore(path)
    rows = []
    for i, (meta, length) in enumerate(
        zip(store.all_episode_meta(), store.episode_lengths.tolist(), strict=True)
    ):
        source_file = meta.get("source_file")
        rows.append(
            {
                "index": i,
                "length": int(length),
                "success_step": meta.get("success_step"),
                "seed": meta.get("seed"),
                "source": Path(source_file).name if source_file else meta.get("source"),
                "trajectory": meta.get("trajectory"),
                "label": meta.get("label", meta.get("mshab_label")),
                "trimmed": meta.get("trimmed") is not None,
            }
        )
    return rows


def format_episode_table(rows: list[dict[str, Any]]) -> str:
    """The rows of `episode_table` as aligned text columns ('-' for a missing value)."""

    def cell(row: dict[str, Any], key: str) -> str:
        value = row[key]
        if key == "source" and row["trajectory"] is not None:
            value = f"{value}:{row['trajectory']}"
        if key == "length" and row["trimmed"]:
            value = f"{value}*"
        return "-" if value is None else str(value)

    columns = (("index", ">"), ("length", ">"), ("success_step", ">"), ("seed", ">"))
    columns += (("source", "<"), ("label", "<"))
    cells = [[cell(r, key) for key, _ in columns] for r in rows]
    heads = [key.replace("_", " ") for key, _ in columns]
    widths = [max([len(h)] + [len(c[j]) for c in cells]) for j, h in enumerate(heads)]
    lines = ["  ".join(f"{h:{a}{w}}" for h, (_, a), w in zip(heads, columns, widths, strict=True))]
    for c in cells:
        lines.append(
            "  ".join(f"{v:{a}{w}}" for v, (_, a), w in zip(c, columns, widths, strict=True))
        )
    if any(r["trimmed"] for r in rows):
        lines.append("* trimmed (meta 'trimmed' gives the range of the original recording)")
    return "\n".join(line.rstrip() for line in lines)
