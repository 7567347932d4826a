"""Whole chunks of a zarr array encoded in the calling thread with the array's own codec objects
and stored through its store: the EpisodeWriter's path for the chunk-aligned rows of an episode.

zarr-python runs every codec of every chunk through `asyncio.to_thread` and a concurrent map;
for the writer's few-MB chunks that machinery costs about as much CPU as the encoding itself
(bench/bench_bags.py: PointMap chunks 0.11 s vs 0.065 s of CPU per camera-episode). The bytes
are the ones zarr writes (the same codec objects are called the same way, tested by comparing
stores file by file), and each chunk is one atomic store write, as with zarr. Partial chunks
(episode boundaries) and any codec chain not listed here go through zarr.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import zarr
from zarr.abc.codec import ArrayArrayCodec, BytesBytesCodec
from zarr.codecs import BloscCodec, BytesCodec, TransposeCodec
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync


class ChunkEncoder:
    """Encoder of one array's whole chunks along axis 0 (the step axis)."""

    def __init__(self, array: zarr.Array, codecs: list[tuple[str, Any]]) -> None:
        self.array = array
        self.codecs = codecs
        self.chunk_steps = int(array.chunks[0])
        self._prototype = default_buffer_prototype()

    @classmethod
    def for_array(cls, array: zarr.Array) -> ChunkEncoder | None:
        """An encoder, or None where zarr must do the writing (sharding, chunks that split
        a step, codecs other than transpose / numcodecs filters / bytes / Blosc / numcodecs
        compressors)."""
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
            elif isinstance(codec, BloscCodec):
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
            else:
                out = codec.encode(x)
                x = out if isinstance(out, np.ndarray) else np.frombuffer(out, np.uint8)
        return x.tobytes()

    def write(self, first_chunk: int, rows: np.ndarray) -> None:
        """Store the whole chunks first_chunk, first_chunk + 1, ... holding `rows` (a whole
        number of chunks), each one atomic write. The array's shape must already cover them."""
        c = self.chunk_steps
        if rows.shape[0] % c:
            raise ValueError(f"{rows.shape[0]} rows are not a whole number of {c}-step chunks")
        n_axes = len(self.array.shape)
        prefix = self.array.path
        fill = self.array.metadata.fill_value
        writes: dict[str, Any] = {}
        for k in range(rows.shape[0] // c):
            key = self.array.metadata.encode_chunk_key((first_chunk + k,) + (0,) * (n_axes - 1))
            key = f"{prefix}/{key}" if prefix else key
            chunk = rows[k * c : (k + 1) * c]
            # zarr (write_empty_chunks false, its default) stores no chunk that is all fill value
            # and removes one that was there.
            if (not chunk.any()) if not fill else bool(np.all(chunk == fill)):
                writes[key] = None
            else:
                writes[key] = self._prototype.buffer.from_bytes(self.encode(chunk))
        sync(_store_all(self.array.store, writes))


async def _store_all(store: Any, writes: dict[str, Any]) -> None:
    for key, buf in writes.items():
        if buf is None:
            await store.delete(key)
        else:
            await store.set(key, buf)


def write_rows(array: zarr.Array, encoder: ChunkEncoder | None, start: int, rows: np.ndarray):
    """array[start:start + len(rows)] = rows, whole chunks through `encoder` (if any), the
    partial chunks at either end through zarr."""
    stop = start + rows.shape[0]
    if encoder is None:
        array[start:stop] = rows
        return
    c = encoder.chunk_steps
    first_full = -(-start // c) * c
    last_full = (stop // c) * c
    if last_full <= first_full:
        array[start:stop] = rows
        return
    if start < first_full:
        array[start:first_full] = rows[: first_full - start]
    encoder.write(first_full // c, rows[first_full - start : last_full - start])
    if last_full < stop:
        array[last_full:stop] = rows[last_full - start :]
