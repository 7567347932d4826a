"""Edit: wall and CPU seconds of `delete` (to a new store and in place) and `trim` on a
synthetic store (two 128x128 cameras, Fetch embodiment), against copying the same episodes
with `merge` (read + write through the writer, no checks, no validation, no swap), the
closest existing path. The overhead of an edit is its argument checks, the validation of the
new store and the publishing (rename / atomic exchange).

    python bench/bench_edit.py [--episodes 8] [--steps 40] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.edit import delete_episodes, trim_episodes  # noqa: E402
from geohat_data.store.merge import merge_stores  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="geohat_bench_edit_"))
    try:
        emb = Embodiment.load("fetch_mshab")
        src = work / "store.zarr"
        with EpisodeWriter(src, embodiment=emb, cameras=CAMERAS, task="b", source="sim") as w:
            for s in range(args.episodes):
                ep = synthetic_episode(emb, args.steps, seed=s)
                ep.meta.update(source="sim", seed=s, task="b")
                w.append(ep)
        n = args.episodes
        kept_steps = (n - 1) * args.steps
        print(f"store: {n} episodes x {args.steps} steps; the edits keep {n - 1} episodes")
        # Baseline: merge of the same n - 1 episodes (a store holding them, merged into a new one).
        part = work / "part.zarr"
        delete_episodes(src, episodes="0", out=part, progress=False)
        rows = [
            (
                "merge (copy, baseline)",
                _timed(lambda: merge_stores([part], work / "m.zarr", progress=False)),
            )
        ]
        rows.append(
            (
                "edit delete -o OUT",
                _timed(
                    lambda: delete_episodes(src, episodes="0", out=work / "d.zarr", progress=False)
                ),
            )
        )
        inplace = Path(shutil.copytree(src, work / "inplace.zarr"))
        rows.append(
            (
                "edit delete --in-place",
                _timed(
                    lambda: delete_episodes(inplace, episodes="0", in_place=True, progress=False)
                ),
            )
        )
        rows.append(
            (
                "edit trim (every episode -1 step)",
                _timed(
                    lambda: trim_episodes(
                        src, episodes=f"0-{n - 1}", start=1, out=work / "t.zarr", progress=False
                    )
                ),
            )
        )
        assert open_store(work / "d.zarr").num_steps == kept_steps
        base_wall, base_cpu = rows[0][1]
        for name, (wall, cpu) in rows:
            print(
                f"  {name:<36} {wall:6.2f} s wall ({wall / base_wall:4.2f}x)  {cpu:6.2f} s CPU "
                f"({cpu / base_cpu:4.2f}x)  {kept_steps / wall:6.0f} steps/s"
            )
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
