"""The converter's own raw readers (ROS1 memory map, sqlite3 query, uncompressed MCAP memory map)
yield exactly the messages, times and order rosbags' AnyReader yields, for every storage and
compression a recording can have; what they do not handle falls back to rosbags."""

from __future__ import annotations

from pathlib import Path

import pytest

from geohat_data.sources.bags import reader as bag_reader
from geohat_data.sources.bags.reader import LazyBlob, find_recordings, iter_raw, open_reader
from tests.helpers.bags import write_bag

CASES = [
    ("ros1", None, 1, "_ros1_messages"),
    ("ros1", "lz4", 1, "_ros1_messages"),
    ("ros1", "bz2", 1, "_ros1_messages"),
    ("ros1", None, 3, "_ros1_messages"),  # split bag: parts merged by time
    ("sqlite3", None, 1, "_sqlite_messages"),
    ("sqlite3", "file", 1, "_sqlite_messages"),  # rosbags decompresses the file first
    ("sqlite3", "message", 1, None),
    ("mcap", None, 1, "_mcap_messages"),
    ("mcap", "storage", 1, None),  # zstd chunks
]


@pytest.mark.parametrize(("fmt", "compression", "parts", "fast"), CASES)
def test_raw_messages_equal_rosbags(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    fmt: str,
    compression: str | None,
    parts: int,
    fast: str | None,
) -> None:
    name = "rec.bag" if fmt == "ros1" else "rec"
    write_bag(
        tmp_path / name,
        fmt=fmt,
        duration_s=1.5,
        compression=compression,
        split_parts=parts,
        width=64,
        height=48,
    )
    (rec,), problems = find_recordings([tmp_path])
    assert not problems
    used = []
    for fn in ("_ros1_messages", "_sqlite_messages", "_mcap_messages"):
        real = getattr(bag_reader, fn)
        monkeypatch.setattr(
            bag_reader, fn, lambda *a, _real=real, _fn=fn: used.append(_fn) or _real(*a)
        )
    with open_reader(rec) as reader:
        topics = sorted(reader.topics)
        images = [t for t in topics if "image" in t]
        raws = list(iter_raw(reader, rec, topics, lazy=images))
        lazy = [raw for _, _, raw in raws if isinstance(raw, LazyBlob)]
        # Lazy messages keep their header bytes at hand and load whole, even after the query.
        got = [
            (t, ns, raw.load() if isinstance(raw, LazyBlob) else bytes(raw)) for t, ns, raw in raws
        ]
        assert all(blob.head == blob.load()[: len(blob.head)] for blob in lazy)
        want = [
            (c.topic, ns, bytes(raw))
            for c, ns, raw in reader.messages(connections=list(reader.connections))
        ]
    assert used == ([fast] if fast else [])
    assert bool(lazy) == (fast == "_sqlite_messages")
    assert len(got) == len(want) > 100
    assert got == want


def test_truncated_uncompressed_mcap_is_a_read_error(tmp_path: Path) -> None:
    write_bag(tmp_path / "rec", fmt="mcap", duration_s=1.5, width=64, height=48)
    (rec,), _ = find_recordings([tmp_path])
    with open_reader(rec) as reader:
        storage = reader.connections[0].owner.storages[0]
        # A chunk index that points past the data, as in a file cut after its summary was read.
        info = storage.chunks[-1]
        storage.chunks[-1] = info._replace(compressed_size=info.compressed_size + 10**9)
        with pytest.raises(bag_reader.BagError, match="reading failed.*cut short"):
            list(iter_raw(reader, rec, sorted(reader.topics)))
