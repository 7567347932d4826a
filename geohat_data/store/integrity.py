"""What is wrong with a damaged store, in one sentence: unreadable metadata files, the remains of
an interrupted creation, and chunks whose bytes no longer decode or no longer match their crc32c
checksum (which chunk of which array, and the episodes it touches).

Every chunk of a checksummed layout ends in zarr's standard `crc32c` codec (4 bytes, the CRC-32C
of the encoded chunk, little-endian), so a read of a corrupted chunk fails instead of returning
altered pixels; `checked_read` turns that failure into a `CorruptChunkError` naming the chunk,
and `scan_chunks` (`geohat-data validate --deep`) reads every chunk of every array.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr

# Bytes of decoded chunks read at once by a scan: whole bands of chunks, large enough for zarr's
# concurrent decoding, small enough to keep the temporary copy small.
SCAN_BLOCK_BYTES = 64 << 20
# The groups and arrays every created store has; a root without them is an interrupted creation.
CREATED_NODES = ("data", "meta", "meta/episode_ends", "meta/episodes")


class StoreError(RuntimeError):
    """The path is not a readable geohat store, or the store is damaged."""


@dataclass
class BadChunk:
    """One chunk (along the step axis) that cannot be read back as written."""

    array: str  # e.g. "data/head/rgb"
    chunk: int  # index along axis 0
    rows: tuple[int, int]  # [first, end) rows of the array it holds
    file: str  # its file, relative to the store
    reason: str
    episodes: list[int] = field(default_factory=list)

    def describe(self) -> str:
        eps = _ranges(self.episodes)
        touches = f"; episode{'s' if len(self.episodes) > 1 else ''} {eps}" if eps else ""
        return (
            f"{self.array} chunk {self.chunk} (rows {self.rows[0]}-{self.rows[1] - 1}, file "
            f"{self.file}): {self.reason}{touches}"
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class CorruptChunkError(StoreError):
    """A chunk of a store array does not decode or does not match its checksum."""

    def __init__(self, store_path: Path, bad: BadChunk) -> None:
        self.bad = bad
        super().__init__(
            f"{store_path}: {bad.describe()}; `geohat-data validate --deep {store_path}` lists "
            f"every damaged chunk"
        )


def has_checksums(arr: zarr.Array) -> bool:
    """True when every chunk of `arr` carries a crc32c checksum."""
    return any(type(c).__name__ == "Crc32cCodec" for c in arr.metadata.codecs)


def _band(arr: zarr.Array) -> int:
    """Rows per stored file along axis 0 (a shard when sharded, else a chunk)."""
    return int(arr.shards[0] if arr.shards else arr.chunks[0])


CHECKSUM_MISMATCH = "crc32c checksum mismatch: its bytes on disk changed since they were written"


def failure_reason(exc: BaseException) -> str:
    """What a failed read of a chunk means, from the exception it raised."""
    text = str(exc)
    if "checksum" in text.lower():
        return CHECKSUM_MISMATCH
    return f"does not decode ({type(exc).__name__}: {text[:160]})"


def chunk_file(arr: zarr.Array, chunk: int) -> str:
    """The file of chunk `chunk` along axis 0, relative to the store root."""
    key = arr.metadata.encode_chunk_key((chunk,) + (0,) * (len(arr.shape) - 1))
    return f"{arr.path}/{key}" if arr.path else key


def find_bad_chunks(arr: zarr.Array, start: int, stop: int) -> list[BadChunk]:
    """Every chunk of rows [start, stop) of `arr` that fails to read, read one at a time."""
    band = _band(arr)
    bad = []
    for chunk in range(start // band, -(-stop // band)):
        a, b = chunk * band, min((chunk + 1) * band, arr.shape[0])
        try:
            arr[a:b]
        except Exception as exc:  # a codec fails in its own way per kind of damage
            bad.append(
                BadChunk(arr.path, chunk, (a, b), chunk_file(arr, chunk), failure_reason(exc))
            )
    return bad


def checked_read(store_path: Path, arr: zarr.Array, start: int = 0, stop: int | None = None):
    """arr[start:stop], or a CorruptChunkError naming the first chunk that cannot be read."""
    stop = arr.shape[0] if stop is None else stop
    try:
        return np.asarray(arr[start:stop])
    except Exception as exc:
        bad = find_bad_chunks(arr, start, stop)
        if not bad:  # not a chunk's fault (e.g. a file vanished between listing and reading)
            raise StoreError(
                f"{store_path}: reading {arr.path}[{start}:{stop}] failed: {exc}"
            ) from exc
        raise CorruptChunkError(store_path, bad[0]) from exc


def scan_chunks(
    arr: zarr.Array, stop: int, bar: Any = None, block_bytes: int = SCAN_BLOCK_BYTES
) -> list[BadChunk]:
    """Read rows [0, stop) of `arr` in bands of whole chunks; every chunk that fails to read.
    `bar` (a tqdm) advances by the chunks read."""
    band = _band(arr)
    row_bytes = max(1, int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize)
    rows_per_block = max(band, block_bytes // row_bytes // band * band)
    bad: list[BadChunk] = []
    for a in range(0, stop, rows_per_block):
        b = min(stop, a + rows_per_block)
        try:
            arr[a:b]
        except Exception:
            bad.extend(find_bad_chunks(arr, a, b))
        if bar is not None:
            bar.update(-(-b // band) - a // band)
    return bad


def episodes_of_rows(episode_ends: np.ndarray, rows: tuple[int, int]) -> list[int]:
    """Indices of the committed episodes with a step in rows [first, end)."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    return np.flatnonzero((starts < rows[1]) & (ends > rows[0])).tolist()


def _ranges(ids: list[int]) -> str:
    """[0, 1, 2, 5] -> "0-2, 5"."""
    spans: list[list[int]] = []
    for i in ids:
        if spans and i == spans[-1][1] + 1:
            spans[-1][1] = i
        else:
            spans.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in spans)


def unreadable_metadata(path: Path) -> str | None:
    """One sentence naming the first metadata file (`zarr.json`) of the store at `path` that is
    not a zarr v3 node document, or None when all of them are."""
    for meta in sorted(path.rglob("zarr.json"), key=lambda p: (len(p.parts), str(p))):
        rel = meta.relative_to(path)
        try:
            doc = json.loads(meta.read_bytes().decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            return (
                f"{path}: the metadata file {rel} is damaged (not valid JSON: {exc}); restore it "
                f"from a copy of the store"
            )
        except OSError as exc:
            return f"{path}: the metadata file {rel} cannot be read ({exc.strerror})"
        if not isinstance(doc, dict) or doc.get("zarr_format") != 3 or "node_type" not in doc:
            return (
                f"{path}: the metadata file {rel} is not a zarr v3 node document (its content is "
                f"damaged or was replaced); restore it from a copy of the store"
            )
    return None


def missing_nodes(path: Path) -> list[str]:
    """The groups and arrays every created store has that `path` lacks."""
    return [node for node in CREATED_NODES if not (path / node / "zarr.json").is_file()]


def is_interrupted_creation(path: Path) -> bool:
    """True when `path` holds what a creation stopped part-way leaves: a root group (from a
    writer before creation became atomic) or nothing but lock and temporary files, and no
    episode (episodes need data/ and meta/episode_ends, which it lacks)."""
    if not path.is_dir():
        return False
    if not (path / "zarr.json").is_file():
        entries = list(path.iterdir())
        return bool(entries) and all(
            p.name.startswith(".") or p.name.endswith(".partial") for p in entries
        )
    try:
        attrs = json.loads((path / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return False
    return "geohat_format" in attrs and bool(missing_nodes(path))


def explain_unopenable(path: Path, exc: BaseException) -> str:
    """One sentence saying why the store at `path` could not be opened."""
    if is_interrupted_creation(path):
        return (
            f"{path}: an interrupted creation (the writer stopped before it made "
            f"{', '.join(missing_nodes(path))}); it holds no episode: rerun the command that "
            f"writes it (it rebuilds the store) or delete it"
        )
    text = unreadable_metadata(path)
    if text:
        return text
    missing = missing_nodes(path)
    if missing:
        return f"{path}: not a complete geohat store (missing {', '.join(missing)})"
    if isinstance(exc, CorruptChunkError | StoreError):
        return str(exc)
    return f"{path}: cannot be read as a geohat store ({type(exc).__name__}: {exc})"
