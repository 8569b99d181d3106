"""Recorder: the control loop fills preallocated cycle records; a writer thread puts them in MCAP.

Single producer (the loop), single consumer (the writer thread). The ring is a numpy structured
array allocated once; `slot()` hands out a view of the next free record and `commit()` publishes
it by bumping a counter. Neither takes a lock or touches the file system, and a full ring makes
`slot()` return None (the drop is counted) instead of waiting. Each counter has exactly one
writer thread, and a Python int attribute store is atomic, so no further synchronization is
needed (CPython with the GIL; the record is complete before the counter moves).

The writer wakes every `poll_s`, serializes what was committed (the record bytes are already
the CDR payload), and hands it to the mcap writer, which compresses modest chunks (zstd
releases the GIL). It works in small batches and yields the GIL between them so the loop's
wake-up is not held behind a long stretch of writer bytecode.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from softarmd.recording.layout import CycleLayout, blank_record, record_dtype
from softarmd.recording.log_file import COMPRESSIONS, LogFile

_RETRY_OPEN_S = 1.0  # after an I/O error, how long to discard before trying a new file
_JSON_DEPTH = 8


def _jsonable(obj: object, depth: int = 0) -> object:
    """Event payloads come from anywhere: make them strict JSON (no NaN, numpy -> lists)."""
    if depth > _JSON_DEPTH:
        return repr(obj)
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic | np.ndarray):
        return _jsonable(obj.tolist(), depth + 1)
    if isinstance(obj, dict):
        return {str(k): _jsonable(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [_jsonable(v, depth + 1) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)


class Recorder:
    """Records every control cycle and every event of the daemon to rotated MCAP files."""

    def __init__(
        self,
        directory: Path | str,
        layout: CycleLayout,
        *,
        queue_len: int = 4096,
        rotate_bytes: int = 256 * 2**20,
        rotate_s: float = 3600.0,
        prefix: str = "softarm",
        chunk_bytes: int = 128 * 2**10,
        flush_s: float = 1.0,
        foxglove_every: int = 1,
        compression: str = "zstd",
        poll_s: float = 0.01,
        batch: int = 16,
        max_events: int = 4096,
    ) -> None:
        if not isinstance(layout, CycleLayout):
            raise TypeError(f"Recorder: layout must be a CycleLayout, got {type(layout).__name__}")
        if not isinstance(directory, str | os.PathLike):
            raise TypeError(f"Recorder: directory must be a path, got {directory!r}")
        _check_int("queue_len", queue_len, 2, 2**22)
        _check_int("rotate_bytes", rotate_bytes, 4096, 2**40)
        _check_int("chunk_bytes", chunk_bytes, 1024, 64 * 2**20)
        _check_int("foxglove_every", foxglove_every, 0, 10**6)
        _check_int("batch", batch, 1, 4096)
        _check_int("max_events", max_events, 1, 2**20)
        for name, v, lo in (
            ("rotate_s", rotate_s, 0.01),
            ("flush_s", flush_s, 0.001),
            ("poll_s", poll_s, 0.0001),
        ):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= lo):
                raise ValueError(f"Recorder: {name} must be a number >= {lo}, got {v!r}")
        if not (
            isinstance(prefix, str)
            and 1 <= len(prefix) <= 64
            and all(c.isascii() and (c.isalnum() or c in "-_.") for c in prefix)
        ):
            raise ValueError(f"Recorder: prefix must be 1-64 of [A-Za-z0-9_.-], got {prefix!r}")
        if compression not in COMPRESSIONS:
            raise ValueError(
                f"Recorder: compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}"
            )
        self.directory = Path(directory)
        self.layout = layout
        self.dtype = record_dtype(layout)
        self._opts = dict(
            rotate_bytes=rotate_bytes,
            rotate_s=float(rotate_s),
            prefix=prefix,
            chunk_bytes=chunk_bytes,
            flush_s=float(flush_s),
            compression=compression,
            poll_s=float(poll_s),
            batch=batch,
            foxglove_every=foxglove_every,
        )
        self._max_events = max_events

        # Ring and one prebuilt np.void view per slot: the loop gets them without allocating.
        self._n = queue_len
        self._blank = blank_record(layout)
        self._ring = np.empty(queue_len, self.dtype)
        self._ring[...] = self._blank
        self._slots = [self._ring[i] for i in range(queue_len)]
        self._dropped_col = self._ring["dropped_total"]
        self._head = 0  # records committed (written by the producer only)
        self._tail = 0  # records consumed (written by the writer thread only)
        self._claimed = False
        self._accepting = True

        self.dropped = 0  # producer: slot() found the ring full (or the recorder closed)
        self.written = 0  # writer: records handed to an MCAP file
        self.lost = 0  # writer: records consumed but not stored because of an I/O error
        self._events_refused = 0  # event(): queue full or closed (under _event_lock)
        self._events_unwritten = 0  # writer thread: no file to put them in
        self.error: str | None = None  # last I/O error of the writer, if any
        self.files: list[Path] = []

        self._events: deque[tuple[int, str, str, str]] = deque()
        self._event_lock = threading.Lock()  # event() may come from several non-RT threads
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._finished = False
        self._file: LogFile | None = None
        self._file_opened_s = 0.0
        self._retry_at_s = 0.0
        self._seq = 0
        self._run_stamp = ""
        self._wall_offset_ns = 0

    # ---- producer side (real-time loop): O(1), no lock, no I/O, no allocation ----

    def slot(self) -> np.void | None:
        """Next free record, reset to NaN/0, to fill in place; None if the ring is full.
        Calling it again before commit() resets and returns the same record (an aborted
        cycle leaves nothing behind)."""
        if not self._accepting or self._head - self._tail >= self._n:
            self.dropped += 1
            return None
        i = self._head % self._n
        self._ring[i] = self._blank
        self._claimed = True
        return self._slots[i]

    def commit(self) -> None:
        """Publishes the record returned by the last slot(); a no-op if slot() gave None."""
        if not self._claimed:
            return
        self._dropped_col[self._head % self._n] = self.dropped
        self._claimed = False
        self._head += 1

    # ---- non-real-time API ----

    def event(self, kind: str, message: str, data: dict | None = None) -> None:
        """Queues an event (state transition, fault, command, ...). Not for the RT path: it
        encodes `data` as JSON here. Never raises; a full queue counts in events_dropped."""
        t = time.monotonic_ns()
        if not self._accepting or len(self._events) >= self._max_events:
            with self._event_lock:
                self._events_refused += 1
            return
        try:
            payload = json.dumps(_jsonable(data if data is not None else {}), allow_nan=False)
        except (TypeError, ValueError) as e:  # e.g. non-str keys made unique after str()
            payload = json.dumps({"unencodable": repr(e)})
        if not payload.startswith("{"):
            payload = json.dumps({"value": json.loads(payload)})
        with self._event_lock:
            if len(self._events) >= self._max_events:
                self._events_refused += 1
            else:
                self._events.append((t, str(kind), str(message), payload))

    @property
    def events_dropped(self) -> int:
        return self._events_refused + self._events_unwritten

    @property
    def queued(self) -> int:
        return self._head - self._tail

    def start(self) -> None:
        """Creates the directory and starts the writer thread (idempotent)."""
        if self._finished:
            raise RuntimeError("Recorder.start: this recorder is closed; make a new one")
        if self._thread is not None:
            return
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OSError(
                f"Recorder: cannot create recording directory {self.directory}: {e}"
            ) from e
        self._begin_run()
        self._thread = threading.Thread(target=self._run, name="softarm-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float | None = None) -> None:
        """Stops accepting, writes everything already committed, finishes the file (summary and
        index) and joins the writer thread. Safe to call twice or without start()."""
        if self._finished:
            return
        self._accepting = False
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self.error = f"writer did not finish within {timeout_s} s"
                return
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._begin_run()
            self._service()
            self._close_file()
        self._finished = True
        self.lost += self._head - self._tail  # committed after the final drain (misuse)

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def writer_cpu_s(self) -> float | None:
        """CPU time the writer thread has used so far [s]; None when it is not running."""
        th = self._thread
        if th is None or th.ident is None or not th.is_alive():
            return None
        try:
            return time.clock_gettime(time.pthread_getcpuclockid(th.ident))
        except (OSError, AttributeError):  # thread just ended, or a platform without it
            return None

    def stats(self) -> dict[str, object]:
        return {
            "queued": self.queued,
            "dropped": self.dropped,
            "written": self.written,
            "lost": self.lost,
            "events_dropped": self.events_dropped,
            "error": self.error,
            "files": [str(p) for p in self.files],
        }

    # ---- writer thread ----

    def _begin_run(self) -> None:
        if not self._run_stamp:
            now = time.time()
            ms = int(now * 1000) % 1000
            self._run_stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(now)) + f".{ms:03d}Z"
            # log_time = CLOCK_MONOTONIC + this offset: wall-clock dates in viewers, no jumps.
            self._wall_offset_ns = time.time_ns() - time.monotonic_ns()

    def _run(self) -> None:
        poll_s, flush_s = self._opts["poll_s"], self._opts["flush_s"]
        next_flush = time.monotonic() + flush_s
        while True:
            stopping = self._stop.is_set()  # read first: everything committed before is drained
            try:
                self._service()
            except Exception as e:  # a bug must not kill the thread and fill the ring forever
                self.error = f"writer: {type(e).__name__}: {e}"
                head = self._head
                self.lost += head - self._tail
                self._tail = head  # skip what could not be serialized
            now = time.monotonic()
            if now >= next_flush:
                next_flush = now + flush_s
                self._guard(LogFile.flush)
            if stopping:
                break
            self._stop.wait(poll_s)
        self._close_file()

    def _guard(self, action: Callable[..., None], *args: object) -> bool:
        """Runs an action on the open file; an I/O error abandons the file instead of killing
        the thread (the loop must keep running and the ring must keep draining)."""
        if self._file is None:
            return False
        try:
            action(self._file, *args)
            return True
        except Exception as e:  # disk full, EIO, ...: keep the thread alive, report it
            self.error = f"{self._file.path.name}: {type(e).__name__}: {e}"
            try:
                self._file.close()
            except Exception:  # the file is broken already; what is on disk stays readable
                pass
            self._file = None
            self._retry_at_s = time.monotonic() + _RETRY_OPEN_S
            return False

    def _ensure_file(self) -> bool:
        opts = self._opts
        if self._file is not None:
            age = time.monotonic() - self._file_opened_s
            if self._file.size_bytes >= opts["rotate_bytes"] or age >= opts["rotate_s"]:
                self._close_file()
        if self._file is None and time.monotonic() >= self._retry_at_s:
            self._open_file()
        return self._file is not None

    def _open_file(self) -> None:
        opts = self._opts
        for _ in range(1000):
            path = self.directory / f"{opts['prefix']}_{self._run_stamp}_{self._seq:04d}.mcap"
            meta = {
                "recording_start": self._run_stamp,
                "seq": str(self._seq),
                "file_start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "host": socket.gethostname(),
                "clock": "log_time = CLOCK_MONOTONIC + mono_to_wall_offset_ns",
                "mono_to_wall_offset_ns": str(self._wall_offset_ns),
            }
            self._seq += 1
            try:
                self._file = LogFile(
                    path,
                    self.layout,
                    metadata=meta,
                    chunk_bytes=opts["chunk_bytes"],
                    compression=opts["compression"],
                    foxglove=opts["foxglove_every"] > 0,
                )
            except FileExistsError:
                continue
            except Exception as e:
                self.error = f"{path.name}: {type(e).__name__}: {e}"
                self._retry_at_s = time.monotonic() + _RETRY_OPEN_S
                return
            self._file_opened_s = time.monotonic()
            self.files.append(path)
            return
        self.error = f"no free file name for recording {self._run_stamp} in {self.directory}"
        self._retry_at_s = time.monotonic() + _RETRY_OPEN_S

    def _close_file(self) -> None:
        if self._file is not None:
            f, self._file = self._file, None
            try:
                f.close()
            except Exception as e:
                self.error = f"{f.path.name}: {type(e).__name__}: {e}"

    def _service(self) -> None:
        """One writer pass: pending events, then committed cycles in small batches."""
        while self._events:
            t, kind, message, payload = self._events.popleft()
            log_t = max(0, t + self._wall_offset_ns)
            if not (
                self._ensure_file()
                and self._guard(LogFile.write_event, t, log_t, kind, message, payload)
            ):
                self._events_unwritten += 1
        every, batch, n = self._opts["foxglove_every"], self._opts["batch"], self._n
        tail = self._tail
        while tail < self._head:
            i = tail % n
            k = min(self._head - tail, n - i, batch)
            recs = self._ring[i : i + k]
            ok = self._ensure_file()
            if ok:
                log_t = np.maximum(recs["t_mono_ns"] + self._wall_offset_ns, 0)
                if every == 0:
                    views = None
                elif every == 1:
                    views = np.ones(k, dtype=bool)
                else:
                    views = recs["cycle"] % every == 0
                ok = self._guard(LogFile.write_cycles, recs, log_t, views)
                self._guard(LogFile.push)
            tail += k
            self._tail = tail  # frees the slots: the records were serialized above
            if ok:
                self.written += k
            else:
                self.lost += k
            time.sleep(0)  # let a waiting control loop take the GIL between batches


def _check_int(name: str, v: object, lo: int, hi: int) -> None:
    if not (isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi):
        raise ValueError(f"Recorder: {name} must be an int in {lo}..{hi}, got {v!r}")
