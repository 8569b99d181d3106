"""Shared-memory exchange between the real-time core and its companion: no lock is ever shared.

One shared-memory segment holds every part, laid out once from plain sizes
(`Layout`), with numpy views on both sides:

  Seqlock     one writer, any reader: the latest mocap frame, the telemetry block. The writer
              makes the sequence odd, writes, makes it even; a reader copies and keeps the
              copy only if it saw the same even sequence before and after.
  MsgRing     single producer, single consumer: fixed-size slots of bytes (pickled command
              envelopes to the core; replies and events from it).
  RecordRing  single producer, single consumer: the preallocated cycle-record ring the
              companion drains into the MCAP recorder.
  scalars     int64 cells with one writer each (heartbeats, counters, stop request).

Each counter or cell has exactly one writing process; an aligned 8-byte store is atomic on
every platform the daemon runs on, and x86's ordered stores keep "data, then the counter"
visible in that order. On weakly ordered CPUs the numpy copies would need fences (not built).
"""

from __future__ import annotations

import mmap
import os
import secrets
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ALIGN = 64  # each part on its own cache line
SHM_DIR = Path("/dev/shm")


@dataclass
class Layout:
    """Named arrays in one buffer: `add` reserves, `views(buf)` maps them."""

    parts: dict[str, tuple[int, tuple[int, ...], np.dtype]] = field(default_factory=dict)
    spans: dict[str, tuple[str, str]] = field(default_factory=dict)
    size: int = 0

    def add(self, name: str, shape: tuple[int, ...] | int, dtype) -> None:
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        dt = np.dtype(dtype)
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        self.parts[name] = (self.size, shape, dt)
        self.size += (n + ALIGN - 1) // ALIGN * ALIGN

    def span(self, name: str, first: str, last: str) -> None:
        """`name`: the bytes from part `first` to the end of part `last` (one copy for all)."""
        self.spans[name] = (first, last)

    def views(self, buf) -> dict[str, np.ndarray]:
        out = {}
        for name, (off, shape, dt) in self.parts.items():
            count = int(np.prod(shape, dtype=np.int64))
            out[name] = np.frombuffer(buf, dt, count, off).reshape(shape)
        for name, (first, last) in self.spans.items():
            start = self.parts[first][0]
            end = self.parts[last][0] + out[last].nbytes
            out[name] = np.frombuffer(buf, np.uint8, end - start, start)
        return out


class Segment:
    """A created (companion) or attached (core) shared-memory file and its views.

    A plain file in /dev/shm mapped with mmap rather than `multiprocessing.shared_memory`:
    the mapping stays valid while any numpy view of it lives (nothing to close in the right
    order), no resource-tracker process is involved, and the companion unlinks the file as
    soon as the core has attached (`unlink`), so a killed daemon leaves nothing behind.
    """

    def __init__(self, layout: Layout, name: str | None = None) -> None:
        self.layout = layout
        self.owner = name is None
        size = max(layout.size, 1)
        if self.owner:
            name = f"softarmd-{os.getpid()}-{secrets.token_hex(4)}"
            fd = os.open(SHM_DIR / name, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            try:
                os.ftruncate(fd, size)  # a sparse file: zero-filled
                self.buf = mmap.mmap(fd, size)
            finally:
                os.close(fd)
        else:
            fd = os.open(SHM_DIR / name, os.O_RDWR)
            try:
                self.buf = mmap.mmap(fd, size)
            finally:
                os.close(fd)
        self.name = name
        self.v = layout.views(self.buf)

    def unlink(self) -> None:
        if self.owner:
            try:
                os.unlink(SHM_DIR / self.name)
            except FileNotFoundError:
                pass

    def close(self) -> None:
        """Drop this side's views; the mapping goes with the last array that uses it."""
        self.v = {}
        self.unlink()


# -- seqlock ------------------------------------------------------------------------------------

def add_seqlock(layout: Layout, name: str, fields: dict[str, tuple[tuple[int, ...], object]]
                ) -> None:
    layout.add(f"{name}:sequence", 1, np.int64)  # ":" never in a field
    for f, (shape, dt) in fields.items():
        layout.add(f"{name}.{f}", shape, dt)
    names = list(fields)
    layout.span(f"{name}:frame", f"{name}.{names[0]}", f"{name}.{names[-1]}")


class Seqlock:
    """The frame `fields` (arrays in the segment) behind one sequence counter."""

    def __init__(self, views: dict[str, np.ndarray], name: str, fields: tuple[str, ...],
                 retries: int = 4) -> None:
        self.seq = views[f"{name}:sequence"]
        self.arrays = tuple(views[f"{name}.{f}"] for f in fields)
        self.frame = views[f"{name}:frame"]  # every field's bytes, padding included
        self.fields = fields
        self.retries = retries

    def local(self) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """A private buffer laid out like the frame, and its field views: what `read_frame`
        fills with one copy."""
        buf = np.zeros_like(self.frame)
        base = self.frame.ctypes.data
        return buf, tuple(np.ndarray(a.shape, a.dtype, buf, a.ctypes.data - base)
                          for a in self.arrays)

    def write_steps(self, values: tuple[np.ndarray, ...]) -> Iterator[None]:
        """The write as a model, one store at a time (each array in two halves of its bytes),
        yielding between stores so a test can interleave readers or abandon it part-way.
        `write` makes the same stores in the same order without the pauses."""
        s = int(self.seq[0])
        if s & 1:  # a writer died mid-write: its data is garbage, the next write starts over
            s += 1
        self.seq[0] = s + 1
        yield
        for dst, src in zip(self.arrays, values, strict=True):
            d = dst.reshape(-1).view(np.uint8)
            b = np.ascontiguousarray(src, dst.dtype).reshape(-1).view(np.uint8)
            h = d.size // 2
            d[:h] = b[:h]
            yield
            d[h:] = b[h:]
            yield
        self.seq[0] = s + 2

    def write(self, values: tuple[np.ndarray, ...]) -> None:
        seq = self.seq
        s = int(seq[0])
        s += s & 1  # a writer died mid-write: start over from the next even value
        seq[0] = s + 1
        for dst, src in zip(self.arrays, values, strict=True):
            np.copyto(dst, src)
        seq[0] = s + 2

    def read_into(self, out: tuple[np.ndarray, ...]) -> int:
        """Copy a consistent frame into `out`; returns its (even) sequence, or -1 when every
        attempt overlapped a write (`out` then holds garbage: the caller must not use it)."""
        return self._consistent(_copy_fields, out, self.arrays)

    def read_frame(self, into: np.ndarray) -> int:
        """`read_into` with one copy: `into` is a buffer from `local()`."""
        return self._consistent(np.copyto, into, self.frame)

    def _consistent(self, copy, dst, src) -> int:
        """`copy(dst, src)` until it saw the same even sequence before and after."""
        seq = self.seq
        for _ in range(self.retries):
            s1 = int(seq[0])
            if s1 & 1:
                continue
            copy(dst, src)
            if int(seq[0]) == s1:
                return s1
        return -1


def _copy_fields(dst: tuple[np.ndarray, ...], src: tuple[np.ndarray, ...]) -> None:
    for d, s in zip(dst, src, strict=True):
        np.copyto(d, s)


# -- message ring -------------------------------------------------------------------------------

def add_msg_ring(layout: Layout, name: str, slots: int, slot_bytes: int) -> None:
    layout.add(f"{name}.head", 1, np.int64)
    layout.add(f"{name}.tail", 1, np.int64)
    layout.add(f"{name}.len", slots, np.int64)
    layout.add(f"{name}.data", (slots, slot_bytes), np.uint8)


class MsgRing:
    """Byte messages, one producer and one consumer (each side serializes its own threads)."""

    def __init__(self, views: dict[str, np.ndarray], name: str) -> None:
        self.head = views[f"{name}.head"]
        self.tail = views[f"{name}.tail"]
        self.lens = views[f"{name}.len"]
        self.data = views[f"{name}.data"]
        self.slots, self.slot_bytes = self.data.shape
        self.refused = 0

    def put(self, msg: bytes) -> bool:
        """False (nothing written) when the ring is full or the message too big."""
        h = int(self.head[0])
        if len(msg) > self.slot_bytes or h - int(self.tail[0]) >= self.slots:
            self.refused += 1
            return False
        i = h % self.slots
        self.data[i, :len(msg)] = np.frombuffer(msg, np.uint8)
        self.lens[i] = len(msg)
        self.head[0] = h + 1  # published after the bytes
        return True

    def get(self) -> bytes | None:
        t = int(self.tail[0])
        if t >= int(self.head[0]):
            return None
        i = t % self.slots
        msg = self.data[i, :int(self.lens[i])].tobytes()
        self.tail[0] = t + 1
        return msg

    def pending(self) -> bool:
        return int(self.tail[0]) < int(self.head[0])


# -- cycle-record ring ----------------------------------------------------------------------------

def add_record_ring(layout: Layout, name: str, n: int, dtype: np.dtype) -> None:
    layout.add(f"{name}.head", 1, np.int64)
    layout.add(f"{name}.tail", 1, np.int64)
    layout.add(f"{name}.dropped", 1, np.int64)
    layout.add(f"{name}.ring", n, dtype)


class RecordRing:
    """The producer side has the Recorder's `slot()`/`commit()`; the consumer `drain`s."""

    def __init__(self, views: dict[str, np.ndarray], name: str, blank: np.void | None = None
                 ) -> None:
        self.head = views[f"{name}.head"]
        self.tail = views[f"{name}.tail"]
        self.dropped = views[f"{name}.dropped"]
        self.ring = views[f"{name}.ring"]
        self.n = len(self.ring)
        self._blank = blank
        self._slots = [self.ring[i] for i in range(self.n)]  # views made once
        self._claimed = False

    def slot(self) -> np.void | None:
        h = int(self.head[0])
        if h - int(self.tail[0]) >= self.n:
            self.dropped[0] += 1
            return None
        i = h % self.n
        if self._blank is not None:
            self.ring[i] = self._blank
        self._claimed = True
        return self._slots[i]

    def commit(self) -> None:
        if self._claimed:
            self._claimed = False
            self.head[0] += 1

    def put(self, record: np.ndarray) -> bool:
        """Publish a copy of `record` (a 0-d array of the ring's dtype): one copy, no reset."""
        h = int(self.head[0])
        if h - int(self.tail[0]) >= self.n:
            self.dropped[0] += 1
            return False
        self.ring[h % self.n] = record
        self.head[0] = h + 1
        return True

    def drain(self, sink, limit: int = 1 << 30) -> int:
        """Hand each committed record (a view, valid until this returns) to `sink`."""
        t, h = int(self.tail[0]), int(self.head[0])
        k = 0
        while t < h and k < limit:
            sink(self._slots[t % self.n])
            t += 1
            k += 1
            self.tail[0] = t
        return k
