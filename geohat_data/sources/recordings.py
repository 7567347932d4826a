"""Which converter a set of recordings needs, and running it: ROS bags (folders of recordings,
.bag / .db3 / .mcap) go to `sources.bags.convert_bags`, ManiSkill / MS-HAB .h5 files to
`sources.maniskill_h5.convert_h5` (the options only the h5 path has are refused for bags)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
# h5 conversion options (load_options keys) and the flag each comes from on the command line.
H5_OPTION_FLAGS = {
    "cameras": "--camera",
    "keep_failed": "--keep-failed",
    "truncate_at_success": "--no-truncate",
    "privileged_extras": "--privileged-extra",
    "zero_head_actions": "--zero-head-actions",
    "clip_actions": "--no-clip-actions",
}


@dataclass
class ConversionResult:
    """One converter call: the inputs it covered and its report, or the error that stopped it."""

    inputs: list[Path]
    kind: str  # "bags" or "h5"
    report: Any = None
    error: Exception | None = None

    @property
    def converted_nothing(self) -> bool:
        """An h5 file none of whose trajectories went in (not even as already there)."""
        r = self.report
        return self.kind == "h5" and r is not None and r.converted == 0 and r.skipped_existing == 0


def recordings_kind(inputs: Sequence[str | Path]) -> str:
    """'bags' or 'h5' for `inputs` (ValueError for a mix or a file that is neither)."""
    paths = [Path(p) for p in inputs]
    bags = [p for p in paths if p.suffix != ".h5"]
    if bags and len(bags) != len(paths):
        raise ValueError(
            "convert .h5 recordings and ROS bags in separate calls (different embodiments)"
        )
    for path in bags:
        if path.is_file() and path.suffix not in BAG_SUFFIXES:
            raise ValueError(
                f"{path}: not a recording (.h5, .bag, .db3, .mcap or a folder of bags)"
            )
    return "bags" if bags else "h5"


def convert_recordings(
    inputs: Sequence[str | Path],
    out: str | Path,
    *,
    task: str | None = None,
    config: str | Path | None = None,
    workers: int | None = None,
    full_hash: bool = False,
    progress: bool = True,
    ray: Any = None,
    **h5_options: Any,
) -> list[ConversionResult]:
    """Convert `inputs` into the store `out`. Bags: one call over them all (errors of single
    recordings are in its report; a store or map error raises). h5: one call per file, an error
    of one file recorded in its result and the others still converted. `h5_options` are
    `maniskill_h5.load_options` overrides (ValueError naming the flag when given for bags).
    `ray` (a cluster.RayOptions): decode on Ray (one task per bag recording or h5 block)."""
    paths = [Path(p) for p in inputs]
    given = {k: v for k, v in h5_options.items() if v is not None}
    if recordings_kind(paths) == "bags":
        if given:
            flags = ", ".join(H5_OPTION_FLAGS.get(k, k) for k in given)
            raise ValueError(f"{flags}: only for .h5 recordings, not ROS bags")
        from geohat_data.sources.bags import convert_bags

        report = convert_bags(
            paths,
            out,
            config=config,
            task=task,
            workers=workers,
            progress=progress,
            full_hash=full_hash,
            ray=ray,
        )
        return [ConversionResult(paths, "bags", report)]
    from geohat_data.config import ConfigError
    from geohat_data.sources.maniskill_h5 import H5ConvertError, convert_h5
    from geohat_data.store.lock import StoreLockedError
    from geohat_data.store.reader import StoreError

    results = []
    for path in paths:
        try:
            results.append(
                ConversionResult(
                    [path],
                    "h5",
                    convert_h5(
                        path,
                        out,
                        task=task,
                        config=config,
                        progress=progress,
                        ray=ray,
                        **given,
                    ),
                )
            )
        except (H5ConvertError, ConfigError, StoreError, StoreLockedError, ValueError) as exc:
            results.append(ConversionResult([path], "h5", error=exc))
    return results
