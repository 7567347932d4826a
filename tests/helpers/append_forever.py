"""Append synthetic episodes to a store until killed; prints `done <index>` after each commit.

Episode i is `synthetic_episode(seed=i, length=LENGTHS[i % 4])`, so a test can check every
committed episode's content after killing this process at a random moment.
"""

import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "1")

from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

LENGTHS = (9, 23, 17, 31)
CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}


def episode_for(index: int, emb: Embodiment):
    return synthetic_episode(emb, LENGTHS[index % len(LENGTHS)], seed=index)


def main(path: str, limit: int) -> None:
    emb = Embodiment.load("fetch_mshab")
    with EpisodeWriter(
        path, embodiment=emb, cameras=CAMERAS, task="kill_test", source="synthetic"
    ) as w:
        print(f"open {w.num_episodes}", flush=True)
        while w.num_episodes < limit:
            ep = episode_for(w.num_episodes, emb)
            i = w.append(ep)
            print(f"done {i}", flush=True)
        print("finished", flush=True)
        if len(sys.argv) > 3 and sys.argv[3] == "hold":
            sys.stdin.read()  # keep the lock until the parent closes stdin or kills us


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
