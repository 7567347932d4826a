"""Store arrays held for training: the rows of the chosen episodes read into RAM, or whole
stores written once into .npy files under a cache folder and memory-mapped (every DataLoader
worker and every later run shares the same pages).

Both read in chunk-aligned blocks of about 64 MB, so no chunk is decoded twice and the temporary
copy stays small; RGB is kept channel-first, so a batch of crops is already (B, 3, C, C).
"""

from __future__ import annotations

import hashlib
import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.store.reader import DatasetStore

CACHE_DIR_ENV = "GEOHAT_CACHE_DIR"
# Rows per zarr read when loading: a multiple of the 16-step chunks, large enough for zarr's
# concurrent chunk decoding, small enough that the temporary copy stays around 64 MB.
READ_BLOCK_BYTES = 64 << 20
# (store index, first row, end row) of a contiguous range of store rows.
Run = tuple[int, int, int]


def default_cache_dir() -> Path:
    """$GEOHAT_CACHE_DIR, else ~/.cache/geohat_data."""
    env = os.environ.get(CACHE_DIR_ENV)
    return Path(env) if env else Path.home() / ".cache" / "geohat_data"


def held_layout(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The shape an array is held in: RGB (N, H, W, 3) channel-first as (N, 3, H, W)."""
    if key.endswith("/rgb"):
        return (shape[0], shape[3], shape[1], shape[2])
    return shape


def _block_steps(bytes_per_step: int, chunk_steps: int) -> int:
    steps = max(1, READ_BLOCK_BYTES // max(1, bytes_per_step))
    return max(chunk_steps, steps // chunk_steps * chunk_steps)


def read_rows(
    store: DatasetStore, key: str, a: int, b: int, out: np.ndarray, bar: Any = None
) -> None:
    """Store rows [a, b) of data/<key> into `out` (len b - a, held layout), in chunk-aligned
    blocks; `bar` (a tqdm) advances by the bytes read."""
    arr = store.arrays[key]
    step_bytes = int(np.prod(arr.shape[1:])) * arr.dtype.itemsize
    block = _block_steps(step_bytes, int(arr.chunks[0]))
    pos = a
    while pos < b:
        # align block ends to chunk boundaries so no chunk is decoded twice
        stop = min(b, (pos // block + 1) * block)
        rows = store.read(key, pos, stop)
        dst = out[pos - a : stop - a]
        if key.endswith("/rgb"):
            dst[...] = rows.transpose(0, 3, 1, 2)
        else:
            dst[...] = rows
        if bar is not None:
            bar.update((stop - pos) * step_bytes)
        pos = stop


def read_runs(
    stores: Sequence[DatasetStore], runs: Sequence[Run], key: str, bar: Any
) -> np.ndarray:
    """The rows of `runs` (in order) of data/<key> as one array in RAM."""
    proto = stores[0].arrays[key]
    num_rows = sum(b - a for _, a, b in runs)
    out = np.empty(held_layout(key, (num_rows, *proto.shape[1:])), dtype=proto.dtype)
    pos = 0
    for s, a, b in runs:
        read_rows(stores[s], key, a, b, out[pos : pos + b - a], bar)
        pos += b - a
    return out


def cache_path(cache_dir: Path, store: DatasetStore, key: str) -> Path:
    """The .npy file of data/<key> of `store`: named after the store's path and its committed
    length, so a store that grows gets a new file."""
    ident = f"{store.path.resolve()}|steps={store.num_steps}|episodes={store.num_episodes}"
    digest = hashlib.sha1(ident.encode()).hexdigest()[:16]
    return cache_dir / f"{store.path.name}-{digest}" / (key.replace("/", "__") + ".npy")


def ensure_cached(cache_dir: Path, store: DatasetStore, key: str, bar: Any = None) -> str:
    """The cache file of data/<key>, written first when missing."""
    path = cache_path(cache_dir, store, key)
    if path.is_file():
        return str(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = store.arrays[key]
    n = store.num_steps
    shape = held_layout(key, (n, *arr.shape[1:]))
    # Written under a private name and renamed into place: readers never see a partial file,
    # and concurrent builders just overwrite each other with identical content.
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=arr.dtype, shape=shape)
    try:
        read_rows(store, key, 0, n, mm, bar)
        mm.flush()
        del mm
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return str(path)


def map_cached(files: dict[str, list[str]]) -> dict[str, Any]:
    """The cache files mapped copy-on-write (writable for torch.from_numpy, yet nothing writes,
    so every page stays shared): one array per key, or for image arrays of several stores the
    list of per-store arrays (one combined file would copy each store per combination)."""
    arrays: dict[str, Any] = {}
    for key, paths in files.items():
        maps = [np.load(f, mmap_mode="c") for f in paths]
        if len(maps) == 1:
            arrays[key] = maps[0]
        elif key in ("state", "action"):
            arrays[key] = np.concatenate(maps)
        else:
            arrays[key] = maps
    return arrays


def load_arrays(
    stores: Sequence[DatasetStore],
    runs: Sequence[Run],
    keys: Sequence[str],
    *,
    mode: str,
    cache_dir: Path,
    progress: bool | None,
) -> tuple[dict[str, Any], dict[str, list[str]]]:
    """(arrays by key, cache files by key) of `runs`: read into RAM (mode "ram"; no files), or
    cached whole-store files mapped (mode "mmap"; runs are whole stores)."""
    from tqdm.auto import tqdm

    first = stores[0]
    total = sum(
        (b - a) * int(np.prod(first.arrays[k].shape[1:])) * first.arrays[k].dtype.itemsize
        for k in keys
        for _, a, b in runs
    )
    bar = tqdm(
        total=total,
        unit="B",
        unit_scale=True,
        desc="GeoHATDataset: loading",
        disable=progress is False,
        delay=0 if progress else 2.0,
        leave=False,
    )
    try:
        if mode == "mmap":
            files = {
                k: [ensure_cached(cache_dir, stores[s], k, bar) for s, _, _ in runs] for k in keys
            }
            return map_cached(files), files
        return {k: read_runs(stores, runs, k, bar) for k in keys}, {}
    finally:
        bar.close()
