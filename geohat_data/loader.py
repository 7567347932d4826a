"""The training loader: whole batches from `GeoHATDataset.get_batch`, built in this process or
in worker processes that write them into preallocated shared-memory batch slots.

Why slots: a ~32 MB batch (two cameras' crops) handed from a DataLoader worker costs more than
building it. torch allocates fresh shared memory for every batch in the worker (page faults,
zeroing), sends one file descriptor per tensor through a socket, and the main process maps and
faults the pages again: measured here, that alone capped a 2-worker DataLoader below its own
in-process speed (bench/bench_loader.py, "transport floor"). Here the main process creates one
shared file of `num_slots` batch slots before the workers start; every process maps it once and
its pages stay resident, a worker writes a batch into the slot it is told to
(`get_batch(..., out=slot)`), and only (sequence number, error) travels back through a pipe.
The main process hands the batch out as tensors viewing the slot; the slot is reused once every
tensor (and every view of one) of that batch is gone. At most `held_batches` batches are out as
views at a time; beyond that a batch is handed out as a copy, so a caller that keeps batches
(a list of them, say) gets correct data, only slower.

Determinism: a batch is `get_batch(indices, epoch)` of the sampler's (epoch, indices), in the
sampler's order, whichever process builds it: the same with any number of workers.
"""

from __future__ import annotations

import collections
import contextlib
import math
import mmap
import multiprocessing as mp
import os
import select
import signal
import struct
import tempfile
import threading
import traceback
import weakref
from collections.abc import Iterator
from multiprocessing.connection import wait
from typing import Any

import numpy as np
import torch

__all__ = ["BatchRing", "GeoHATLoader"]

_PAGE = mmap.PAGESIZE
_ALIGN = 64
# madvise(MADV_POPULATE_WRITE) (Linux >= 5.14): fault a mapping's pages in with one call.
_MADV_POPULATE_WRITE = getattr(mmap, "MADV_POPULATE_WRITE", 23)
# Batches the main process may have built ahead of its turn while it waited for the workers.
_LOCAL_AHEAD = 1

Layout = dict[str, Any]  # nested {key: (shape, torch dtype)} as GeoHATDataset.batch_layout


def _flatten(layout: Layout, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    out = []
    for k, v in layout.items():
        if isinstance(v, dict):
            out.extend(_flatten(v, (*prefix, k)))
        else:
            out.append(((*prefix, k), v))
    return out


def _nest(items: list[tuple[tuple[str, ...], Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path, value in items:
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = value
    return out


def _tree_map(fn: Any, tree: dict[str, Any]) -> dict[str, Any]:
    return {k: _tree_map(fn, v) if isinstance(v, dict) else fn(v) for k, v in tree.items()}


def _round_up(n: int, to: int) -> int:
    return -(-n // to) * to


class BatchRing:
    """`num_slots` batch slots of one layout in one shared file, mapped by every process.

    The file is a memfd (Linux; no /dev/shm size limit applies) or an unlinked-on-close
    temporary file elsewhere. Forked workers inherit the mapping; spawned ones re-open the file
    (`/proc/<pid>/fd/<fd>` of the creating process, or its path) when unpickled.
    """

    def __init__(self, layout: Layout, num_slots: int) -> None:
        if num_slots < 1:
            raise ValueError(f"num_slots must be >= 1, got {num_slots}")
        self.layout = layout
        self.num_slots = int(num_slots)
        # (path, shape, numpy dtype, offset, bytes) of each tensor of a slot
        self._entries: list[tuple[tuple[str, ...], tuple[int, ...], Any, int, int]] = []
        pos = 0
        for path, (shape, dtype) in _flatten(layout):
            pos = _round_up(pos, _ALIGN)
            np_dtype = np.dtype(_NUMPY_DTYPE[dtype])
            nbytes = math.prod(shape) * np_dtype.itemsize
            self._entries.append((path, tuple(shape), np_dtype, pos, nbytes))
            pos += nbytes
        self.slot_bytes = _round_up(max(pos, 1), _PAGE)
        size = self.slot_bytes * self.num_slots
        self._tmp: Any = None
        if hasattr(os, "memfd_create"):
            self._fd = os.memfd_create("geohat-batches", os.MFD_CLOEXEC)
            self._attach_path = f"/proc/{os.getpid()}/fd/{self._fd}"
        else:  # pragma: no cover - non-Linux
            self._tmp = tempfile.NamedTemporaryFile(prefix="geohat-batches-")  # noqa: SIM115
            self._fd = self._tmp.fileno()
            self._attach_path = self._tmp.name
        os.ftruncate(self._fd, size)
        self._owner = True
        self._map(size)
        self._lock = threading.Lock()
        self._free = collections.deque(range(self.num_slots))
        self._leased = 0

    def _map(self, size: int) -> None:
        self._mm = mmap.mmap(self._fd, size)
        self._buf = np.frombuffer(self._mm, dtype=np.uint8)
        self.populate()

    def populate(self) -> None:
        """Fault every page of the mapping in now (once per process), not batch by batch."""
        try:
            self._mm.madvise(_MADV_POPULATE_WRITE)
        except (OSError, AttributeError, ValueError):
            self._buf[::_PAGE] = 0  # one write per page; the pages hold nothing yet

    # ------------------------------------------------------------------ pickling (spawn)
    def __getstate__(self) -> dict[str, Any]:
        return {
            "layout": self.layout,
            "num_slots": self.num_slots,
            "entries": self._entries,
            "slot_bytes": self.slot_bytes,
            "attach_path": self._attach_path,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.layout = state["layout"]
        self.num_slots = state["num_slots"]
        self._entries = state["entries"]
        self.slot_bytes = state["slot_bytes"]
        self._attach_path = state["attach_path"]
        self._tmp = None
        self._owner = False
        self._fd = os.open(self._attach_path, os.O_RDWR)
        self._map(self.slot_bytes * self.num_slots)
        self._lock = threading.Lock()
        self._free = collections.deque()
        self._leased = 0

    # ------------------------------------------------------------------ views
    def _views(self, base: np.ndarray, n: int | None) -> dict[str, Any]:
        items = []
        for path, shape, dtype, off, nbytes in self._entries:
            a = base[off : off + nbytes].view(dtype).reshape(shape)
            items.append((path, torch.from_numpy(a if n is None else a[:n])))
        return _nest(items)

    def views(self, slot: int, n: int | None = None) -> dict[str, Any]:
        """Tensors over slot `slot` (the first `n` rows of each), for a worker to fill."""
        lo = slot * self.slot_bytes
        return self._views(self._buf[lo : lo + self.slot_bytes], n)

    def lease(self, slot: int, n: int) -> dict[str, Any]:
        """Tensors over an acquired slot's first `n` rows; the slot is released when the last
        of them (or of any view or numpy array made from them) is gone."""
        lo = slot * self.slot_bytes
        # An array of its own over the slot: every tensor below keeps it alive (numpy does not
        # collapse a view's base past an array whose base is not an array), so its finalizer
        # runs when the last view dies.
        owner = np.frombuffer(self._mm, dtype=np.uint8, count=self.slot_bytes, offset=lo)
        fin = weakref.finalize(owner, self._release_leased, slot)
        fin.atexit = False
        with self._lock:
            self._leased += 1
        return self._views(owner, n)

    # ------------------------------------------------------------------ slot accounting
    def acquire(self) -> int:
        """A free slot: the one released last (its pages are the likeliest still cached)."""
        with self._lock:
            if not self._free:
                raise RuntimeError("BatchRing: no free slot (a loader bug: slots are counted)")
            return self._free.pop()

    def release(self, slot: int) -> None:
        with self._lock:
            self._free.append(slot)

    def _release_leased(self, slot: int) -> None:
        with self._lock:
            self._leased -= 1
            self._free.append(slot)

    @property
    def leased(self) -> int:
        """Slots handed out and still referenced."""
        return self._leased

    @property
    def free(self) -> int:
        return len(self._free)


_NUMPY_DTYPE = {
    torch.uint8: np.uint8,
    torch.bool: np.bool_,
    torch.float32: np.float32,
    torch.float64: np.float64,
    torch.int64: np.int64,
    torch.int32: np.int32,
    torch.int16: np.int16,
}


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity: taskset, cgroups, SLURM)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        return os.cpu_count() or 1


# ------------------------------------------------------------------------------ workers
_TASK = struct.Struct("<qqq")  # seq, epoch, slot; then the indices as int64
_RESULT = struct.Struct("<q")  # seq; then an error traceback (utf-8), empty when it worked


def _worker_loop(dataset: Any, ring: BatchRing, conn: Any) -> None:
    # A forked worker inherits the parent's Python signal handlers. Lightning's SIGTERM handler
    # only records the signal, so a worker that kept it would survive multiprocessing's
    # terminate() at exit and the parent would wait on it for ever.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        torch.set_num_threads(1)
        ring.populate()
        while True:
            try:
                msg = conn.recv_bytes()
            except EOFError:  # the main process is gone
                return
            if not msg:
                return
            seq, epoch, slot = _TASK.unpack_from(msg)
            indices = np.frombuffer(msg, dtype=np.int64, offset=_TASK.size)
            try:
                dataset.get_batch(indices, epoch=epoch, out=ring.views(slot))
                conn.send_bytes(_RESULT.pack(seq))
            except Exception:  # reported to the main process, which raises it
                conn.send_bytes(_RESULT.pack(seq) + traceback.format_exc().encode())
    except KeyboardInterrupt:
        return


class _Pool:
    """`num_workers` processes that fill ring slots; tasks are (seq, epoch, indices, slot)."""

    def __init__(self, dataset: Any, ring: BatchRing, num_workers: int, context: Any) -> None:
        ctx = mp.get_context(context) if isinstance(context, str) or context is None else context
        self.conns, self.procs = [], []
        try:
            for _ in range(num_workers):
                parent, child = ctx.Pipe(duplex=True)
                p = ctx.Process(target=_worker_loop, args=(dataset, ring, child), daemon=True)
                p.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(p)
        except BaseException:
            self.close()
            raise
        self.load = [0] * num_workers
        self.owner: dict[int, int] = {}  # seq -> worker
        self._poll = select.poll() if hasattr(select, "poll") else None
        self._by_fd = {}
        for w, conn in enumerate(self.conns):
            self._by_fd[conn.fileno()] = w
            if self._poll is not None:
                self._poll.register(conn.fileno(), select.POLLIN)

    def submit(self, seq: int, epoch: int, indices: np.ndarray, slot: int) -> None:
        w = min(range(len(self.conns)), key=self.load.__getitem__)
        self.conns[w].send_bytes(_TASK.pack(seq, epoch, slot) + indices.tobytes())
        self.load[w] += 1
        self.owner[seq] = w

    def _ready(self, timeout: float) -> list[int]:
        if self._poll is None:  # pragma: no cover - no poll(2)
            return [self.conns.index(c) for c in wait(self.conns, timeout=timeout)]
        return [self._by_fd[fd] for fd, _ in self._poll.poll(int(timeout * 1000))]

    def _dead(self, w: int) -> RuntimeError:
        p = self.procs[w]
        p.join(timeout=1.0)
        return RuntimeError(
            f"GeoHATLoader: worker {w} (pid {p.pid}) exited unexpectedly (exit code {p.exitcode})"
        )

    def results(self, block: bool = True) -> list[tuple[int, str | None]]:
        """Finished tasks' (seq, error traceback or None): at least one if `block`, else those
        ready now; raises if a worker died."""
        while True:
            out = []
            for w in self._ready(5.0 if block else 0.0):
                try:
                    msg = self.conns[w].recv_bytes()
                except EOFError:
                    raise self._dead(w) from None
                (seq,) = _RESULT.unpack_from(msg)
                err = msg[_RESULT.size :].decode() or None
                self.load[self.owner.pop(seq)] -= 1
                out.append((seq, err))
            if out or not block:
                return out
            for w, p in enumerate(self.procs):
                if not p.is_alive():
                    raise self._dead(w)

    def close(self) -> None:
        for conn in self.conns:
            with contextlib.suppress(OSError, ValueError):
                conn.send_bytes(b"")
        for p in self.procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=1.0)
        for conn in self.conns:
            conn.close()
        self.conns, self.procs = [], []


def _pin(tree: dict[str, Any]) -> dict[str, Any]:
    return _tree_map(lambda t: t.pin_memory(), tree)


def _clone(tree: dict[str, Any]) -> dict[str, Any]:
    return _tree_map(lambda t: t.clone(), tree)


class GeoHATLoader:
    """Iterates `dataset.get_batch(indices, epoch)` over a batch sampler's (epoch, indices).

    num_workers 0 builds batches in this process; n > 0 in n worker processes writing into a
    shared `BatchRing` (module docstring). `sampler` must yield (epoch, index array) and have a
    `batch_size` (the largest batch); it is exposed as `.sampler` (Lightning calls its
    `set_epoch`). persistent_workers: keep the worker processes between passes (else they are
    started for each pass and stopped at its end). prefetch_factor: batches in flight per
    worker. held_batches: batches handed out as slot views at a time (more are copies).
    pin_memory: hand out page-locked copies (CUDA only; the slot is reused at once).
    main_builds: whether this process builds the next batch itself (into a slot too) when it
    would otherwise wait for a worker, at most one ahead of its turn; None: when it has a CPU
    the workers leave free (num_workers < usable CPUs), so one worker is not slower than none.
    """

    def __init__(
        self,
        dataset: Any,
        sampler: Any,
        *,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = False,
        prefetch_factor: int | None = None,
        multiprocessing_context: Any = None,
        held_batches: int = 4,
        main_builds: bool | None = None,
    ) -> None:
        if num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {num_workers}")
        self.dataset = dataset
        self.sampler = sampler
        # `sampler` yields whole batches: in DataLoader's terms it is the batch sampler (Lightning
        # reads `batch_sampler` to tell whether a validation loader shuffles).
        self.batch_sampler = sampler
        self.batch_size = int(sampler.batch_size)
        self.num_workers = int(num_workers)
        self.pin_memory = bool(pin_memory) and torch.cuda.is_available()
        self.persistent_workers = bool(persistent_workers)
        self.prefetch_factor = 2 if prefetch_factor is None else int(prefetch_factor)
        if self.prefetch_factor < 1:
            raise ValueError(f"prefetch_factor must be >= 1, got {prefetch_factor}")
        self.multiprocessing_context = multiprocessing_context
        self.held_batches = int(held_batches)
        self.main_builds = main_builds
        self._ring: BatchRing | None = None
        self._local_ring: BatchRing | None = None
        self._pool: _Pool | None = None
        self._active: Any = None

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        self._end_pass()  # one pass at a time: a new pass ends the previous one
        it = self._iter_workers() if self.num_workers > 0 else self._iter_local()
        self._active = weakref.ref(it)  # not a strong one: a dropped pass ends at once
        return it

    def _end_pass(self) -> None:
        it = self._active() if self._active is not None else None
        self._active = None
        if it is not None:
            it.close()

    # ---------------------------------------------------------------------- in process
    def _iter_local(self) -> Iterator[dict[str, Any]]:
        # The same slots in process: batches written into memory that stays mapped and faulted
        # in (a fresh ~30-50 MB batch a step costs page faults: glibc maps and unmaps blocks
        # that large); once held_batches are out, fresh tensors.
        if self._local_ring is None and not self.pin_memory and self.held_batches > 0:
            layout = self.dataset.batch_layout(self.batch_size)
            self._local_ring = BatchRing(layout, self.held_batches)
        ring = self._local_ring
        for epoch, indices in self.sampler:
            n = len(indices)
            if n > self.batch_size:
                raise ValueError(
                    f"sampler yielded {n} indices, more than its batch_size {self.batch_size}"
                )
            if ring is None or ring.leased >= self.held_batches:
                batch = self.dataset.get_batch(indices, epoch=epoch)
                yield _pin(batch) if self.pin_memory else batch
                continue
            slot = ring.acquire()
            try:
                self.dataset.get_batch(indices, epoch=epoch, out=ring.views(slot))
            except BaseException:
                ring.release(slot)
                raise
            yield ring.lease(slot, n)

    # ---------------------------------------------------------------------- workers
    def _ensure_pool(self) -> tuple[BatchRing, _Pool]:
        if self._ring is None:
            depth = self.num_workers * self.prefetch_factor
            layout = self.dataset.batch_layout(self.batch_size)
            self._ring = BatchRing(layout, depth + _LOCAL_AHEAD + self.held_batches)
        if self._pool is None:
            self._pool = _Pool(
                self.dataset, self._ring, self.num_workers, self.multiprocessing_context
            )
        return self._ring, self._pool

    def _hand_out(self, ring: BatchRing, slot: int, n: int) -> dict[str, Any]:
        if self.pin_memory:
            batch = _pin(ring.views(slot, n))
            ring.release(slot)
            return batch
        if ring.leased >= self.held_batches:
            batch = _clone(ring.views(slot, n))
            ring.release(slot)
            return batch
        return ring.lease(slot, n)

    def _iter_workers(self) -> Iterator[dict[str, Any]]:
        ring, pool = self._ensure_pool()
        depth = self.num_workers * self.prefetch_factor
        batches = iter(self.sampler)
        pending: dict[int, tuple[int, int]] = {}  # seq -> (slot, n): not handed out yet
        done: dict[int, str | None] = {}  # seq -> error (None: the slot holds the batch)
        sent = got = 0
        exhausted = False

        def take() -> tuple[int, np.ndarray] | None:
            nonlocal exhausted
            if exhausted:
                return None
            try:
                epoch, indices = next(batches)
            except StopIteration:
                exhausted = True
                return None
            indices = np.asarray(indices, dtype=np.int64).reshape(-1)
            if len(indices) > self.batch_size:
                raise ValueError(
                    f"sampler yielded {len(indices)} indices, more than its batch_size "
                    f"{self.batch_size}"
                )
            return int(epoch), indices

        help_out = self._main_builds()
        local: set[int] = set()  # seqs built here, waiting for their turn
        try:
            while True:
                while len(pending) - len(local) < depth:
                    item = take()
                    if item is None:
                        break
                    slot = ring.acquire()
                    pending[sent] = (slot, len(item[1]))
                    pool.submit(sent, item[0], item[1], slot)
                    sent += 1
                if got == sent:
                    return
                while got not in done:
                    ready = pool.results(block=not help_out or len(local) >= _LOCAL_AHEAD)
                    if ready:
                        done.update(ready)
                        continue
                    # Nothing ready and a CPU to spare: build the next batch here rather than
                    # wait (the workers keep theirs), so one worker is not slower than none.
                    item = take()
                    if item is None:
                        help_out = False
                        continue
                    slot = ring.acquire()
                    try:
                        self.dataset.get_batch(item[1], epoch=item[0], out=ring.views(slot))
                    except BaseException:
                        ring.release(slot)
                        raise
                    pending[sent] = (slot, len(item[1]))
                    done[sent] = None
                    local.add(sent)
                    sent += 1
                err = done.pop(got)
                slot, n = pending.pop(got)
                local.discard(got)
                got += 1
                if err is not None:
                    ring.release(slot)
                    raise RuntimeError(f"GeoHATLoader worker failed:\n{err}")
                yield self._hand_out(ring, slot, n)
        finally:
            self._finish_pass(ring, pool, pending, done)

    def _finish_pass(
        self, ring: BatchRing, pool: _Pool, pending: dict[int, tuple[int, int]], done: dict
    ) -> None:
        """Wait for the tasks still in flight (their slots are being written), free their
        slots; stop the workers unless they persist."""
        try:
            while any(seq not in done for seq in pending):
                done.update(pool.results())
        except RuntimeError:  # a dead worker: its slots are abandoned with the pool
            self._close_pool()
            self._ring = None  # workers of a new pool must not share slots with stragglers
            return
        for slot, _ in pending.values():
            ring.release(slot)
        pending.clear()
        if not self.persistent_workers:
            self._close_pool()

    def _main_builds(self) -> bool:
        """Whether this process builds batches itself while it waits for the workers."""
        if self.main_builds is not None:
            return bool(self.main_builds)
        return self.num_workers < usable_cpus()

    def _close_pool(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def close(self) -> None:
        """End the current pass and stop the workers."""
        self._end_pass()
        self._close_pool()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
