"""Find recordings, identify them by content, open them with rosbags' AnyReader, stream the raw
messages of chosen topics, and inspect a recording's topics (types, rates, gaps).

A recording is one episode: a ROS1 `.bag` (or the parts of a split bag), a ROS2 bag folder
(`metadata.yaml` + `.db3` / `.mcap`), or a single `.db3` / `.mcap` file. Split ROS1 bags are
recognised by rosbag's own naming, `<prefix>_<YYYY-MM-DD-HH-MM-SS>_<n>.bag`: parts with the same
prefix and timestamp form one recording, in order of n. Every error names the file and, where
one is involved, the topic.
"""

from __future__ import annotations

import hashlib
import heapq
import mmap
import os
import re
import struct
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.sources.bags.decode import stamp_from_raw

NS = 1_000_000_000
HEADER_TYPE = "std_msgs/msg/Header"
_SPLIT_PART = re.compile(r"^(?P<prefix>.+_\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2})_(?P<n>\d+)\.bag$")
_ROS2_FILES = (".db3", ".mcap")
# Sampled content identity: per file its size, the first and last MiB and 16 spaced blocks.
_EDGE_BYTES = 1 << 20
_SAMPLE_BLOCKS = 16
_SAMPLE_BYTES = 1 << 16


class BagError(Exception):
    """A recording cannot be converted; the message names the file and, if any, the topic."""

    def __init__(self, path: str | Path, message: str, topic: str | None = None) -> None:
        self.path = str(path)
        self.topic = topic
        self.reason = message
        where = f"{self.path}: topic {topic}" if topic else self.path
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Recording:
    """One episode's files. kind: "ros1" (one or more .bag parts), "ros2" (a bag folder or a
    single .db3 / .mcap file)."""

    name: str
    paths: tuple[Path, ...]
    kind: str

    @property
    def path(self) -> Path:
        """The path that names the recording (first part, folder or file)."""
        return self.paths[0]

    @property
    def storage(self) -> str:
        if self.kind == "ros1":
            return "ros1"
        p = self.paths[0]
        if p.is_dir():
            suffixes = {f.suffix for f in p.iterdir()}
            if ".mcap" in suffixes or any(f.name.endswith(".mcap.zstd") for f in p.iterdir()):
                return "ros2-mcap"
            return "ros2-sqlite3"
        return "ros2-mcap" if p.suffix == ".mcap" else "ros2-sqlite3"

    def files(self) -> list[Path]:
        """Every file whose content makes up the recording, in a fixed order."""
        out: list[Path] = []
        for p in self.paths:
            out.extend(sorted(f for f in p.iterdir() if f.is_file()) if p.is_dir() else [p])
        return out

    def size_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.files())


def _is_ros2_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def find_recordings(inputs: Sequence[str | Path]) -> tuple[list[Recording], list[BagError]]:
    """Recordings under `inputs` (files, bag folders or folders of recordings, searched
    recursively), sorted by path; plus problems found on the way (e.g. an unfinished
    `.bag.active`). A ROS2 bag folder is one recording; its storage files are not searched."""
    found: list[Recording] = []
    problems: list[BagError] = []
    for raw in inputs:
        path = Path(raw).expanduser()
        if not path.exists():
            problems.append(BagError(path, "no such file or folder"))
            continue
        _collect(path.resolve(), found, problems, top=True)
    found.sort(key=lambda r: str(r.path))
    return found, problems


def _collect(path: Path, found: list[Recording], problems: list[BagError], top: bool) -> None:
    if path.is_file():
        if path.suffix == ".bag":
            found.append(Recording(path.stem, (path,), "ros1"))
        elif path.suffix in _ROS2_FILES:
            found.append(Recording(path.stem, (path,), "ros2"))
        elif path.name.endswith(".bag.active"):
            problems.append(
                BagError(
                    path,
                    "unfinished ROS1 recording (.bag.active): run `rosbag reindex` "
                    "and rename it to .bag",
                )
            )
        elif top:
            problems.append(BagError(path, "not a bag (.bag, .db3, .mcap or a ROS2 bag folder)"))
        return
    if _is_ros2_dir(path):
        found.append(Recording(path.name, (path,), "ros2"))
        return
    if (path / "zarr.json").is_file():  # a dataset (e.g. the output) inside the input folder
        return
    entries = sorted(path.iterdir())
    split: dict[str, list[tuple[int, Path]]] = defaultdict(list)
    for entry in entries:
        m = _SPLIT_PART.match(entry.name) if entry.is_file() else None
        if m:
            split[m.group("prefix")].append((int(m.group("n")), entry))
    in_split: set[Path] = set()
    for prefix, parts in split.items():
        parts.sort()
        paths = tuple(p for _, p in parts)
        in_split.update(paths)
        found.append(Recording(Path(prefix).name, paths, "ros1"))
    for entry in entries:
        if entry in in_split or entry.name.startswith("."):
            continue
        _collect(entry, found, problems, top=False)


# -------------------------------------------------------------------------------- identity
def recording_digest(recording: Recording, *, full: bool = False) -> str:
    """Content identity of a recording (independent of its file and folder names).

    By default a sample of each file (its size, the first and last MiB and 16 evenly spaced
    64 KiB blocks): different recordings differ within their first MiB (headers, stamps), and
    hashing whole multi-GB bags would cost as much as converting them. `full` hashes every byte.
    """
    sha = hashlib.sha256()
    for f in recording.files():
        size = f.stat().st_size
        sha.update(f"size={size};".encode())
        with open(f, "rb") as fh:
            if full or size <= 2 * _EDGE_BYTES + _SAMPLE_BLOCKS * _SAMPLE_BYTES:
                for block in iter(lambda fh=fh: fh.read(1 << 24), b""):
                    sha.update(block)
                continue
            sha.update(fh.read(_EDGE_BYTES))
            for i in range(_SAMPLE_BLOCKS):
                fh.seek(_EDGE_BYTES + (size - 2 * _EDGE_BYTES) * i // _SAMPLE_BLOCKS)
                sha.update(fh.read(_SAMPLE_BYTES))
            fh.seek(size - _EDGE_BYTES)
            sha.update(fh.read(_EDGE_BYTES))
    return ("sha256-full:" if full else "sha256:") + sha.hexdigest()[:24]


# --------------------------------------------------------------------------------- reading
@contextmanager
def open_reader(recording: Recording) -> Iterator[Any]:
    """An open `rosbags.highlevel.AnyReader`; failures become BagError naming the file.

    Bags without embedded message definitions (rosbag2 before Iron wrote none) are read with the
    standard ROS2 Humble / ROS1 Noetic types."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = Stores.ROS1_NOETIC if recording.kind == "ros1" else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader(list(recording.paths), default_typestore=get_typestore(store))
        reader.open()
    except Exception as exc:  # rosbags raises several types (and sqlite/zstd errors)
        hint = damage_hint(recording)
        raise BagError(
            recording.path, f"cannot open ({_describe(exc)})" + (f": {hint}" if hint else "")
        ) from exc
    try:
        yield reader
    finally:
        # Closing a damaged bag must not hide the error that stopped reading it.
        with suppress(Exception):
            reader.close()


_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ROS1_MAGIC = b"#ROSBAG V2.0\n"


def damage_hint(recording: Recording) -> str | None:
    """Why a recording's files look cut short, and what can still be done, or None when their
    ends look whole (then the error itself says what is wrong)."""
    for f in recording.files():
        try:
            size = f.stat().st_size
            with open(f, "rb") as fh:
                head = fh.read(4096)
                fh.seek(max(0, size - len(_MCAP_MAGIC)))
                tail = fh.read()
        except OSError:
            continue
        if f.suffix == ".mcap" and head.startswith(_MCAP_MAGIC) and tail != _MCAP_MAGIC:
            return (
                f"{f.name} does not end with the MCAP end magic: the file looks truncated (an "
                "interrupted recording or copy). The mcap CLI rewrites what it still holds "
                f"(every complete chunk) into a readable file: `mcap recover {f} -o "
                f"{f.with_name(f.stem + '_recovered.mcap')}`; convert that one"
            )
        if f.suffix == ".bag" and head.startswith(_ROS1_MAGIC):
            what = _ros1_cut(f, size, head[len(_ROS1_MAGIC) :])
            if what:
                return (
                    f"{f.name} {what}: the file looks truncated (an interrupted recording or "
                    f"copy). `rosbag reindex {f}` (ROS1's rosbag tool; it keeps a .orig.bag "
                    "copy) rebuilds the index from the messages it still holds; convert the "
                    "reindexed file"
                )
        if f.suffix == ".db3" and head.startswith(b"SQLite format 3\x00") and len(head) >= 100:
            page = int.from_bytes(head[16:18], "big")
            page = 65536 if page == 1 else page
            pages = int.from_bytes(head[28:32], "big")
            wal = f.with_name(f.name + "-wal").exists()  # pages still in the log: not counted
            if not (size % page or (size < page * pages and not wal)):
                continue
            return (
                f"{f.name} holds {size} bytes, not its {pages} pages of {page} bytes: the file "
                "looks truncated (an interrupted recording or copy). `sqlite3 "
                f"{f} .recover | sqlite3 {f.with_name(f.stem + '_recovered.db3')}` salvages "
                "the rows it still holds; put that file in place and run `ros2 bag reindex` "
                "on the folder, then convert it"
            )
    return None


def _ros1_cut(path: Path, size: int, record: bytes) -> str | None:
    """How a ROS1 bag is cut short, from its header record (u32 header length, u32-sized
    `name=value` fields: index_pos, conn_count, chunk_count) and the index records it points
    to (connections, then chunk infos, each u32 header length + header + u32 data length +
    data), or None if the index is whole."""
    try:
        (hlen,) = struct.unpack_from("<I", record, 0)
        fields, pos = {}, 4
        while pos + 4 <= 4 + hlen:
            (n,) = struct.unpack_from("<I", record, pos)
            name, _, value = record[pos + 4 : pos + 4 + n].partition(b"=")
            fields[name] = value
            pos += 4 + n
        index_pos = struct.unpack("<Q", fields[b"index_pos"])[0]
        records = sum(struct.unpack("<I", fields[k])[0] for k in (b"conn_count", b"chunk_count"))
    except (struct.error, KeyError):
        return None
    if index_pos == 0:
        return "has no index (the recorder never closed it)"
    if index_pos >= size:
        return f"ends at byte {size}, before its index at byte {index_pos}"
    with open(path, "rb") as fh:
        fh.seek(index_pos)
        for _ in range(records):
            for _part in range(2):  # header, then data
                raw = fh.read(4)
                if len(raw) < 4:
                    return f"ends at byte {size}, inside its index"
                fh.seek(struct.unpack("<I", raw)[0], os.SEEK_CUR)
            if fh.tell() > size:
                return f"ends at byte {size}, inside its index"
    return None


def _describe(exc: BaseException) -> str:
    text = " ".join(str(a) for a in exc.args) if exc.args else ""
    return f"{type(exc).__name__}: {text}".rstrip(": ")


def is_ros1(reader: Any) -> bool:
    return not reader.is2


def has_header(reader: Any, msgtype: str) -> bool:
    """Whether a message type's first field is a std_msgs/Header (per the bag's own types)."""
    fields = reader.typestore.fielddefs.get(msgtype)
    if not fields or not fields[1]:
        return False
    first = fields[1][0]
    return first[0] == "header" and HEADER_TYPE in repr(first[1])


def topic_table(reader: Any) -> dict[str, tuple[str | None, int]]:
    """topic -> (message type or None if mixed, message count from the bag's metadata/index)."""
    return {name: (info.msgtype, int(info.msgcount)) for name, info in reader.topics.items()}


def resolve_topic(available: dict[str, Any], candidates: str | Sequence[str] | None) -> str | None:
    """The first candidate topic present in the bag (a map may list ROS1 and ROS2 names)."""
    if candidates is None:
        return None
    for name in [candidates] if isinstance(candidates, str) else candidates:
        if name in available:
            return name
    return None


def iter_raw(
    reader: Any, recording: Recording, topics: Sequence[str], lazy: Sequence[str] = ()
) -> Iterator[tuple[str, int, bytes | memoryview | LazyBlob]]:
    """(topic, bag time ns, raw bytes) of the given topics in bag-time order; a read failure
    (truncated chunk, corrupt database) becomes a BagError naming the file and the last topic.

    `raw_plan` chooses the reader: the converter's own zero-copy readers for every storage and
    compression a recorder writes (ROS1 bags with none / lz4 / bz2 chunks, ROS2 sqlite3, MCAP
    with none / zstd / lz4 chunks, per-message zstd), rosbags' for anything else; both yield
    the same messages in the same order (tests/test_bags_reader.py).

    Messages of the `lazy` topics may come as a `LazyBlob`: its first bytes (enough for a
    header stamp) are at hand, the rest is read (sqlite3) or decompressed (per-message
    compression) only if the caller loads it."""
    wanted = set(topics)
    conns = [c for c in reader.connections if c.topic in wanted]
    last_topic: str | None = None
    try:
        plan = raw_plan(reader, conns)
        for conn, bag_ns, raw in plan.messages(set(lazy)):
            last_topic = conn.topic
            yield conn.topic, int(bag_ns), raw
    except BagError:
        raise
    except Exception as exc:
        where = f" after a message on {last_topic}" if last_topic else ""
        hint = damage_hint(recording)
        raise BagError(
            recording.path,
            f"reading failed{where} ({_describe(exc)}); "
            + (hint or "the bag is truncated or corrupt"),
        ) from exc


# ------------------------------------------------------------------------- decompression
# One call per chunk (or per message), straight from a memoryview of the file's map, so the
# compressed bytes are never copied first: zstd through `zstandard` (about 3.5x faster here
# than the `compression.zstd` / `backports.zstd` module rosbags decompresses with), lz4 and bz2
# through `lz4.frame` and the standard library. A codec whose module is missing is not in the
# table: its bags go through rosbags.
def _zstd_codec() -> tuple[Callable[..., bytes], Callable[[Any, int], bytes]] | None:
    try:
        import zstandard
    except ImportError:
        return None
    dctx = zstandard.ZstdDecompressor()

    def decompress(data: Any, size: int | None = None) -> bytes:
        try:
            # One frame and nothing after it (rosbag2 writes one frame per chunk / message).
            return dctx.decompress(data, max_output_size=size or 0, allow_extra_data=False)
        except zstandard.ZstdError:
            # Several frames, or a frame without its content size: what rosbags accepts.
            from rosbags.rosbag2.storage_mcap import zstd

            return zstd.decompress(bytes(data))

    def head(data: Any, n: int) -> bytes:
        # Decodes the first zstd block (<= 128 KiB) only, not the whole message. `data` is
        # the message's bytes or an open sqlite3 blob (read 16 KiB at a time, left open).
        with dctx.stream_reader(data, read_size=1 << 14, closefd=False) as stream:
            out = b""
            while len(out) < n and (more := stream.read(n - len(out))):
                out += more
        return out

    return decompress, head


def _chunk_codecs() -> dict[str, Callable[[Any, int | None], bytes]]:
    codecs: dict[str, Callable[[Any, int | None], bytes]] = {}
    with suppress(ImportError):
        import bz2

        codecs["bz2"] = lambda data, size: bz2.decompress(data)
    with suppress(ImportError):
        import lz4.frame

        codecs["lz4"] = lambda data, size: lz4.frame.decompress(data)
    zstd = _zstd_codec()
    if zstd is not None:
        codecs["zstd"] = zstd[0]
    return codecs


_UNCOMPRESSED = ("", "none")
CHUNK_DECOMPRESSORS = _chunk_codecs()  # compression name -> (data, uncompressed size) -> bytes
_ZSTD = _zstd_codec()
MESSAGE_DECOMPRESSORS = {"zstd": _ZSTD} if _ZSTD is not None else {}


def _decompress_chunk(data: memoryview, compression: str, size: int | None, where: str) -> Any:
    if compression in _UNCOMPRESSED:
        return data
    raw = CHUNK_DECOMPRESSORS[compression](data, size)
    if size is not None and len(raw) != size:
        raise ValueError(f"{where} decompresses to {len(raw)} bytes, its index says {size}")
    return memoryview(raw)


def _chunk_label(kinds: set[str]) -> str:
    packed = sorted(k for k in kinds if k not in _UNCOMPRESSED)
    return f"{'+'.join(packed)} chunks" if packed else "none"


# --------------------------------------------------------------------------------- plans
@dataclass(frozen=True)
class RawPlan:
    """How `iter_raw` reads a set of connections.

    reader: "ros1", "sqlite3" or "mcap" (the converter's own readers) or "rosbags" (the
    fallback, with `why`); compression: what is decompressed on the way ("none", "lz4 chunks",
    "bz2 chunks", "zstd chunks", "zstd messages", "zstd file" (rosbags decompressed the storage
    files when it opened the bag))."""

    reader: str
    compression: str
    messages: Callable[[set[str]], Iterator[tuple[Any, int, Any]]]
    why: str = ""

    @property
    def fast(self) -> bool:
        return self.reader != "rosbags"

    def describe(self) -> str:
        text = f"{self.reader} reader, compression {self.compression}"
        return f"{text} ({self.why})" if self.why else text


def raw_plan(reader: Any, conns: list[Any]) -> RawPlan:
    """The reader `iter_raw` uses for `conns` of an open AnyReader: the converter's own where
    the storage, its layout and its compression allow, else rosbags' (with the reason)."""
    plan = (_ros1_plan(conns) if is_ros1(reader) else _ros2_plan(conns)) if conns else None
    if isinstance(plan, RawPlan):
        return plan
    return RawPlan(
        "rosbags",
        _rosbags_compression(reader),
        lambda lazy: reader.messages(connections=conns),
        plan or "no topics to read",
    )


def _rosbags_compression(reader: Any) -> str:
    """What an AnyReader decompresses, for the fallback's description."""
    chunks: set[str] = set()
    other: set[str] = set()
    for r in getattr(reader, "readers", []):
        ros1_chunks = getattr(r, "chunks", None)
        if isinstance(ros1_chunks, dict):
            chunks.update(_ros1_compression(c.decompressor) for c in ros1_chunks.values())
            continue
        inner = getattr(r, "storage", r)  # rosbag2: a bag folder's or a storage file's reader
        meta = getattr(inner, "metadata", None)
        mode = getattr(meta, "compression_mode", None)
        if mode:
            other.add(f"{meta.compression_format} {mode}{'s' if mode == 'message' else ''}")
        for storage in getattr(inner, "storages", None) or [inner]:
            chunks.update(c.compression for c in getattr(storage, "chunks", None) or [])
    labels = [_chunk_label(chunks), *sorted(other)]
    return ", ".join(x for x in labels if x != "none") or "none"


try:
    from rosbags.rosbag1.reader import decompressors as _rosbags_ros1_codecs
except ImportError:  # another rosbags layout: ROS1 bags go through rosbags
    _rosbags_ros1_codecs = {}


def _ros1_compression(decompressor: Any) -> str:
    """A rosbags ROS1 chunk's compression name, from the decompressor rosbags chose for it."""
    for name, fn in _rosbags_ros1_codecs.items():
        if fn is decompressor:
            return name
    return "unknown"


def _ros1_part(conn: Any) -> Any:
    """The rosbags ROS1 reader owning a connection, if it has the fields the fast path uses."""
    part = getattr(conn, "owner", None)
    if all(hasattr(part, a) for a in ("path", "chunks", "indexes", "connections")):
        return part
    return None


def _ros1_plan(conns: list[Any]) -> RawPlan | str:
    parts: dict[int, tuple[Any, list[Any]]] = {}
    for conn in conns:
        part = _ros1_part(conn)
        if part is None:
            return "this rosbags version's ROS1 reader lacks the fields the fast reader uses"
        parts.setdefault(id(part), (part, []))[1].append(conn)
    kinds = {
        _ros1_compression(c.decompressor) for p, _ in parts.values() for c in p.chunks.values()
    }
    missing = sorted(k for k in kinds if k not in _UNCOMPRESSED and k not in CHUNK_DECOMPRESSORS)
    if missing:
        return f"no decompressor for {'/'.join(missing)} chunks"
    groups = list(parts.values())
    return RawPlan("ros1", _chunk_label(kinds), lambda lazy: _ros1_messages(groups))


def _ros2_plan(conns: list[Any]) -> RawPlan | str:
    """The sqlite3 or MCAP reader over every storage file holding `conns`, as rosbags'
    DirectoryReader / storage readers hold them."""
    try:
        from rosbags.rosbag2.storage_mcap import McapReader
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader
    except ImportError:
        return "this rosbags version's storage readers are not where the fast reader looks"
    owners: dict[int, tuple[Any, list[Any]]] = {}
    for conn in conns:
        owner = getattr(conn, "owner", None)
        owners.setdefault(id(owner), (owner, []))[1].append(conn)
    plan: list[tuple[Any, dict[int, Any]]] = []
    storage_kinds: set[str] = set()
    chunk_kinds: set[str] = set()
    modes: set[tuple[str, str]] = set()
    for owner, cs in owners.values():
        meta = getattr(owner, "metadata", None)
        mode = getattr(meta, "compression_mode", None)
        if mode:
            fmt = str(getattr(meta, "compression_format", None))
            if mode == "message" and fmt not in MESSAGE_DECOMPRESSORS:
                return f"no decompressor for {fmt}-compressed messages"
            modes.add((mode, fmt))
        storages = getattr(owner, "storages", None)
        storages = [owner] if storages is None else storages
        for storage in storages:
            if not isinstance(getattr(storage, "path", None), Path):
                return "a storage that is not a file"
            if isinstance(storage, Sqlite3Reader):
                storage_kinds.add("sqlite3")
            elif isinstance(storage, McapReader):
                storage_kinds.add("mcap")
                if not storage.chunks:
                    return "an MCAP file without a chunk index"
                chunk_kinds.update(c.compression for c in storage.chunks)
                missing = sorted(
                    c
                    for c in chunk_kinds
                    if c not in _UNCOMPRESSED and c not in CHUNK_DECOMPRESSORS
                )
                if missing:
                    return f"no decompressor for {'/'.join(missing)} chunks"
            else:
                return f"storage plugin {type(storage).__name__}"
            # DirectoryReader's rule: a storage topic belongs to the first connection of the same
            # topic, type, serialization and QoS profiles (and type hash, where both have one).
            ids = {}
            for x in storage.connections:
                match = next((c for c in cs if _same_topic(c, x)), None)
                if match is not None:
                    ids[x.id] = match
            if ids:
                plan.append((storage, ids))
    if len(storage_kinds) != 1 or len(modes) > 1:
        return "storages or compression modes differ within the recording"
    kind = storage_kinds.pop()
    mode, fmt = modes.pop() if modes else (None, None)
    per_message = mode == "message"
    labels = [_chunk_label(chunk_kinds)] if kind == "mcap" else []
    if mode:
        labels.append(f"{fmt} {mode}s" if per_message else f"{fmt} {mode}")
    label = ", ".join(x for x in labels if x != "none") or "none"

    def messages(lazy: set[str]) -> Iterator[tuple[Any, int, Any]]:
        codec = MESSAGE_DECOMPRESSORS[fmt] if per_message else None
        # A lazy sqlite3 row is read from its blob only as far as its head (or, compressed,
        # its first zstd block) needs.
        raw = _sqlite_messages(plan, lazy, codec) if kind == "sqlite3" else _mcap_messages(plan)
        return _decompress_messages(raw, lazy, codec) if codec else raw

    return RawPlan(kind, label, messages)


def _same_topic(conn: Any, stored: Any) -> bool:
    return (
        conn.topic == stored.topic
        and conn.msgtype == stored.msgtype
        and conn.ext == stored.ext
        and (not stored.digest or not conn.digest or conn.digest == stored.digest)
    )


# ----------------------------------------------------------------------------- lazy blobs
class LazyBlob:
    """A message whose data is read or decompressed when needed: `head` holds its first bytes
    (enough for a header stamp), `load()` the whole message."""

    __slots__ = ("head",)
    HEAD_BYTES = 32

    def __init__(self, head: bytes) -> None:
        self.head = head

    def load(self) -> bytes:
        raise NotImplementedError


class _SqliteBlob(LazyBlob):
    """A sqlite3 row's data, read with blobopen when loaded; with a per-message `codec`, its
    head is decompressed from the blob's first compressed block, read from the open `blob`."""

    __slots__ = ("_db", "_rowid", "_codec")

    def __init__(self, db: _SqliteFile, rowid: int, blob: Any, codec: Any = None) -> None:
        super().__init__(codec[1](blob, self.HEAD_BYTES) if codec else blob.read(self.HEAD_BYTES))
        self._db, self._rowid, self._codec = db, rowid, codec

    def load(self) -> bytes:
        with self._db.connection().blobopen("messages", "data", self._rowid, readonly=True) as b:
            data = b.read()
        return self._codec[0](data) if self._codec else data


class _CompressedBlob(LazyBlob):
    """A compressed message: only its first zstd block is decompressed for `head`."""

    __slots__ = ("_data", "_codec")

    def __init__(self, data: Any, codec: tuple[Callable[..., bytes], Callable[..., bytes]]) -> None:
        super().__init__(codec[1](data, self.HEAD_BYTES))
        self._data, self._codec = data, codec

    def load(self) -> bytes:
        return self._codec[0](self._data)


def _decompress_messages(
    messages: Iterator[tuple[Any, int, Any]],
    lazy: set[str],
    codec: tuple[Callable[..., bytes], Callable[..., bytes]],
) -> Iterator[tuple[Any, int, Any]]:
    """Per-message compression: lazy topics' messages as `_CompressedBlob`s (unless the storage
    gave a LazyBlob that decompresses already: a sqlite3 row), others whole."""
    decompress = codec[0]
    for conn, ts, raw in messages:
        if isinstance(raw, LazyBlob):
            yield conn, ts, raw
        elif conn.topic in lazy:
            yield conn, ts, _CompressedBlob(raw, codec)
        else:
            yield conn, ts, decompress(raw)


# --------------------------------------------------------------------------------- sqlite3
_SQLITE_MMAP_BYTES = 1 << 40  # map the whole file: about half the time of sqlite's page reads


class _SqliteFile:
    """One database file, read-only and memory-mapped; reopened if a LazyBlob outlives the
    query that made it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._con: Any = None

    def connection(self) -> Any:
        import sqlite3

        if self._con is None:
            self._con = sqlite3.connect(f"file:{self.path}?immutable=1", uri=True)
            self._con.execute(f"PRAGMA mmap_size={_SQLITE_MMAP_BYTES}")
        return self._con

    def close(self) -> None:
        con, self._con = self._con, None
        if con is not None:
            con.close()


def _sqlite_messages(
    plan: list[tuple[Any, dict[int, Any]]], lazy_topics: set[str], codec: Any = None
) -> Iterator[tuple[Any, int, bytes | LazyBlob]]:
    for storage, ids in plan:
        db = _SqliteFile(storage.path)
        try:
            con = db.connection()
            lazy_ids = tuple(i for i, c in ids.items() if c.topic in lazy_topics)
            # A lazy row's data column is never loaded by the query: only blobopen reads it.
            data = (
                f"CASE WHEN topic_id IN ({','.join('?' * len(lazy_ids))}) THEN NULL ELSE data END"
                if lazy_ids
                else "data"
            )
            rows = con.execute(
                f"SELECT id, topic_id, timestamp, {data} FROM messages "
                f"WHERE topic_id IN ({','.join('?' * len(ids))}) ORDER BY timestamp",
                (*lazy_ids, *ids),
            )
            for rowid, topic_id, timestamp, raw in rows:
                if raw is None and topic_id in lazy_ids:
                    with con.blobopen("messages", "data", rowid, readonly=True) as b:
                        raw = _SqliteBlob(db, rowid, b, codec)
                yield ids[topic_id], timestamp, raw
        finally:
            db.close()


# ------------------------------------------------------------------------------------ mcap
_MCAP_MESSAGE = 0x05
_MCAP_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U64 = struct.Struct("<Q")


def _mcap_key(item: tuple) -> tuple[int, int]:
    return item[0], item[1]


def _mcap_messages(plan: list[tuple[Any, dict[int, Any]]]) -> Iterator[tuple[Any, int, memoryview]]:
    """Messages of indexed MCAP files in rosbags' order: chunks merged by (log time, chunk
    offset), each chunk's messages sorted stably by log time. A chunk is read (and
    decompressed, once) only when the merge reaches its start time."""
    for storage, ids in plan:
        with _mapped(storage.path) as view:
            if view is None:
                continue
            chunks = [
                _mcap_chunk(view, info, ids)
                for info in storage.chunks
                if any(info.channel_count.get(cid, 0) for cid in ids)
            ]
            for log_time, _, conn, data in heapq.merge(*chunks, key=_mcap_key):
                if conn is not None:
                    yield conn, log_time, data


@contextmanager
def _mapped(path: Path) -> Iterator[memoryview | None]:
    """A read-only memory map of a file as a memoryview (None for an empty file). Views still
    held after the block keep it mapped until they are gone."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        mapped = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else None
    if mapped is None:
        yield None
        return
    view = memoryview(mapped)
    try:
        yield view
    finally:
        del view
        with suppress(BufferError):  # views still held elsewhere: the GC unmaps it later
            mapped.close()


def _mcap_chunk(view: memoryview, info: Any, ids: dict[int, Any]) -> Iterator[tuple]:
    """(log time, chunk offset, connection, data) of one chunk, after a (start time, 0, None,
    None) placeholder that lets the merge postpone reading the chunk, as rosbags does."""
    yield info.message_start_time, 0, None, None
    # Chunk record: opcode (1) + length (8), then start, end, uncompressed size (8 each),
    # crc (4), compression string (4 + n), compressed size (8), records. The CRC is not
    # checked (rosbags checks it): sizes catch a cut file, and it would cost a pass over every
    # byte, image frames the grid never uses included.
    where = f"chunk at byte {info.chunk_start_offset}"
    start = info.chunk_start_offset + 9 + 40 + len(info.compression)
    stored = view[start : start + info.compressed_size]
    if len(stored) != info.compressed_size:
        raise ValueError(f"{where} is cut short")
    records = _decompress_chunk(stored, info.compression, info.uncompressed_size, where)
    first, last = info.message_start_time, info.message_end_time
    out = []
    pos, end = 0, len(records)
    while pos < end:
        op = records[pos]
        (length,) = _U64.unpack_from(records, pos + 1)
        body = pos + 9
        pos = body + length
        if pos > end:
            raise ValueError(f"a record runs past the end of the {where}")
        if op != _MCAP_MESSAGE:
            continue
        channel, _, log_time, _ = _MCAP_MESSAGE_HEAD.unpack_from(records, body)
        conn = ids.get(channel)
        if conn is not None and first <= log_time <= last:  # rosbags' bounds: the chunk's own
            out.append((log_time, info.chunk_start_offset, conn, records[body + 22 : pos]))
    out.sort(key=_mcap_key)
    yield from out


# ------------------------------------------------------------------------------------ ros1
# ROS1 record layout (rosbag format 2.0): u32 header length, header fields (u32 length +
# b"name=value"), u32 data length, data. Ops: 0x02 message data, 0x07 connection.
_OP_MSGDATA = 0x02
_OP_CONNECTION = 0x07
_U32 = struct.Struct("<I")
_ROS1_CHUNK_CACHE = 2  # decompressed chunks kept: index order may return to the previous one


def _record_op(header: memoryview) -> int:
    pos, end = 0, len(header)
    while pos + 4 <= end:
        (size,) = _U32.unpack_from(header, pos)
        pos += 4
        field = header[pos : pos + size]
        if size >= 4 and field[:3] == b"op=":
            return field[3]
        pos += size
    raise ValueError("a record header has no op field")


def _ros1_messages(
    parts: list[tuple[Any, list[Any]]],
) -> Iterator[tuple[Any, int, memoryview]]:
    """Messages of each (part, connections) over every part of a (split) ROS1 bag in time
    order, as AnyReader merges its parts' readers."""
    streams = [_ros1_part_messages(part, cs) for part, cs in parts]
    if len(streams) == 1:
        return streams[0]
    return heapq.merge(*streams, key=lambda item: item[1])


def _ros1_part_messages(part: Any, conns: list[Any]) -> Iterator[tuple[Any, int, memoryview]]:
    """One ROS1 file's messages of `conns` in time order, as rosbags' Reader.messages yields
    them (same index, same tie order): zero-copy views of uncompressed chunks, and of each
    compressed chunk decompressed once."""
    with _mapped(part.path) as view:
        if view is None:
            return
        chunk_at, chunk = -1, view[:0]
        recent: dict[int, Any] = {}
        # (time, k) keys: ties keep the order of `conns`, as heapq.merge of the index lists does.
        index = heapq.merge(
            *(
                [(e.time, k, e.chunk_pos, e.offset) for e in part.indexes[c.id]]
                for k, c in enumerate(conns)
            )
        )
        for time_ns, k, chunk_pos, offset in index:
            if chunk_pos != chunk_at:
                chunk = recent.get(chunk_pos)
                if chunk is None:
                    info = part.chunks[chunk_pos]
                    where = f"chunk at byte {info.datapos}"
                    stored = view[info.datapos : info.datapos + info.datasize]
                    if len(stored) != info.datasize:
                        raise ValueError(f"{where} is cut short")
                    name = _ros1_compression(info.decompressor)
                    chunk = recent[chunk_pos] = _decompress_chunk(stored, name, None, where)
                    if len(recent) > _ROS1_CHUNK_CACHE:
                        del recent[next(iter(recent))]
                chunk_at = chunk_pos
            pos = offset
            while True:
                (hlen,) = _U32.unpack_from(chunk, pos)
                op = _record_op(chunk[pos + 4 : pos + 4 + hlen])
                pos += 4 + hlen
                (dlen,) = _U32.unpack_from(chunk, pos)
                pos += 4
                if op != _OP_CONNECTION:
                    break
                pos += dlen
            if op != _OP_MSGDATA:
                raise ValueError(f"expected message data at offset {offset} of a chunk")
            if pos + dlen > len(chunk):
                raise ValueError("a message runs past the end of its chunk")
            yield conns[k], time_ns, chunk[pos : pos + dlen]


def check_counts(recording: Recording, expected: dict[str, int], read: dict[str, int]) -> None:
    """Raise if a topic yielded other than the count the bag's metadata lists (a ROS2 folder
    whose metadata.yaml disagrees with its storage reads as 0 messages, not as an error)."""
    for topic, n_meta in expected.items():
        n_read = read.get(topic, 0)
        if n_read != n_meta:
            hint = damage_hint(recording)
            raise BagError(
                recording.path,
                f"the bag's metadata lists {n_meta} messages but its storage yielded {n_read}: "
                + (
                    hint
                    or "metadata and storage disagree (edited metadata.yaml, QoS profiles that "
                    "differ from the storage's, or an interrupted recording); `ros2 bag "
                    "reindex` rebuilds the metadata"
                ),
                topic,
            )


# --------------------------------------------------------------------------------- inspect
def inspect_recording(recording: Recording, *, gap_s: float | None = None) -> dict[str, Any]:
    """Topics of a recording with type, count, rate, jitter, messages missing at the median
    rate (dropped frames), stamp source, and its bursts and the silences between them (one
    full read).

    A silence (listed as a gap) is an interval between consecutive messages longer than
    `gap_s`, default max(0.1 s, 5 median periods); a topic published in bursts (a teleoperation
    `cmd_vel`) or with a gap has several bursts. Rate, jitter and missing messages are
    measured within bursts: a silence is not counted as missing messages. Times are header
    stamps where the type has a header and they are non-zero, else bag time. TF topics also
    give their frames (`tf`: parent -> child, static or dynamic, rate), to write a map's tf
    section.
    """
    from geohat_data.sources.bags.lowdim import parse_lowdim
    from geohat_data.sources.bags.tf import TF_TYPES, TFRecords

    tf = TFRecords()
    tf_topics: dict[str, set[tuple[str, str]]] = defaultdict(set)
    with open_reader(recording) as reader:
        table = topic_table(reader)
        ros1 = is_ros1(reader)
        headered = {c.topic: has_header(reader, c.msgtype) for c in reader.connections}
        bag_times: dict[str, list[int]] = defaultdict(list)
        stamps: dict[str, list[int]] = defaultdict(list)
        for topic, bag_ns, raw in iter_raw(reader, recording, list(table)):
            bag_times[topic].append(bag_ns)
            msgtype = table[topic][0]
            if msgtype in TF_TYPES:
                msg = parse_lowdim(raw, msgtype, ros1) or reader.deserialize(raw, msgtype)
                # a latched topic (/tf_static) holds static transforms
                tf.message(msg, bag_ns, static=topic.endswith("_static"))
                tf_topics[topic].update(_edge_names(msg))
            if headered.get(topic):
                try:
                    stamps[topic].append(stamp_from_raw(raw, ros1))
                except Exception:  # a too-short message: fall back to bag time
                    stamps[topic].append(0)
        start_ns, end_ns = int(reader.start_time), int(reader.end_time)
    topics = []
    for topic in sorted(table):
        msgtype, n_meta = table[topic]
        bags = np.asarray(bag_times.get(topic, []), dtype=np.int64)
        st = np.asarray(stamps.get(topic, []), dtype=np.int64)
        use_header = st.size == bags.size and st.size > 0 and np.all(st > 0)
        times = np.sort(st if use_header else bags)
        entry: dict[str, Any] = {
            "topic": topic,
            "type": msgtype,
            "count": int(bags.size),
            "count_in_metadata": n_meta,
            "time_source": "header" if use_header else "bag",
        }
        if times.size >= 2:
            diffs = np.diff(times) / NS
            period = float(np.median(diffs))
            threshold = gap_s if gap_s is not None else max(0.1, 5.0 * period)
            big = np.flatnonzero(diffs > threshold)
            within = diffs[diffs <= threshold]
            busy_s = float(within.sum())
            entry.update(
                {
                    # messages per second while the topic is publishing (silences left out)
                    "rate_hz": round(within.size / busy_s, 3) if busy_s > 0 else None,
                    "median_period_ms": round(period * 1000, 3),
                    # messages missing at the median rate within bursts (dropped frames)
                    "missing_estimate": int(
                        np.clip(np.rint(within / period) - 1, 0, None).sum() if period > 0 else 0
                    ),
                    "jitter_ms": round(float(np.std(within)) * 1000, 3) if within.size else None,
                    "bursts": int(big.size + 1),
                    "silent_s": round(float(diffs[big].sum()), 3),
                    "first_s": round((int(times[0]) - start_ns) / NS, 3),
                    "last_s": round((int(times[-1]) - start_ns) / NS, 3),
                    "gap_threshold_s": round(threshold, 3),
                    "gaps": [
                        {
                            "at_s": round((int(times[i]) - start_ns) / NS, 3),
                            "length_s": round(float(diffs[i]), 3),
                        }
                        for i in big
                    ],
                }
            )
            if use_header:
                entry["header_minus_bag_ms"] = round(float(np.median(st - bags)) / 1e6, 3)
        topics.append(entry)
    return {
        "path": str(recording.path),
        "name": recording.name,
        "storage": recording.storage,
        "files": [str(f) for f in recording.paths],
        "start_time_ns": start_ns,
        "duration_s": round(max(0, end_ns - start_ns) / NS, 3),
        "topics": topics,
        "tf": _tf_frames(tf, tf_topics, start_ns),
    }


def _edge_names(msg: Any) -> set[tuple[str, str]]:
    from geohat_data.sources.bags.tf import frame_name

    return {(frame_name(t.header.frame_id), frame_name(t.child_frame_id)) for t in msg.transforms}


def _tf_frames(tf: Any, tf_topics: dict[str, set[tuple[str, str]]], start_ns: int) -> list[dict]:
    """Every TF edge of the recording: parent, child, topic, static, messages, rate (header
    stamps), first and last stamp (s from the start)."""
    out = []
    for topic, edges in sorted(tf_topics.items()):
        for parent, child in sorted(edges):
            row: dict[str, Any] = {"parent": parent, "child": child, "topic": topic}
            s = tf.dynamic.get((parent, child))
            if (parent, child) in tf.static or s is None:
                out.append({**row, "static": True})
                continue
            t = np.sort(np.asarray(s.stamps, dtype=np.int64))
            period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
            out.append(
                {
                    **row,
                    "static": False,
                    "messages": int(t.size),
                    "rate_hz": round(NS / period, 3) if period > 0 else None,
                    "first_s": round((int(t[0]) - start_ns) / NS, 3),
                    "last_s": round((int(t[-1]) - start_ns) / NS, 3),
                }
            )
    return out


def format_inspect(info: dict[str, Any]) -> str:
    """A table of `inspect_recording`'s result for the terminal."""
    lines = [
        f"{info['path']} ({info['storage']}), {info['duration_s']} s, {len(info['topics'])} topics"
    ]
    width = max([len(t["topic"]) for t in info["topics"]] + [5])
    lines.append(
        f"  {'topic':<{width}}  {'type':<34} {'count':>6} {'rate Hz':>8} {'jitter ms':>9} "
        f"{'missing':>7} {'clock':>6}  bursts and silences"
    )
    for t in info["topics"]:
        rate = t.get("rate_hz")
        gaps = t.get("gaps", [])
        longest = max(gaps, key=lambda g: g["length_s"]) if gaps else None
        gap_text = (
            f"{t['bursts']} bursts, {len(gaps)} silence{'s' if len(gaps) > 1 else ''} > "
            f"{t['gap_threshold_s']} s ({t['silent_s']} s in all, longest "
            f"{longest['length_s']} s at {longest['at_s']} s)"
            if longest
            else "-"
        )
        count = str(t["count"])
        if t["count"] != t["count_in_metadata"]:
            count += f" (metadata {t['count_in_metadata']})"
        lines.append(
            f"  {t['topic']:<{width}}  {str(t['type']):<34} {count:>6} "
            f"{f'{rate:.2f}' if rate else '-':>8} {_or_dash(t.get('jitter_ms')):>9} "
            f"{_or_dash(t.get('missing_estimate')):>7} {t['time_source']:>6}  {gap_text}"
        )
    if info.get("tf"):
        lines.append("  TF frames (parent -> child):")
        for e in info["tf"]:
            what = (
                "static"
                if e["static"]
                else f"dynamic, {_or_dash(e['rate_hz'])} Hz, {e['messages']} stamps "
                f"{e['first_s']}..{e['last_s']} s"
            )
            lines.append(f"    {e['parent']} -> {e['child']}  ({e['topic']}, {what})")
    return "\n".join(lines)


def _or_dash(value: Any) -> str:
    return "-" if value is None else str(value)
