"""One writer per store: an advisory `flock` on `.<store name>.lock` beside the store (outside
it, where zarr never looks, and where it already exists before the store is created in a
temporary sibling and renamed into place), naming its holder.

The kernel drops a `flock` when its process dies (even by SIGKILL), so a lock left by a dead
writer is recovered by simply taking it again; the file's text only tells a second writer who
holds it. The file is never deleted: deleting it would let two writers lock two different inodes.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path

# Where earlier writers kept the lock: inside the store (zarr lists it as an unknown file).
# The next writer removes it.
LEGACY_LOCK_NAME = ".writer.lock"


def lock_path(store_path: str | Path) -> Path:
    """The lock file of the store at `store_path`: `.<name>.lock` in its parent folder."""
    store = Path(store_path).absolute()
    return store.parent / f".{store.name}.lock"


class StoreLockedError(RuntimeError):
    """Another live process holds the store's writer lock."""


class StoreLock:
    """Exclusive writer lock of a store directory (a context manager)."""

    def __init__(self, store_path: str | Path) -> None:
        self.store = Path(store_path)
        self.path = lock_path(store_path)
        self._fd: int | None = None

    def acquire(self) -> StoreLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._read_holder(fd)
            os.close(fd)
            raise StoreLockedError(
                f"{self.store} is being written by {holder}; only one writer may hold a "
                f"store: wait for it to finish or stop it (the lock frees itself when it exits)"
            ) from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(sys.argv)[:300],
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        return self

    @staticmethod
    def _read_holder(fd: int) -> str:
        try:
            info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        except (OSError, ValueError):
            return "another process (holder unknown)"
        if not info:
            return "another process (holder unknown)"
        return (
            f"pid {info.get('pid')} on {info.get('host')} since {info.get('since')} "
            f"(`{info.get('command', '?')}`)"
        )

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
            finally:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
