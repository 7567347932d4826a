"""Training-loader throughput: GeoHATDataset's batched path against diffusion_policy's pattern.

Run: ``.venv/bin/python bench/bench_loader.py [--store PATH] [--episodes 20] [--length 100]
[--batch 64] [--batches 30] [--workers 0,2]``.

Without --store a store of synthetic episodes is written first (EpisodeWriter, kept under --out
if given, else in a temporary directory).

Baseline = diffusion_policy's access pattern, reproduced faithfully: the whole store loaded into
RAM as numpy arrays (ReplayBuffer), window indices (buffer_start, buffer_end, sample_start,
sample_end) precomputed per sample as SequenceSampler's create_indices does (pad_after = H - 1,
so every step t starts a window), `sample_sequence` slicing per sample with `key_first_k` for
observation keys (only the first frame is copied into a NaN-filled horizon-long array) and edge
padding, `__getitem__` turning images channel-first float32 / 255 and casting the rest, dict of
numpy -> torch, torch's default collate, a plain DataLoader. As in diffusion_policy, it neither
crops nor normalizes (its policy does both on the GPU), so it returns full 128 px frames.

GeoHAT = GeoHATDataset (RAM cache) + make_loader: one get_batch per batch (vectorized gathers,
random 126 px crop, normalized state / action chunks, is_pad). The matched row uses
rgb_dtype="float32" (same image dtype as the baseline); the uint8 row is the default.
"""

from __future__ import annotations

import os

# Single-threaded figures, comparable across machines: set before numpy / torch are imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader, Dataset  # noqa: E402

from geohat_data.dataset import GeoHATDataset, make_loader  # noqa: E402
from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}


def build_store(path: Path, episodes: int, length: int) -> None:
    emb = Embodiment.load("fetch_mshab")
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="bench", source="synthetic") as w:
        for i in range(episodes):
            w.append(synthetic_episode(emb, length, seed=i))


# ------------------------------------------------------------------ diffusion_policy baseline
def create_indices(episode_ends: np.ndarray, sequence_length: int, pad_before: int = 0,
                   pad_after: int = 0) -> np.ndarray:
    """SequenceSampler's create_indices (numba there; plain Python here, it runs once)."""
    pad_before = min(max(pad_before, 0), sequence_length - 1)
    pad_after = min(max(pad_after, 0), sequence_length - 1)
    indices = []
    for i in range(len(episode_ends)):
        start_idx = 0 if i == 0 else int(episode_ends[i - 1])
        episode_length = int(episode_ends[i]) - start_idx
        for idx in range(-pad_before, episode_length - sequence_length + pad_after + 1):
            buffer_start_idx = max(idx, 0) + start_idx
            buffer_end_idx = min(idx + sequence_length, episode_length) + start_idx
            start_offset = buffer_start_idx - (idx + start_idx)
            end_offset = (idx + sequence_length + start_idx) - buffer_end_idx
            indices.append([buffer_start_idx, buffer_end_idx,
                            start_offset, sequence_length - end_offset])
    return np.array(indices, dtype=np.int64)


class DPSequenceSampler:
    def __init__(self, replay_buffer: dict[str, np.ndarray], episode_ends: np.ndarray,
                 sequence_length: int, pad_after: int, key_first_k: dict[str, int]) -> None:
        self.indices = create_indices(episode_ends, sequence_length, 0, pad_after)
        self.replay_buffer = replay_buffer
        self.keys = list(replay_buffer)
        self.sequence_length = sequence_length
        self.key_first_k = key_first_k

    def __len__(self) -> int:
        return len(self.indices)

    def sample_sequence(self, idx: int) -> dict[str, np.ndarray]:
        buffer_start_idx, buffer_end_idx, sample_start_idx, sample_end_idx = self.indices[idx]
        result = {}
        for key in self.keys:
            input_arr = self.replay_buffer[key]
            if key not in self.key_first_k:
                sample = input_arr[buffer_start_idx:buffer_end_idx]
            else:
                n_data = buffer_end_idx - buffer_start_idx
                k_data = min(self.key_first_k[key], n_data)
                with np.errstate(invalid="ignore"):  # NaN into uint8/bool, as upstream does
                    sample = np.full((n_data,) + input_arr.shape[1:], fill_value=np.nan,
                                     dtype=input_arr.dtype)
                sample[:k_data] = input_arr[buffer_start_idx:buffer_start_idx + k_data]
            data = sample
            if (sample_start_idx > 0) or (sample_end_idx < self.sequence_length):
                data = np.zeros((self.sequence_length,) + input_arr.shape[1:], dtype=input_arr.dtype)
                if sample_start_idx > 0:
                    data[:sample_start_idx] = sample[0]
                if sample_end_idx < self.sequence_length:
                    data[sample_end_idx:] = sample[-1]
                data[sample_start_idx:sample_end_idx] = sample
            result[key] = data
        return result


class DPImageDataset(Dataset):
    """diffusion_policy's real image dataset __getitem__ over our arrays (n_obs_steps = 1)."""

    def __init__(self, store_path: Path, horizon: int) -> None:
        store = open_store(store_path)
        self.rgb_keys = [f"{c}/rgb" for c in store.cameras]
        self.lowdim_keys = [f"{c}/{a}" for c in store.cameras for a in ("pointmap", "pointmap_valid")]
        self.lowdim_keys.append("state")
        buffer = {k: store.read(k) for k in self.rgb_keys + self.lowdim_keys + ["action"]}
        self.sampler = DPSequenceSampler(
            buffer, store.episode_ends, horizon, pad_after=horizon - 1,
            key_first_k={k: 1 for k in self.rgb_keys + self.lowdim_keys})
        self.n_obs_steps = 1

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        data = self.sampler.sample_sequence(idx)
        t_slice = slice(self.n_obs_steps)
        obs = {}
        for key in self.rgb_keys:
            obs[key] = np.moveaxis(data[key][t_slice], -1, 1).astype(np.float32) / 255.0
            del data[key]
        for key in self.lowdim_keys:
            dtype = bool if data[key].dtype == bool else np.float32
            obs[key] = data[key][t_slice].astype(dtype)
            del data[key]
        action = data["action"].astype(np.float32)
        return {"obs": {k: torch.from_numpy(v) for k, v in obs.items()},
                "action": torch.from_numpy(action)}


class TransportFloor(Dataset):
    """Batches of exactly GeoHAT's shapes and dtypes, allocated and returned with no gathering:
    what handing that many bytes from a worker to the main process costs by itself."""

    def __init__(self, like: dict[str, Any]) -> None:
        self.like = like

    def __len__(self) -> int:
        return 1 << 30

    def __getitem__(self, i: int) -> dict[str, Any]:
        return _empty_like(self.like)


def _empty_like(tree: dict[str, Any]) -> dict[str, Any]:
    return {k: _empty_like(v) if isinstance(v, dict) else torch.empty_like(v)
            for k, v in tree.items()}


# ------------------------------------------------------------------------------ timing
def run_loader(loader: Any, batches: int) -> tuple[float, float]:
    """(seconds to the first batch, samples/s over the next `batches`)."""
    t0 = time.perf_counter()
    it = iter(loader)
    first = next(it)
    t1 = time.perf_counter()
    n = 0
    for _ in range(batches):
        b = next(it)
        n += len(b["action"] if "action" in b else b["step"])
    t2 = time.perf_counter()
    del first, it
    return t1 - t0, n / (t2 - t1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="existing store (else a synthetic one is written)")
    ap.add_argument("--out", type=Path, help="where to write the synthetic store (kept)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=30, help="timed batches per configuration")
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--workers", default="0,2", help="comma-separated num_workers values")
    args = ap.parse_args()
    torch.set_num_threads(1)
    workers = [int(w) for w in args.workers.split(",")]

    tmp = None
    store = args.store
    if store is None:
        if args.out is None:
            tmp = tempfile.TemporaryDirectory(prefix="bench_loader_")
            store = Path(tmp.name) / "bench.zarr"
        else:
            store = args.out
        if not (store / "zarr.json").exists():
            t = time.perf_counter()
            build_store(store, args.episodes, args.length)
            print(f"wrote {args.episodes} x {args.length} steps to {store} "
                  f"in {time.perf_counter() - t:.1f} s")
    info = open_store(store)
    print(f"store: {store} ({info.num_episodes} episodes, {info.num_steps} steps, "
          f"cameras {info.cameras}); batch {args.batch}, up to {args.batches} timed batches, "
          f"H = {args.horizon}, torch threads 1, {os.cpu_count()} CPUs")

    t = time.perf_counter()
    base = DPImageDataset(store, args.horizon)
    t_base = time.perf_counter() - t
    t = time.perf_counter()
    geo_f32 = GeoHATDataset(store, split="all", horizon=args.horizon, random_crop=True,
                            rgb_dtype="float32", progress=False)
    t_geo = time.perf_counter() - t
    geo_u8 = GeoHATDataset(store, split="all", horizon=args.horizon, random_crop=True,
                           progress=False)
    print(f"load into RAM: baseline {t_base:.2f} s, GeoHATDataset {t_geo:.2f} s")
    with tempfile.TemporaryDirectory(prefix="bench_loader_cache_") as cache:
        t = time.perf_counter()
        GeoHATDataset(store, split="all", cache="mmap", cache_dir=cache, progress=False)
        t_build = time.perf_counter() - t
        t = time.perf_counter()
        GeoHATDataset(store, split="all", cache="mmap", cache_dir=cache, progress=False)
        t_reuse = time.perf_counter() - t
    print(f"mmap cache: first build {t_build:.2f} s, reuse {t_reuse:.2f} s")
    floor = TransportFloor(geo_u8.get_batch(np.arange(args.batch)))

    # one pass only (a new pass restarts the workers): the first batch is untimed
    batches = min(args.batches, len(base) // args.batch - 1)
    if batches < args.batches:
        print(f"timing {batches} batches: the store has {len(base)} samples")
    rows = []
    for w in workers:
        mp = {"persistent_workers": False} if w else {}
        bl = DataLoader(base, batch_size=args.batch, shuffle=True, num_workers=w, **mp)
        f0, b_sps = run_loader(bl, batches)
        g0, g_sps = run_loader(make_loader(geo_f32, args.batch, shuffle=True, num_workers=w),
                               batches)
        u0, u_sps = run_loader(make_loader(geo_u8, args.batch, shuffle=True, num_workers=w),
                               batches)
        _, fl_sps = run_loader(DataLoader(floor, batch_size=None, num_workers=w), batches)
        rows.append((w, b_sps, g_sps, u_sps, fl_sps * args.batch / len(floor.like["step"]), f0, g0))

    print()
    print(f"{'workers':>7} | {'baseline (DP)':>13} | {'GeoHAT f32':>10} | {'ratio':>6} | "
          f"{'GeoHAT u8':>9} | {'ratio':>6} | {'transport floor u8':>18} | first batch DP / GeoHAT")
    print("-" * 110)
    for w, b_sps, g_sps, u_sps, fl_sps, f0, g0 in rows:
        print(f"{w:>7} | {b_sps:>13,.0f} | {g_sps:>10,.0f} | {g_sps / b_sps:>5.1f}x | "
              f"{u_sps:>9,.0f} | {u_sps / b_sps:>5.1f}x | {fl_sps:>18,.0f} | "
              f"{f0:.2f} s / {g0:.2f} s")
    print("\nFigures are samples/s. ratio = GeoHAT / baseline at the same num_workers (target >= 3x)."
          "\nGeoHAT f32 = rgb_dtype 'float32' (the baseline's image dtype); u8 = the default."
          "\ntransport floor = empty batches of GeoHAT u8's shapes through the same DataLoader: the"
          "\nceiling that shared-memory hand-over alone puts on any loader shipping those bytes.")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
