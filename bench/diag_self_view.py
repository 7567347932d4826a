"""How much of a camera's view is the robot itself: the share of valid PointMap pixels nearer
than `--near-m` to the camera, by episode step.

Run: ``.venv/bin/python bench/diag_self_view.py STORE [STORE ...] [--camera head]
[--at-steps 0,5,10,20,40,60] [--near-m 0.45] [--every 4]``.

On Fetch's head camera nothing of the scene comes nearer than about half a metre (the table,
the cabinet and the floor are further), so what is nearer is the robot's own arm and gripper.
Printed per store and step: the median share over every `--every`-th episode and its 90th
percentile.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stores", type=Path, nargs="+")
    ap.add_argument("--camera", default="head")
    ap.add_argument("--at-steps", default="0,5,10,20,40,60")
    ap.add_argument("--near-m", type=float, default=0.45)
    ap.add_argument("--every", type=int, default=4, help="read every k-th episode")
    args = ap.parse_args()
    from geohat_data.geometry import POINTMAP_SCALE
    from geohat_data.store.reader import open_store

    steps = [int(x) for x in args.at_steps.split(",") if x.strip()]
    for path in args.stores:
        st = open_store(path)
        if args.camera not in st.cameras:
            raise SystemExit(f"{path}: no camera {args.camera!r} (has {st.cameras})")
        scale = float(st.attrs.get("pointmap", {}).get("scale", POINTMAP_SCALE))
        rows = []
        for k in steps:
            shares = []
            for e in range(0, st.num_episodes, max(1, args.every)):
                if k >= int(st.episode_lengths[e]):
                    continue
                t = int(st.episode_starts[e]) + k
                z_m = st.read(f"{args.camera}/pointmap", t, t + 1)[0, ..., 2] / scale
                valid = st.read(f"{args.camera}/pointmap_valid", t, t + 1)[0].astype(bool)
                shares.append(float(((z_m < args.near_m) & valid).mean()))
            if shares:
                rows.append(
                    f"step {k}: {100 * np.median(shares):.0f} % "
                    f"(p90 {100 * np.percentile(shares, 90):.0f})"
                )
        print(f"{path} {args.camera}, nearer than {args.near_m:g} m: " + "; ".join(rows))


if __name__ == "__main__":
    main()
