"""Chunks of a zarr array encoded in the calling thread with the array's own codec objects and
stored through its store: how the EpisodeWriter writes an episode's rows.

zarr-python runs every codec of every chunk through `asyncio.to_thread` and a concurrent map;
for the writer's few-MB chunks that machinery costs about as much CPU as the encoding itself
(bench/bench_bags.py: PointMap chunks 0.11 s vs 0.065 s of CPU per camera-episode), and each
store write another hop to its event-loop thread (~3x the time of the write itself). The bytes
are the ones zarr writes (the same codec objects are called the same way, tested by comparing
stores file by file), and each chunk is one atomic write, as LocalStore makes it. A chunk shared
with the previous episode is completed from the rows kept in memory, so nothing is decoded
again; any codec chain not listed here goes through zarr.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path
from typing import Any

import google_crc32c
import numpy as np
import zarr
from zarr.abc.codec import ArrayArrayCodec, BytesBytesCodec
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, TransposeCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import LocalStore


class ChunkEncoder:
    """Encodes and stores one array's chunks along axis 0 (the step axis)."""

    def __init__(self, array: zarr.Array, codecs: list[tuple[str, Any]]) -> None:
        self.array = array
        self.codecs = codecs
        self.chunk_steps = int(array.chunks[0])
        self._prototype = default_buffer_prototype()
        # The rows of the last, partial chunk this encoder stored, and where that chunk starts.
        self._tail: np.ndarray | None = None
        self._tail_start: int | None = None

    @classmethod
    def for_array(cls, array: zarr.Array) -> ChunkEncoder | None:
        """An encoder, or None where zarr must do the writing (sharding, chunks that split
        a step, codecs other than transpose / numcodecs filters / bytes / Blosc / numcodecs
        compressors / crc32c, or a zarr whose codec objects no longer expose their numcodecs codec)."""
        meta = array.metadata
        if getattr(meta, "zarr_format", None) != 3 or array.shards is not None:
            return None
        if tuple(array.chunks[1:]) != tuple(array.shape[1:]):
            return None
        codecs: list[tuple[str, Any]] = []
        for codec in meta.codecs:
            numcodec = getattr(codec, "_codec", None)
            if isinstance(codec, TransposeCodec):
                codecs.append(("transpose", tuple(codec.order)))
            elif isinstance(codec, ArrayArrayCodec) and numcodec is not None:
                codecs.append(("filter", numcodec))
            elif isinstance(codec, BytesCodec):
                codecs.append(("bytes", codec.endian.value if codec.endian else None))
            elif isinstance(codec, Crc32cCodec):
                codecs.append(("crc32c", None))
            elif isinstance(codec, BloscCodec) and hasattr(codec, "_blosc_codec"):
                codecs.append(("compress", codec._blosc_codec))
            elif isinstance(codec, BytesBytesCodec) and numcodec is not None:
                codecs.append(("compress", numcodec))
            else:
                return None
        return cls(array, codecs)

    def encode(self, rows: np.ndarray) -> bytes:
        """One chunk's stored bytes from its (chunk_steps, *step_shape) rows: the calls zarr's
        codec pipeline makes, in its order."""
        x: Any = np.asarray(rows, dtype=self.array.dtype)
        for kind, codec in self.codecs:
            if kind == "transpose":
                x = x.transpose(codec)
            elif kind == "filter":
                x = np.asarray(codec.encode(x)).reshape(x.shape)
            elif kind == "bytes":
                if codec is not None and x.dtype.itemsize > 1:
                    want = x.dtype.newbyteorder("<" if codec == "little" else ">")
                    if x.dtype != want:
                        x = x.astype(want)
                x = np.ravel(x).view(np.uint8)
            elif kind == "crc32c":  # the zarr v3 crc32c codec: the CRC-32C, little-endian, appended
                crc = google_crc32c.value(memoryview(np.ascontiguousarray(x)).cast("B"))
                x = np.concatenate(
                    [np.ravel(x).view(np.uint8), np.frombuffer(crc.to_bytes(4, "little"), np.uint8)]
                )
            else:
                out = codec.encode(x)
                x = out if isinstance(out, np.ndarray) else np.frombuffer(out, np.uint8)
        return x.tobytes()

    def write_rows(self, start: int, rows: np.ndarray) -> None:
        """array[start:start + len(rows)] = rows, every touched chunk encoded here.

        The array's shape must already end at start + len(rows). A chunk the rows only begin
        needs the rows before `start` in it: the tail this encoder wrote last (kept in memory),
        else read back through zarr (the first append after opening a store). The last,
        partial chunk is padded with the fill value, as zarr stores an edge chunk.
        """
        c = self.chunk_steps
        base = (start // c) * c
        if base < start:
            rows = np.concatenate([self._rows_before(base, start), rows])
        n_chunks = -(-rows.shape[0] // c)
        self._tail_start, self._tail = None, None  # a failure below leaves nothing trusted
        self._store_chunks(base // c, rows, n_chunks)
        kept = rows.shape[0] - (n_chunks - 1) * c
        if kept < c:
            self._tail_start = base + (n_chunks - 1) * c
            self._tail = np.array(rows[-kept:])

    def forget(self) -> None:
        """Drop the remembered tail (after a failed append its chunk may hold other rows)."""
        self._tail_start, self._tail = None, None

    def _rows_before(self, base: int, start: int) -> np.ndarray:
        if self._tail is not None and self._tail_start == base and len(self._tail) == start - base:
            return self._tail
        return np.asarray(self.array[base:start])

    def _store_chunks(self, first_chunk: int, rows: np.ndarray, n_chunks: int) -> None:
        c = self.chunk_steps
        n_axes = len(self.array.shape)
        prefix = self.array.path
        fill = self.array.metadata.fill_value
        writes: dict[str, bytes | None] = {}
        for k in range(n_chunks):
            key = self.array.metadata.encode_chunk_key((first_chunk + k,) + (0,) * (n_axes - 1))
            key = f"{prefix}/{key}" if prefix else key
            chunk = rows[k * c : (k + 1) * c]
            if chunk.shape[0] < c:
                padded = np.full((c, *chunk.shape[1:]), fill, dtype=self.array.dtype)
                padded[: chunk.shape[0]] = chunk
                chunk = padded
            # zarr (write_empty_chunks false, its default) stores no chunk that is all fill value
            # and removes one that was there.
            if (not chunk.any()) if not fill else bool(np.all(chunk == fill)):
                writes[key] = None
            else:
                writes[key] = self.encode(chunk)
        store = self.array.store
        root = getattr(store, "root", None)
        if isinstance(store, LocalStore) and isinstance(root, Path):
            for key, data in writes.items():
                _put_file(root / key, data)
        else:
            sync(_store_all(store, self._prototype, writes))


def _put_file(path: Path, data: bytes | None) -> None:
    """LocalStore's write, in this thread: a temporary `.partial` file renamed over the chunk
    (atomic; the writer's recovery removes stray `.partial` files), or the chunk removed."""
    if data is None:
        path.unlink(missing_ok=True)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{uuid.uuid4().hex}.partial")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


async def _store_all(store: Any, prototype: Any, writes: dict[str, bytes | None]) -> None:
    for key, data in writes.items():
        if data is None:
            await store.delete(key)
        else:
            await store.set(key, prototype.buffer.from_bytes(data))


def write_rows(array: zarr.Array, encoder: ChunkEncoder | None, start: int, rows: np.ndarray):
    """array[start:start + len(rows)] = rows: through `encoder` if the array has one, else
    through zarr."""
    if encoder is None:
        array[start : start + rows.shape[0]] = rows
    else:
        encoder.write_rows(start, rows)
