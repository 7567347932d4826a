"""Store arrays held for training: the rows of the chosen episodes read into RAM, or whole
stores written once into .npy files under a cache folder and memory-mapped (every DataLoader
worker and every later run shares the same pages).

PointMaps of a fixed-scale (int16) layout are held as their integer codes, half the bytes of
float32, and turned into values per batch (`code_scales`; values = codes / scale, the same
float32 division the decoder makes, so a batch is bit-identical either way).

Both decode the stores' chunks on a thread pool straight into the final arrays
(`chunks.ChunkDecoder`: file reads, blosc and numpy release the GIL), RGB already channel-first
(as it is stored), so a batch of crops is (B, 3, C, C); arrays whose codecs the decoder does not
know are read through zarr in chunk-aligned blocks of about 64 MB instead. Either way a damaged
chunk (a crc32c mismatch, or bytes that do not decode) raises `integrity.CorruptChunkError`
naming the store, the array, the chunk and the episodes it holds.
"""

from __future__ import annotations

import contextlib
import hashlib
import mmap
import os
import shutil
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.store.chunks import ChunkDecoder
from geohat_data.store.integrity import CorruptChunkError, StoreError, episodes_of_rows
from geohat_data.store.reader import DatasetStore

CACHE_DIR_ENV = "GEOHAT_CACHE_DIR"
# Rows per zarr read on the fallback path: a multiple of the chunks, large enough for zarr's
# concurrent chunk decoding, small enough that the temporary copy stays around 64 MB.
READ_BLOCK_BYTES = 64 << 20
# Arrays of at least this size are allocated in transparent huge pages (empty_huge).
HUGE_MIN_BYTES = 8 << 20
# Decoding threads: one per usable CPU, at most this many.
MAX_LOAD_THREADS = 16
# (store index, first row, end row) of a contiguous range of store rows.
Run = tuple[int, int, int]
# One load job: rows [a, b) of data/<key> of a store into `out` (held layout).
Job = tuple[DatasetStore, str, int, int, np.ndarray]


def default_cache_dir() -> Path:
    """$GEOHAT_CACHE_DIR, else ~/.cache/geohat_data."""
    env = os.environ.get(CACHE_DIR_ENV)
    return Path(env) if env else Path.home() / ".cache" / "geohat_data"


def held_layout(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The shape an array is held in: RGB (N, H, W, 3) channel-first as (N, 3, H, W)."""
    if key.endswith("/rgb"):
        return (shape[0], shape[3], shape[1], shape[2])
    return shape


def held_order(key: str) -> tuple[int, ...] | None:
    """The held array's axes as axes of the stored (logical) one; None: the same order."""
    return (0, 3, 1, 2) if key.endswith("/rgb") else None


def code_scales(stores: Sequence[DatasetStore], keys: Sequence[str]) -> dict[str, np.float32]:
    """{key: scale} of the PointMap arrays held as integer codes: those whose decoder ends in
    an exact fixed-scale step with the same scale in every store."""
    out: dict[str, np.float32] = {}
    for key in keys:
        if not key.endswith("/pointmap"):
            continue
        scales = set()
        for store in stores:
            dec = ChunkDecoder.for_array(store.arrays[key])
            scales.add(None if dec is None else dec.code_scale)
        if len(scales) == 1 and None not in scales:
            out[key] = scales.pop()
    return out


def held_dtype(store: DatasetStore, key: str, codes: bool) -> np.dtype:
    """The dtype an array is held in: its own, or its codes' (`codes`, see `code_scales`)."""
    arr = store.arrays[key]
    if codes:
        dec = ChunkDecoder.for_array(arr)
        assert dec is not None and dec.code_scale is not None, key
        return dec.code_dtype
    return np.dtype(arr.dtype)


def load_threads() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        n = os.cpu_count() or 1
    return max(1, min(MAX_LOAD_THREADS, n))


def _block_steps(bytes_per_step: int, chunk_steps: int) -> int:
    steps = max(1, READ_BLOCK_BYTES // max(1, bytes_per_step))
    return max(chunk_steps, steps // chunk_steps * chunk_steps)


def _step_bytes(store: DatasetStore, key: str, itemsize: int | None = None) -> int:
    arr = store.arrays[key]
    return int(np.prod(arr.shape[1:])) * (arr.dtype.itemsize if itemsize is None else itemsize)


def _zarr_read(store: DatasetStore, key: str, a: int, b: int, out: np.ndarray) -> None:
    """The fallback: rows [a, b) through zarr, in chunk-aligned blocks."""
    arr = store.arrays[key]
    block = _block_steps(_step_bytes(store, key), int(arr.chunks[0]))
    order = held_order(key)
    pos = a
    while pos < b:
        # align block ends to chunk boundaries so no chunk is decoded twice
        stop = min(b, (pos // block + 1) * block)
        rows = store.read(key, pos, stop)
        out[pos - a : stop - a] = rows.transpose(order) if order else rows
        pos = stop


def _naming_episodes(store: DatasetStore, fn: Callable[[], None]) -> Callable[[], None]:
    """`fn`, whose CorruptChunkError also names the store and the episodes the chunk holds."""

    def run() -> None:
        try:
            fn()
        except CorruptChunkError as exc:
            bad = exc.bad
            if not bad.episodes:
                bad.episodes = episodes_of_rows(store.episode_ends, bad.rows)
            raise CorruptChunkError(store.path, bad) from exc

    return run


def _tasks(job: Job) -> list[tuple[Callable[[], None], int]]:
    """(decode call, bytes) per chunk of a job (one zarr read where there is no decoder). An
    integer `out` for a fixed-scale array receives its codes (`code_scales`)."""
    store, key, a, b, out = job
    step = _step_bytes(store, key, out.dtype.itemsize)
    dec = ChunkDecoder.for_array(store.arrays[key])
    codes = (
        dec is not None
        and dec.code_scale is not None
        and out.dtype == dec.code_dtype != np.dtype(store.arrays[key].dtype)
    )
    if dec is None:
        read = _naming_episodes(store, lambda: _zarr_read(store, key, a, b, out))
        return [(read, (b - a) * step)]
    c, order = dec.chunk_steps, held_order(key)
    tasks = []
    lo = a
    while lo < b:
        hi = min(b, (lo // c + 1) * c)
        dst = out[lo - a : hi - a]
        fn = _naming_episodes(
            store, lambda lo=lo, hi=hi, dst=dst: dec.decode_into(lo, hi, dst, order, codes)
        )
        tasks.append((fn, (hi - lo) * step))
        lo = hi
    return tasks


def load_rows(jobs: Sequence[Job], bar: Any = None, threads: int | None = None) -> None:
    """Run load jobs, their chunks decoded on `threads` threads (default `load_threads()`);
    `bar` (a tqdm) advances by the bytes decoded."""
    tasks = [t for job in jobs for t in _tasks(job)]
    n = load_threads() if threads is None else max(1, int(threads))
    if n == 1 or len(tasks) <= 1:
        for fn, nbytes in tasks:
            fn()
            if bar is not None:
                bar.update(nbytes)
        return
    with ThreadPoolExecutor(n, thread_name_prefix="geohat-load") as pool:
        # in order, so the first failure is raised; the rest are cancelled or finish
        futures = [(pool.submit(fn), nbytes) for fn, nbytes in tasks]
        try:
            for fut, nbytes in futures:
                fut.result()
                if bar is not None:
                    bar.update(nbytes)
        except BaseException:
            for fut, _ in futures:
                fut.cancel()
            raise


def read_rows(
    store: DatasetStore, key: str, a: int, b: int, out: np.ndarray, bar: Any = None
) -> None:
    """Store rows [a, b) of data/<key> into `out` (len b - a, held layout); `bar` (a tqdm)
    advances by the bytes read."""
    load_rows([(store, key, a, b, out)], bar)


def empty_huge(shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """np.empty, in transparent huge pages where the system has them: filling a multi-GB
    array faults its memory in 2 MB pages instead of 4 KB ones (several times less CPU)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if nbytes < HUGE_MIN_BYTES or advice is None:
        return np.empty(shape, dtype)
    m = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    with contextlib.suppress(OSError):
        m.madvise(advice)
    return np.frombuffer(m, dtype=dtype).reshape(shape)


def _alloc_runs(
    stores: Sequence[DatasetStore], runs: Sequence[Run], key: str, codes: bool = False
) -> np.ndarray:
    proto = stores[0].arrays[key]
    num_rows = sum(b - a for _, a, b in runs)
    shape = held_layout(key, (num_rows, *proto.shape[1:]))
    return empty_huge(shape, held_dtype(stores[0], key, codes))


def _run_jobs(
    stores: Sequence[DatasetStore], runs: Sequence[Run], key: str, out: np.ndarray
) -> list[Job]:
    jobs, pos = [], 0
    for s, a, b in runs:
        jobs.append((stores[s], key, a, b, out[pos : pos + b - a]))
        pos += b - a
    return jobs


def read_runs(
    stores: Sequence[DatasetStore], runs: Sequence[Run], key: str, bar: Any
) -> np.ndarray:
    """The rows of `runs` (in order) of data/<key> as one array in RAM."""
    out = _alloc_runs(stores, runs, key)
    load_rows(_run_jobs(stores, runs, key, out), bar)
    return out


def _file_stamps(folder: Path) -> list[str]:
    """(relative name, inode, size, mtime ns) of every file under `folder`, sorted."""
    out = []
    for f in sorted(folder.rglob("*")):
        with contextlib.suppress(OSError):
            st = f.stat()
            if f.is_file():
                out.append(f"{f.relative_to(folder)}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}")
    return out


def store_fingerprint(store: DatasetStore) -> str:
    """The commit state of `store`: its path, its episode ends, and the files (inode, size,
    modification time) of `meta/episode_ends` and of the root metadata. Every commit rewrites
    the episode_ends chunk, and a store deleted and written again, or replaced by a rebuilt one,
    has new files there, so a cache keyed on this is never served for other content."""
    ends = np.ascontiguousarray(store.episode_ends, dtype=np.int64)
    h = hashlib.sha1()
    h.update(str(store.path.resolve()).encode())
    h.update(ends.tobytes())
    for stamp in _file_stamps(store.path / "meta" / "episode_ends"):
        h.update(stamp.encode())
    with contextlib.suppress(OSError):
        st = (store.path / "zarr.json").stat()
        h.update(f"{st.st_ino}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def cache_path(cache_dir: Path, store: DatasetStore, key: str, codes: bool = False) -> Path:
    """The .npy file of data/<key> of `store` (of its codes: .codes.npy): in a folder named
    after the store and its commit state (`store_fingerprint`), so a store that grows or is
    rewritten gets new files."""
    digest = store_fingerprint(store)
    name = key.replace("/", "__") + (".codes" if codes else "") + ".npy"
    return cache_dir / f"{store.path.name}-{digest}" / name


class CacheSpaceError(StoreError):
    """The disk cache would not fit in the free space of its folder."""


def ensure_cached(
    cache_dir: Path, store: DatasetStore, key: str, bar: Any = None, codes: bool = False
) -> str:
    """The cache file of data/<key> (of its codes with `codes`), written first when missing
    (CacheSpaceError, before writing anything, when it would not fit: a memory-mapped write to
    a full disk kills the process with SIGBUS instead of raising)."""
    path = cache_path(cache_dir, store, key, codes)
    if path.is_file():
        return str(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = store.arrays[key]
    n = store.num_steps
    shape = held_layout(key, (n, *arr.shape[1:]))
    dtype = held_dtype(store, key, codes)
    need = int(np.prod(shape)) * dtype.itemsize
    free = shutil.disk_usage(path.parent).free
    if need > free:
        raise CacheSpaceError(
            f"{path.parent}: the disk cache of {store.path} '{key}' needs {need / 1e9:.2f} GB "
            f"and {free / 1e9:.2f} GB are free; free space there, choose another cache folder "
            "(cache_dir, $GEOHAT_CACHE_DIR) or cache in RAM (--cache ram)"
        )
    # Written under a private name and renamed into place: readers never see a partial file,
    # and concurrent builders just overwrite each other with identical content.
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)
    try:
        load_rows([(store, key, 0, n, mm)], bar)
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
) -> tuple[dict[str, Any], dict[str, list[str]], dict[str, np.float32]]:
    """(arrays by key, cache files by key, `code_scales`) of `runs`: read into RAM (mode
    "ram"; no files), or cached whole-store files mapped (mode "mmap"; runs are whole
    stores). The arrays of the keys in the scales hold integer codes (values = codes / scale)."""
    from tqdm.auto import tqdm

    first = stores[0]
    scales = code_scales(stores, keys)
    total = sum(
        (b - a) * _step_bytes(first, k, held_dtype(first, k, k in scales).itemsize)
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
                k: [ensure_cached(cache_dir, stores[s], k, bar, k in scales) for s, _, _ in runs]
                for k in keys
            }
            return map_cached(files), files, scales
        arrays = {k: _alloc_runs(stores, runs, k, k in scales) for k in keys}
        # every array's chunks on one pool, so the threads stay busy across arrays
        load_rows([job for k in keys for job in _run_jobs(stores, runs, k, arrays[k])], bar)
        return arrays, {}, scales
    finally:
        bar.close()
