"""Chunks of a zarr array encoded in the calling thread with the array's own codec objects and
stored through its store: how the EpisodeWriter writes an episode's rows; and decoded the same
way straight into a caller's array: how the training cache loads a store (`ChunkDecoder`).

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
import threading
import uuid
from pathlib import Path
from typing import Any

import google_crc32c
import numpy as np
import zarr
from zarr.abc.codec import ArrayArrayCodec, BytesBytesCodec
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, TransposeCodec
from zarr.codecs.numcodecs import Delta, FixedScaleOffset
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import LocalStore

from geohat_data.store.integrity import (
    CHECKSUM_MISMATCH,
    BadChunk,
    CorruptChunkError,
    chunk_file,
    failure_reason,
)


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


# ------------------------------------------------------------------------------ decoding
_scratch = threading.local()


def _scratch_array(stage: int, dtype: np.dtype, n: int) -> np.ndarray:
    """A per-thread buffer of `n` items of `dtype` for decoding stage `stage` (reused)."""
    bufs = _scratch.__dict__.setdefault("bufs", {})
    key = (stage, dtype.str)
    buf = bufs.get(key)
    if buf is None or buf.size < n:
        buf = bufs[key] = np.empty(n, dtype=dtype)
    return buf[:n]


def _fast_fixed_scale(codec: Any) -> np.float32 | None:
    """The float32 scale of a FixedScaleOffset that decodes exactly in float32, else None.

    numcodecs decodes `(enc / scale + offset).astype(dtype)` in float64. With offset 0, a
    positive scale exact in float32, integers of at most 16 bits (exact in float32) and a
    float32 result, one float32 division gives the same bits: the float64 quotient rounded to
    float32 equals the float32 quotient (double rounding is innocuous for division when
    53 >= 2 * 24 + 2), and adding 0 changes nothing (no -0 arises with a positive scale).
    """
    try:
        scale, offset = float(codec.scale), float(codec.offset)
        dtype, astype = np.dtype(codec.dtype), np.dtype(codec.astype)
    except (AttributeError, TypeError, ValueError):
        return None
    if (
        offset == 0
        and scale > 0
        and float(np.float32(scale)) == scale
        and dtype == np.dtype(np.float32)
        and astype.kind in "iu"
        and astype.itemsize <= 2
    ):
        return np.float32(scale)
    return None


class ChunkDecoder:
    """Decodes one array's chunks (axis 0 = steps) into a caller's array, in the calling thread:
    the calls zarr's codec pipeline makes with the same codec objects, in reverse order, without
    its per-chunk event-loop hops, writing the last stage straight into the destination where
    the layout allows. Decoding chunks on a thread pool runs them in parallel (file reads,
    blosc and numpy release the GIL). Missing chunks read as the fill value, as in zarr.

    A chain ending in zarr's crc32c codec is checked as zarr checks it (the CRC-32C of the rest
    of the chunk, little-endian in its last 4 bytes); a mismatch, or a chunk that does not
    decode, raises `integrity.CorruptChunkError` naming the array, the chunk and its file.
    """

    def __init__(
        self,
        array: zarr.Array,
        order: tuple[int, ...] | None,
        filters: list[tuple[str, Any, Any]],
        stage_dtype: np.dtype,
        compressors: list[Any],
        root: Path,
        checksum: bool = False,
    ) -> None:
        self.array = array
        self.chunk_steps = int(array.chunks[0])
        self.dtype = np.dtype(array.dtype)
        self.order = order  # transpose codec order (stored axes = logical axes permuted)
        self.filters = filters  # encode order: (kind, numcodecs codec, fast parameter)
        self.stage_dtype = stage_dtype  # dtype the bytes codec sees
        self.compressors = compressors  # encode order
        self.checksum = checksum  # the chain ends in crc32c
        self.chunk_shape = tuple(int(c) for c in array.chunks)
        self.stored_shape = tuple(self.chunk_shape[i] for i in order) if order else self.chunk_shape
        self.items = int(np.prod(self.chunk_shape))
        self.fill = array.metadata.fill_value
        prefix = array.path
        self._key = (lambda k: f"{prefix}/{k}") if prefix else (lambda k: k)
        self._root = root
        self._n_axes = len(array.shape)

    @classmethod
    def for_array(cls, array: zarr.Array) -> ChunkDecoder | None:
        """A decoder, or None where zarr must read: sharding, chunks that split a step, a store
        other than a LocalStore, codecs other than transpose / numcodecs delta and fixed-scale
        filters / bytes / Blosc / numcodecs compressors / a final crc32c."""
        meta = array.metadata
        if getattr(meta, "zarr_format", None) != 3 or array.shards is not None:
            return None
        if tuple(array.chunks[1:]) != tuple(array.shape[1:]):
            return None
        store = array.store
        root = getattr(store, "root", None)
        if not isinstance(store, LocalStore) or not isinstance(root, Path):
            return None
        order = None
        filters: list[tuple[str, Any, Any]] = []
        compressors: list[Any] = []
        dtype = np.dtype(array.dtype)
        stage = None
        checksum = False
        for codec in meta.codecs:
            numcodec = getattr(codec, "_codec", None)
            if checksum:  # a codec after crc32c: its checksum covers other bytes
                return None
            if isinstance(codec, Crc32cCodec):
                checksum = True
            elif isinstance(codec, TransposeCodec):
                if filters or order is not None:
                    return None
                order = tuple(int(i) for i in codec.order)
            elif isinstance(codec, (Delta, FixedScaleOffset)) and numcodec is not None:
                if np.dtype(numcodec.dtype) != dtype:
                    return None
                fast = _fast_fixed_scale(numcodec) if isinstance(codec, FixedScaleOffset) else None
                filters.append(("delta" if isinstance(codec, Delta) else "scale", numcodec, fast))
                dtype = np.dtype(numcodec.astype)
            elif isinstance(codec, BytesCodec):
                endian = codec.endian.value if codec.endian else None
                stage = dtype
                if endian is not None and dtype.itemsize > 1:
                    stage = dtype.newbyteorder("<" if endian == "little" else ">")
            elif isinstance(codec, BloscCodec) and hasattr(codec, "_blosc_codec"):
                compressors.append(codec._blosc_codec)
            elif isinstance(codec, BytesBytesCodec) and numcodec is not None:
                compressors.append(numcodec)
            else:
                return None
        if stage is None:
            return None
        return cls(array, order, filters, stage, compressors, root, checksum)

    def _permutation(self, held: tuple[int, ...] | None) -> tuple[int, ...]:
        """Stored axes in the order of the destination's axes (`held`: the destination's axes
        as logical axes; None = the logical order)."""
        n = len(self.chunk_shape)
        inv = tuple(int(i) for i in np.argsort(self.order)) if self.order else tuple(range(n))
        held = held or tuple(range(n))
        return tuple(inv[h] for h in held)

    def _read(self, k: int) -> bytes | None:
        key = self.array.metadata.encode_chunk_key((k,) + (0,) * (self._n_axes - 1))
        try:
            with open(self._root / self._key(key), "rb") as fh:
                return fh.read()
        except FileNotFoundError:
            return None

    @property
    def code_scale(self) -> np.float32 | None:
        """The float32 scale of a quantized array whose values are `codes / scale` exactly
        (its last decoding step a fast fixed-scale filter, `_fast_fixed_scale`), else None."""
        if self.filters and self.filters[0][0] == "scale" and self.filters[0][2] is not None:
            return self.filters[0][2]
        return None

    @property
    def code_dtype(self) -> np.dtype:
        """The integer dtype of the codes (valid where `code_scale` is not None)."""
        return np.dtype(self.filters[0][1].astype)

    def decode_into(
        self,
        lo: int,
        hi: int,
        dst: np.ndarray,
        held: tuple[int, ...] | None = None,
        codes: bool = False,
    ) -> None:
        """Array rows [lo, hi), all inside one chunk, into `dst` (hi - lo rows with the step
        axes ordered as `held`, logical axes; None = logical order). `codes`: the integer codes
        of a quantized array instead (`code_scale`; values = codes / code_scale)."""
        if codes and self.code_scale is None:
            raise ValueError(f"{self.array.path}: not a fixed-scale array, it has no codes")
        c = self.chunk_steps
        k = lo // c
        r0, r1 = lo - k * c, hi - k * c
        if not 0 <= r0 < r1 <= c:
            raise ValueError(f"rows [{lo}, {hi}) are not inside one chunk of {c} steps")
        raw = self._read(k)
        if raw is None:  # never written: all fill value
            dst[...] = self.fill
            return
        data: Any = raw
        if self.checksum:
            body = memoryview(raw)[:-4]
            if len(raw) < 4 or google_crc32c.value(body) != int.from_bytes(raw[-4:], "little"):
                raise self._corrupt(k, CHECKSUM_MISMATCH)
            data = body
        try:
            self._decode(data, r0, r1, dst, held, codes)
        except Exception as exc:  # a codec fails in its own way per kind of damage
            raise self._corrupt(k, failure_reason(exc)) from exc

    def _corrupt(self, k: int, reason: str) -> CorruptChunkError:
        c = self.chunk_steps
        rows = (k * c, min((k + 1) * c, int(self.array.shape[0])))
        bad = BadChunk(self.array.path, k, rows, chunk_file(self.array, k), reason)
        return CorruptChunkError(self._root, bad)

    def _decode(
        self,
        data: Any,
        r0: int,
        r1: int,
        dst: np.ndarray,
        held: tuple[int, ...] | None,
        codes: bool = False,
    ) -> None:
        """Rows [r0, r1) of the chunk whose stored bytes (checksum removed) are `data` (their
        codes, before the last fixed-scale step, with `codes`)."""
        c = self.chunk_steps
        perm = self._permutation(held)
        last_dtype = np.dtype(self.filters[0][1].dtype) if self.filters else self.stage_dtype
        direct = (
            not codes
            and r0 == 0
            and r1 == c
            and perm == tuple(range(len(perm)))
            and dst.flags.c_contiguous
            and dst.dtype == last_dtype
        )
        final = dst.reshape(-1) if direct else None
        # bytes-bytes codecs, last applied first
        for comp in reversed(self.compressors[1:]):
            data = comp.decode(data)
        n_stage = self.items
        target = final if (final is not None and not self.filters) else None
        if target is None:
            target = _scratch_array(0, self.stage_dtype, n_stage)
        if self.compressors:
            self.compressors[0].decode(data, out=target.view(np.uint8))
        else:
            target.view(np.uint8)[...] = np.frombuffer(data, np.uint8)
        x = target
        # array-array filters, last applied first
        for i, (kind, codec, fast) in enumerate(reversed(self.filters)):
            last = i == len(self.filters) - 1
            out_dtype = np.dtype(codec.dtype)
            out = (
                final if (last and final is not None) else _scratch_array(i + 1, out_dtype, n_stage)
            )
            enc = x.view(codec.astype)
            if last and codes:
                np.copyto(dst, enc.reshape(self.stored_shape).transpose(perm)[r0:r1])
                return
            if last and final is None and fast is not None:
                # the scaling writes the destination itself, in its axis order
                enc = enc.reshape(self.stored_shape).transpose(perm)[r0:r1]
                np.divide(enc, fast, out=dst)
                return
            if kind == "delta":
                np.cumsum(enc, out=out)  # as numcodecs' Delta.decode
            elif fast is not None:
                np.divide(enc, fast, out=out)
            else:
                out[...] = np.asarray(codec.decode(enc)).reshape(-1)
            x = out
        if final is None:
            np.copyto(dst, x.reshape(self.stored_shape).transpose(perm)[r0:r1])
