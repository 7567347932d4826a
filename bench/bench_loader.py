"""Training-loader throughput and start-up: GeoHATDataset + make_loader against diffusion_policy's
pattern, at several worker counts, in one run with the sides alternated.

Run: ``.venv/bin/python bench/bench_loader.py [--store PATH] [--episodes 60] [--length 100]
[--batch 64] [--batches 30] [--workers 0,1,2] [--rounds 3] [--startup-rounds 2]``.

Without --store a store of synthetic episodes is written first (EpisodeWriter, kept under --out
if given, else in a temporary directory).

Baseline = diffusion_policy's access pattern, reproduced faithfully (measured within 1.2x of the
real DP loader): the whole store loaded into RAM as numpy arrays (ReplayBuffer's numpy backend:
zarr -> numpy per array), window indices (buffer_start, buffer_end, sample_start, sample_end)
precomputed per sample as SequenceSampler's create_indices does (pad_after = H - 1, so every step t
starts a window), `sample_sequence` slicing per sample with `key_first_k` for observation keys
(only the first frame is copied into a NaN-filled horizon-long array) and edge padding,
`__getitem__` turning images channel-first float32 / 255 and casting the rest, dict of numpy ->
torch, torch's default collate, a plain DataLoader. As in diffusion_policy, it neither crops nor
normalizes (its policy does both on the GPU), so it returns full 128 px frames.

GeoHAT = GeoHATDataset (RAM cache) + make_loader: one get_batch per batch (vectorized gathers,
random 126 px crop, normalized state / action chunks, is_pad); with workers, each writes its
batches into a shared-memory batch slot the main process hands out without a copy
(geohat_data/loader.py). The matched row uses rgb_dtype="float32" (the baseline's image dtype);
the uint8 row is the default.

Also timed, for the record of the designs: "main waits u8" = the same loader with the main
process only waiting for the workers (main_builds=False; by default it builds the next batch
itself while it waits, when the workers leave it a CPU), "DataLoader u8" = the previous loader
(a torch DataLoader whose workers return get_batch's tensors through torch's shared-memory
hand-over),
"threads u8" = batches built on that many threads of the main process, and "floor" = empty
batches of GeoHAT u8's shapes through a torch DataLoader: what that hand-over alone costs.

Every figure is a median over rounds; ratios are taken within each round (the configurations
run one after the other, in reverse order every other round) and their median printed. CPU = CPU seconds of the main process and its worker
processes during the timed batches (/proc schedstat), so samples per CPU-second is how much
work each sample costs, whatever else the machine runs.
"""

from __future__ import annotations

import os

# Single-threaded figures, comparable across machines: set before numpy / torch are imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import gc  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import deque  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import DataLoader, Dataset  # noqa: E402

from geohat_data.dataset import (  # noqa: E402
    BatchView,
    GeoHATDataset,
    IndexBatchSampler,
    make_loader,
)
from geohat_data.embodiment import Embodiment  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402
from geohat_data.store.writer import EpisodeWriter  # noqa: E402
from geohat_data.synthetic import synthetic_episode  # noqa: E402

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}


def build_store(path: Path, episodes: int, length: int) -> None:
    emb = Embodiment.load("fetch_mshab")
    kw = {"embodiment": emb, "cameras": CAMERAS, "task": "bench", "source": "synthetic"}
    with EpisodeWriter(path, **kw) as w:
        for i in range(episodes):
            w.append(synthetic_episode(emb, length, seed=i))


# ------------------------------------------------------------------ diffusion_policy baseline
def create_indices(
    episode_ends: np.ndarray, sequence_length: int, pad_before: int = 0, pad_after: int = 0
) -> np.ndarray:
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
            indices.append(
                [buffer_start_idx, buffer_end_idx, start_offset, sequence_length - end_offset]
            )
    return np.array(indices, dtype=np.int64)


class DPSequenceSampler:
    def __init__(
        self,
        replay_buffer: dict[str, np.ndarray],
        episode_ends: np.ndarray,
        sequence_length: int,
        pad_after: int,
        key_first_k: dict[str, int],
    ) -> None:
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
                    sample = np.full(
                        (n_data,) + input_arr.shape[1:], fill_value=np.nan, dtype=input_arr.dtype
                    )
                sample[:k_data] = input_arr[buffer_start_idx : buffer_start_idx + k_data]
            data = sample
            if (sample_start_idx > 0) or (sample_end_idx < self.sequence_length):
                data = np.zeros(
                    (self.sequence_length,) + input_arr.shape[1:], dtype=input_arr.dtype
                )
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
        self.lowdim_keys = [
            f"{c}/{a}" for c in store.cameras for a in ("pointmap", "pointmap_valid")
        ]
        self.lowdim_keys.append("state")
        # ReplayBuffer.copy_from_path's numpy backend: arr[:] per array, every episode
        buffer = {k: store.read(k) for k in self.rgb_keys + self.lowdim_keys + ["action"]}
        self.sampler = DPSequenceSampler(
            buffer,
            store.episode_ends,
            horizon,
            pad_after=horizon - 1,
            key_first_k={k: 1 for k in self.rgb_keys + self.lowdim_keys},
        )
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
        return {
            "obs": {k: torch.from_numpy(v) for k, v in obs.items()},
            "action": torch.from_numpy(action),
        }


class TransportFloor(Dataset):
    """Batches of exactly GeoHAT's shapes and dtypes, allocated and returned with no gathering:
    what handing that many bytes from a torch DataLoader worker to the main process costs."""

    def __init__(self, like: dict[str, Any]) -> None:
        self.like = like

    def __len__(self) -> int:
        return 1 << 30

    def __getitem__(self, i: int) -> dict[str, Any]:
        return _empty_like(self.like)


def _empty_like(tree: dict[str, Any]) -> dict[str, Any]:
    return {
        k: _empty_like(v) if isinstance(v, dict) else torch.empty_like(v) for k, v in tree.items()
    }


def threaded_batches(ds: GeoHATDataset, batch: int, threads: int) -> Iterator[dict[str, Any]]:
    """The rejected design B: get_batch on `threads` threads of this process, in order."""
    sampler = IndexBatchSampler(len(ds), batch, shuffle=True, seed=ds.seed)
    pending: deque = deque()
    with ThreadPoolExecutor(threads) as pool:
        for epoch, idx in sampler:
            pending.append(pool.submit(ds.get_batch, idx, epoch))
            if len(pending) > 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def float_rgb_view(ds: GeoHATDataset) -> GeoHATDataset:
    """The same dataset (same arrays, no second copy in RAM) serving float32 RGB."""
    f = copy.copy(ds)
    f.config = ds.config.replace(rgb_dtype="float32")
    f.rgb_dtype = "float32"
    return f


# ------------------------------------------------------------------------------ timing
_TICKS = os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as fh:
                out += [int(c) for c in fh.read().split()]
    except OSError:
        pass
    return out


def _cpu_of(pid: int) -> float:
    """CPU seconds of every thread of process `pid` (schedstat: ns resolution)."""
    total = 0.0
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/schedstat") as fh:
                total += int(fh.read().split()[0]) / 1e9
    except OSError:
        pass
    return total


def cpu_now() -> dict[int, float]:
    """CPU seconds so far of this process and each of its child processes."""
    me = os.getpid()
    return {pid: _cpu_of(pid) for pid in [me, *_children(me)]}


def cpu_since(before: dict[int, float]) -> float:
    now = cpu_now()
    return sum(v - before.get(pid, 0.0) for pid, v in now.items())


def run_loader(
    make: Callable[[], Any], batches: int, warmup: int, step_s: float = 0.0
) -> dict[str, float]:
    """First-batch seconds, then (after `warmup` more untimed batches: the other workers'
    start) samples/s and samples per CPU-second over `batches` more; `step_s`: the consumer
    holds each batch that long, idle (a training step waiting on the GPU)."""
    t0 = time.perf_counter()
    loader = make()
    it = iter(loader)
    first = next(it)
    t_first = time.perf_counter() - t0
    del first
    for _ in range(warmup):
        next(it)
    c0 = cpu_now()
    t1 = time.perf_counter()
    n = 0
    for _ in range(batches):
        b = next(it)
        n += len(b["action"] if "action" in b else b["step"])
        if step_s:
            time.sleep(step_s)
        del b
    t2 = time.perf_counter()
    cpu = cpu_since(c0)
    if hasattr(it, "close"):
        it.close()
    del it, loader
    gc.collect()
    return {"first_s": t_first, "sps": n / (t2 - t1), "cpu_sps": n / max(cpu, 1e-9)}


def timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """(result, wall s, CPU s of this process, all its threads)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def med(xs: list[float]) -> float:
    return statistics.median(xs)


# ------------------------------------------------------------------------------ sections
def startup(store: Path, args: argparse.Namespace) -> GeoHATDataset:
    """Load into RAM (DP vs GeoHATDataset), then the mmap cache's first and second start,
    alternated over rounds; returns the last GeoHATDataset (RAM) for the loader section."""
    kw = {"split": "all", "horizon": args.horizon, "random_crop": True, "progress": False}
    rows: dict[str, list[tuple[float, float]]] = {k: [] for k in ("dp", "ram", "build", "reuse")}
    ratio = []
    geo = None
    for r in range(args.startup_rounds):
        # each load starts with nothing else loaded (a kept copy would add memory pressure),
        # and the side that goes first alternates
        geo = None
        gc.collect()
        order = ("dp", "ram") if r % 2 == 0 else ("ram", "dp")
        for side in order:
            if side == "dp":
                _, w, c = timed(lambda: DPImageDataset(store, args.horizon) and None)
            else:
                geo, w, c = timed(lambda: GeoHATDataset(store, **kw))
                if (r + 1, side) != (args.startup_rounds, order[-1]):
                    geo = None  # kept only when nothing is loaded after it
            gc.collect()
            rows[side].append((w, c))
        ratio.append(rows["dp"][-1][0] / rows["ram"][-1][0])
        with tempfile.TemporaryDirectory(prefix="bench_loader_cache_") as cache:
            mm = {**kw, "cache": "mmap", "cache_dir": cache}
            _, w_b, c_b = timed(lambda: GeoHATDataset(store, **mm) and None)  # noqa: B023
            _, w_r, c_r = timed(lambda: GeoHATDataset(store, **mm) and None)  # noqa: B023
        rows["build"].append((w_b, c_b))
        rows["reuse"].append((w_r, c_r))
    names = {
        "dp": "DP baseline: zarr -> numpy per array",
        "ram": "GeoHATDataset, cache ram",
        "build": "GeoHATDataset, cache mmap, first start",
        "reuse": "GeoHATDataset, cache mmap, second start",
    }
    print(f"\nStart-up, {args.startup_rounds} rounds alternated (median wall s / CPU s):")
    for k, name in names.items():
        w = med([r[0] for r in rows[k]])
        c = med([r[1] for r in rows[k]])
        print(f"  {name:42s} {w:7.2f} s  {c:7.2f} CPU s")
    print(
        f"  RAM load: DP / GeoHAT wall = {med(ratio):.2f}x (per round {[round(r, 2) for r in ratio]})"
    )
    if geo is None:  # the last round loaded GeoHAT first
        geo = GeoHATDataset(store, **kw)
    return geo


def loaders(store: Path, geo_u8: GeoHATDataset, args: argparse.Namespace) -> None:
    workers = [int(w) for w in args.workers.split(",")]
    base = DPImageDataset(store, args.horizon)
    geo_f32 = float_rgb_view(geo_u8)
    floor = TransportFloor(geo_u8.get_batch(np.arange(args.batch)))
    batches = min(args.batches, len(base) // args.batch - 1 - args.warmup)
    B = args.batch

    def dp(w: int) -> Callable[[], Any]:
        kw = {"persistent_workers": False} if w else {}
        return lambda: DataLoader(base, batch_size=B, shuffle=True, num_workers=w, **kw)

    def geo(ds: GeoHATDataset, w: int, main_builds: bool | None = None) -> Callable[[], Any]:
        return lambda: make_loader(ds, B, shuffle=True, num_workers=w, main_builds=main_builds)

    def torch_dl(w: int) -> Callable[[], Any]:
        sampler = IndexBatchSampler(len(geo_u8), B, shuffle=True, seed=geo_u8.seed)
        return lambda: DataLoader(
            BatchView(geo_u8), batch_size=None, sampler=sampler, num_workers=w
        )

    configs: list[tuple[str, int, Callable[[], Any]]] = []
    for w in workers:
        configs += [
            ("DP", w, dp(w)),
            ("GeoHAT f32", w, geo(geo_f32, w)),
            ("GeoHAT u8", w, geo(geo_u8, w)),
        ]
        if w:
            configs += [
                ("main waits u8", w, geo(geo_u8, w, main_builds=False)),
                ("DataLoader u8", w, torch_dl(w)),
                ("threads u8", w, lambda w=w: threaded_batches(geo_u8, B, w)),
                ("floor", w, lambda w=w: DataLoader(floor, batch_size=None, num_workers=w)),
            ]
    res: dict[tuple[str, int], list[dict[str, float]]] = {(n, w): [] for n, w, _ in configs}
    for r in range(args.rounds):
        # odd rounds run the configurations in reverse order: each pair of neighbours runs
        # A B, then B A, so a drift of the machine's load does not favour either
        for name, w, make in configs if r % 2 == 0 else configs[::-1]:
            out = run_loader(make, batches, args.warmup)
            if name == "floor":  # batches, not samples: scale to samples of GeoHAT's batch
                out = {**out, "sps": out["sps"] * B / len(floor.like["step"])}
            res[(name, w)].append(out)
        print(
            f"  round {r + 1}/{args.rounds} done, load average {os.getloadavg()[0]:.2f}", flush=True
        )

    def m(name: str, w: int, key: str) -> float:
        return med([x[key] for x in res[(name, w)]])

    def ratio(a: tuple[str, int], b: tuple[str, int], key: str = "sps") -> float:
        return med([x[key] / y[key] for x, y in zip(res[a], res[b], strict=True)])

    print(
        f"\nLoader, batch {B}, {batches} timed batches a run, {args.rounds} rounds alternated; "
        "samples/s (samples per CPU-second); ratios within a round, median:"
    )
    head = f"{'workers':>7} | {'DP':>13} | {'GeoHAT f32':>15} | {'vs DP':>11} | {'GeoHAT u8':>15} | {'vs DP':>11} | {'vs 0 workers':>12}"
    print(head)
    print("-" * len(head))
    for w in workers:
        cells = [f"{w:>7}"]
        cells.append(f"{m('DP', w, 'sps'):>6,.0f} ({m('DP', w, 'cpu_sps'):>5,.0f})")
        for name in ("GeoHAT f32", "GeoHAT u8"):
            cells.append(f"{m(name, w, 'sps'):>7,.0f} ({m(name, w, 'cpu_sps'):>6,.0f})")
            cells.append(
                f"{ratio((name, w), ('DP', w)):>4.1f}x ({ratio((name, w), ('DP', w), 'cpu_sps'):>4.1f}x)"
            )
        own = (
            f"{ratio(('GeoHAT f32', w), ('GeoHAT f32', 0)):.2f} / {ratio(('GeoHAT u8', w), ('GeoHAT u8', 0)):.2f}"
            if 0 in workers
            else "-"
        )
        cells.append(f"{own:>12}")
        print(" | ".join(cells))
    others = [w for w in workers if w]
    if others:
        print("\nOther designs, uint8 RGB (same rounds): samples/s (per CPU-s), ratio to GeoHAT u8")
        for name in ("main waits u8", "DataLoader u8", "threads u8", "floor"):
            parts = []
            for w in others:
                r = ratio((name, w), ("GeoHAT u8", w))
                parts.append(
                    f"{w} workers {m(name, w, 'sps'):>6,.0f} ({m(name, w, 'cpu_sps'):>6,.0f}) = {r:.2f}x"
                )
            print(f"  {name:14s} " + " | ".join(parts))
    print(
        "\nfirst batch (median s):",
        ", ".join(
            f"{n} {w}w {m(n, w, 'first_s'):.2f}"
            for n, w in [(n, w) for n in ("DP", "GeoHAT u8") for w in workers]
        ),
    )
    print(
        "\nvs DP = GeoHAT / DP at the same num_workers (target >= 3x with the same bytes, f32);"
        "\nvs 0 workers = GeoHAT at w workers / GeoHAT in-process, f32 / u8 (target >= 1)."
    )
    if args.step_ms > 0 and 0 in workers:
        with_step(geo_f32, geo_u8, workers, batches, args)


def with_step(
    geo_f32: GeoHATDataset,
    geo_u8: GeoHATDataset,
    workers: list[int],
    batches: int,
    args: argparse.Namespace,
) -> None:
    """GeoHAT's loaders under a consumer that spends --step-ms idle per batch (a GPU-bound
    training step): what the workers' overlap with the step is worth."""
    step = args.step_ms / 1000
    res: dict[tuple[str, int], list[float]] = {}
    for r in range(args.rounds):
        for w in workers if r % 2 == 0 else workers[::-1]:
            for name, ds in (("f32", geo_f32), ("u8", geo_u8)):
                make = lambda ds=ds, w=w: make_loader(ds, args.batch, shuffle=True, num_workers=w)  # noqa: E731
                out = run_loader(make, batches, args.warmup, step)
                res.setdefault((name, w), []).append(out["sps"])
    ideal = args.batch / step
    print(
        f"\nWith a {args.step_ms:g} ms idle step per batch (at most {ideal:,.0f} samples/s), "
        "samples/s and ratio to 0 workers (median over rounds):"
    )
    for w in workers:
        parts = []
        for name in ("f32", "u8"):
            r = med([a / b for a, b in zip(res[(name, w)], res[(name, 0)], strict=True)])
            parts.append(f"GeoHAT {name} {med(res[(name, w)]):>6,.0f} ({r:.2f}x)")
        print(f"  {w} workers: " + " | ".join(parts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="existing store (else a synthetic one is written)")
    ap.add_argument("--out", type=Path, help="where to write the synthetic store (kept)")
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=30, help="timed batches per run")
    ap.add_argument("--warmup", type=int, default=3, help="untimed batches after the first")
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--workers", default="0,1,2", help="comma-separated num_workers values")
    ap.add_argument("--rounds", type=int, default=3, help="alternated rounds of loader runs")
    ap.add_argument("--startup-rounds", type=int, default=2, help="alternated start-up rounds")
    ap.add_argument(
        "--step-ms", type=float, default=10.0, help="idle ms per batch of the step section (0: off)"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)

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
            print(
                f"wrote {args.episodes} x {args.length} steps to {store} "
                f"in {time.perf_counter() - t:.1f} s"
            )
    info = open_store(store)
    print(
        f"store: {store} ({info.num_episodes} episodes, {info.num_steps} steps, "
        f"cameras {info.cameras}); batch {args.batch}, H = {args.horizon}, torch threads 1, "
        f"{len(os.sched_getaffinity(0))} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    geo = startup(store, args)
    loaders(store, geo, args)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
