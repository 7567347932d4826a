"""The converter's own raw readers (ROS1 memory map, sqlite3 query, MCAP memory map, each with
its compressed variants decompressed in place) yield exactly the messages, times, bytes and
order rosbags' AnyReader yields, for every storage and compression a recorder writes; the path
taken is the fast one; what they do not handle falls back to rosbags, equally exact."""

from __future__ import annotations

from pathlib import Path

import pytest

from geohat_data.sources.bags import reader as bag_reader
from geohat_data.sources.bags.reader import (
    LazyBlob,
    find_recordings,
    iter_raw,
    open_reader,
    raw_plan,
)
from tests.helpers.bags import write_bag

# (format, compression as the helper writes it, parts, reader used, its compression label)
CASES = [
    ("ros1", None, 1, "ros1", "none"),
    ("ros1", "lz4", 1, "ros1", "lz4 chunks"),
    ("ros1", "bz2", 1, "ros1", "bz2 chunks"),
    ("ros1", None, 3, "ros1", "none"),  # split bag: parts merged by time
    ("ros1", "lz4", 2, "ros1", "lz4 chunks"),
    ("sqlite3", None, 1, "sqlite3", "none"),
    ("sqlite3", "message", 1, "sqlite3", "zstd messages"),
    ("sqlite3", "file", 1, "sqlite3", "zstd file"),  # decompressed when the bag is opened
    ("mcap", None, 1, "mcap", "none"),
    ("mcap", "storage", 1, "mcap", "zstd chunks"),
    ("mcap", "lz4", 1, "mcap", "lz4 chunks"),
    ("mcap", "message", 1, "mcap", "zstd messages"),
    ("mcap", "file", 1, "mcap", "zstd file"),
]


def _write(tmp_path: Path, fmt: str, compression: str | None, parts: int = 1) -> object:
    write_bag(
        tmp_path / ("rec.bag" if fmt == "ros1" else "rec"),
        fmt=fmt,
        duration_s=1.5,
        compression=compression,
        split_parts=parts,
        width=64,
        height=48,
    )
    (rec,), problems = find_recordings([tmp_path])
    assert not problems
    return rec


def _read_both(rec: object) -> tuple[object, list, list, list]:
    """(plan, our messages with lazy ones loaded, the lazy blobs, rosbags' messages)."""
    with open_reader(rec) as reader:
        topics = sorted(reader.topics)
        images = [t for t in topics if "image" in t]
        plan = raw_plan(reader, list(reader.connections))
        raws = list(iter_raw(reader, rec, topics, lazy=images))
        lazy = [raw for _, _, raw in raws if isinstance(raw, LazyBlob)]
        # Lazy messages keep their header bytes at hand and load whole, even after the query.
        got = [
            (t, ns, raw.load() if isinstance(raw, LazyBlob) else bytes(raw)) for t, ns, raw in raws
        ]
        assert all(blob.head == blob.load()[: len(blob.head)] for blob in lazy)
        assert all(len(blob.head) == LazyBlob.HEAD_BYTES for blob in lazy)
        want = [
            (c.topic, ns, bytes(raw))
            for c, ns, raw in reader.messages(connections=list(reader.connections))
        ]
    return plan, got, lazy, want


@pytest.mark.parametrize(("fmt", "compression", "parts", "path", "label"), CASES)
def test_raw_messages_equal_rosbags(
    tmp_path: Path, fmt: str, compression: str | None, parts: int, path: str, label: str
) -> None:
    rec = _write(tmp_path, fmt, compression, parts)
    plan, got, lazy, want = _read_both(rec)
    assert (plan.reader, plan.compression, plan.why) == (path, label, "")
    assert plan.fast
    # Image messages come lazily where reading or decompressing them whole costs: sqlite3 rows
    # and per-message compression; chunks hand out views of the (decompressed) chunk.
    assert bool(lazy) == (fmt == "sqlite3" or compression == "message")
    assert len(got) == len(want) > 100
    assert got == want


def test_lazy_compressed_messages_decompress_only_their_head(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A per-message-compressed frame the grid skips costs its first zstd block, not all of it."""
    rec = _write(tmp_path, "sqlite3", "message")
    decompress, head = bag_reader.MESSAGE_DECOMPRESSORS["zstd"]
    whole = []
    monkeypatch.setitem(
        bag_reader.MESSAGE_DECOMPRESSORS,
        "zstd",
        (lambda data, size=None: whole.append(len(data)) or decompress(data, size), head),
    )
    with open_reader(rec) as reader:
        topics = sorted(reader.topics)
        images = [t for t in topics if "image" in t]
        raws = list(iter_raw(reader, rec, topics, lazy=images))
    n_lazy = sum(isinstance(raw, LazyBlob) for _, _, raw in raws)
    assert n_lazy == sum(t in images for t, _, _ in raws) > 0
    assert len(whole) == len(raws) - n_lazy


@pytest.mark.parametrize(
    ("fmt", "compression", "table", "codec", "why"),
    [
        ("mcap", "storage", "CHUNK_DECOMPRESSORS", "zstd", "no decompressor for zstd chunks"),
        ("mcap", "lz4", "CHUNK_DECOMPRESSORS", "lz4", "no decompressor for lz4 chunks"),
        ("ros1", "bz2", "CHUNK_DECOMPRESSORS", "bz2", "no decompressor for bz2 chunks"),
        (
            "sqlite3",
            "message",
            "MESSAGE_DECOMPRESSORS",
            "zstd",
            "no decompressor for zstd-compressed messages",
        ),
    ],
)
def test_unhandled_compression_falls_back_to_rosbags(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    fmt: str,
    compression: str,
    table: str,
    codec: str,
    why: str,
) -> None:
    """A codec the fast readers lack (its module not installed) is read by rosbags, exactly."""
    rec = _write(tmp_path, fmt, compression)
    monkeypatch.delitem(getattr(bag_reader, table), codec)
    plan, got, lazy, want = _read_both(rec)
    assert (plan.reader, plan.why) == ("rosbags", why)
    assert codec in plan.compression
    assert not lazy
    assert got == want and len(got) > 100


def test_unindexed_mcap_falls_back_to_rosbags(tmp_path: Path) -> None:
    rec = _write(tmp_path, "mcap", "storage")
    with open_reader(rec) as reader:
        for storage in reader.connections[0].owner.storages:
            storage.chunks = []  # as for a file without a summary section
        plan = raw_plan(reader, list(reader.connections))
        assert (plan.reader, plan.why) == ("rosbags", "an MCAP file without a chunk index")


@pytest.mark.parametrize("compression", [None, "storage", "lz4"])
def test_truncated_mcap_chunk_is_a_read_error(tmp_path: Path, compression: str | None) -> None:
    rec = _write(tmp_path, "mcap", compression)
    with open_reader(rec) as reader:
        storage = reader.connections[0].owner.storages[0]
        # A chunk index that points past the data, as in a file cut after its summary was read.
        info = storage.chunks[-1]
        storage.chunks[-1] = info._replace(compressed_size=info.compressed_size + 10**9)
        with pytest.raises(bag_reader.BagError, match="reading failed.*cut short"):
            list(iter_raw(reader, rec, sorted(reader.topics)))


def test_corrupt_compressed_chunk_is_a_read_error(tmp_path: Path) -> None:
    rec = _write(tmp_path, "ros1", "lz4")
    data = bytearray(rec.path.read_bytes())
    with open_reader(rec) as reader:
        chunk = next(iter(reader.connections[0].owner.chunks.values()))
    data[chunk.datapos + 20 : chunk.datapos + 200] = b"\xff" * 180
    rec.path.write_bytes(bytes(data))
    with open_reader(rec) as reader, pytest.raises(bag_reader.BagError, match="reading failed"):
        list(iter_raw(reader, rec, sorted(reader.topics)))
