"""Where the task object is in each camera of a store: in view or not, and how many pixels wide.

Run: ``.venv/bin/python bench/diag_object_in_view.py STORE [--at-steps 0,5,10,20,40]
[--size-m 0.04]``.

Needs a store that records the object position (`--privileged-extra obj_pos_wrt_base`, or
obj_pose_wrt_base) and camera poses (format version 2). At each listed episode step, the
recorded object centre is taken into the camera frame (`cam_pose_wrt_base`), projected with the
step's intrinsics and checked against the image bounds and the PointMap (occluded: something
nearer at that pixel than the object's own nearest surface could be, half its diagonal plus
1 cm: a 4 cm cube's faces are up to 3.5 cm nearer than its centre, so a tighter margin counts
the cube as hiding itself). Printed per camera and step: the share of episodes where it is
visible, outside the image and occluded, and the median width in pixels of an object
`--size-m` wide at its distance; then per step the share seen by at least one camera and how
far the object has moved in the base frame since step 0 (median m).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CLASSES = ("visible", "outside", "occluded")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path)
    ap.add_argument("--at-steps", default="0,5,10,20,40")
    ap.add_argument("--size-m", type=float, default=0.04, help="object width (m); the cube's")
    args = ap.parse_args()
    from geohat_data.geometry import POINTMAP_SCALE
    from geohat_data.store.reader import open_store

    st = open_store(args.store)
    names = st.embodiment.state_names
    for extra in ("obj_pos_wrt_base", "obj_pose_wrt_base"):
        if f"{extra}_0" in names:
            cols = [names.index(f"{extra}_{i}") for i in range(3)]
            break
    else:
        raise SystemExit(f"{args.store}: the state records no object position (names: {names})")
    scale = float(st.attrs.get("pointmap", {}).get("scale", POINTMAP_SCALE))
    state = st.read("state")
    steps = [int(x) for x in args.at_steps.split(",") if x.strip()]
    margin = args.size_m * np.sqrt(3.0) / 2 + 0.01
    starts, lengths = st.episode_starts, st.episode_lengths
    # (camera, step) -> {episode: class}; an episode shorter than the step is left out.
    seen: dict[tuple[str, int], dict[int, str]] = {}
    for cam in st.cameras:
        pose = st.read(f"{cam}/cam_pose_wrt_base")
        K = st.read(f"{cam}/intrinsic_cv")
        for k in steps:
            classes: dict[int, str] = seen.setdefault((cam, k), {})
            width = []
            for e in range(st.num_episodes):
                if k >= int(lengths[e]):
                    continue
                t = int(starts[e]) + k
                x, y, z = (np.linalg.inv(pose[t]) @ np.append(state[t, cols], 1.0))[:3]
                if z <= 0:  # behind the camera
                    classes[e] = "outside"
                    continue
                H, W = st.read(f"{cam}/pointmap_valid", t, t + 1).shape[1:3]
                u, v = K[t, 0, 0] * x / z + K[t, 0, 2], K[t, 1, 1] * y / z + K[t, 1, 2]
                width.append(K[t, 0, 0] * args.size_m / z)
                if not (0 <= u < W and 0 <= v < H):
                    classes[e] = "outside"
                    continue
                nearest = st.read(f"{cam}/pointmap", t, t + 1)[0, int(v), int(u), 2] / scale
                classes[e] = "occluded" if 0 < nearest < z - margin else "visible"
            share = {
                c: 100 * list(classes.values()).count(c) / max(1, len(classes)) for c in CLASSES
            }
            print(
                f"{cam:<6} step {k:>3}: visible in {share['visible']:5.1f} % of "
                f"{len(classes)} episodes (outside the image {share['outside']:.1f} %, occluded "
                f"{share['occluded']:.1f} %); {args.size_m * 100:g} cm is "
                f"{np.median(width):.1f} px wide (median)"
            )
    # Per step: seen by at least one camera, and how far the object has moved in the base
    # frame since step 0 (the base's turn and drive so far: what early estimates commit to).
    for k in steps:
        episodes = [e for e in range(st.num_episodes) if k < int(lengths[e])]
        if not episodes:
            continue
        any_cam = [any(seen[(c, k)].get(e) == "visible" for c in st.cameras) for e in episodes]
        moved = [
            np.linalg.norm(state[int(starts[e]) + k, cols[:2]] - state[int(starts[e]), cols[:2]])
            for e in episodes
        ]
        print(
            f"any    step {k:>3}: visible to a camera in {100 * np.mean(any_cam):5.1f} %; the "
            f"object moved {np.median(moved):.2f} m in the base frame since step 0 (median)"
        )


if __name__ == "__main__":
    main()
