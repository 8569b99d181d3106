"""Real-time plumbing: absolute-deadline sleeps, SCHED_FIFO, CPU pinning, mlockall.

Each setting is applied only where configured and permitted; a refusal is reported in the
returned notes (logged once by the caller at start-up) and the loop runs anyway.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import time

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT, MCL_FUTURE = 1, 2


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_clock_nanosleep = getattr(_libc, "clock_nanosleep", None)
if _clock_nanosleep is not None:
    _clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                                 ctypes.c_void_p]
    _clock_nanosleep.restype = ctypes.c_int


class DeadlineSleeper:
    """Sleeps until an absolute CLOCK_MONOTONIC deadline (clock_nanosleep, TIMER_ABSTIME).

    ctypes releases the GIL for the call, so other threads run while the loop waits. Where
    clock_nanosleep is missing, falls back to time.sleep of the remaining interval.
    """

    def __init__(self) -> None:
        self._ts = _Timespec()
        self._ref = ctypes.byref(self._ts)

    def sleep_until(self, deadline_ns: int) -> None:
        if _clock_nanosleep is None:
            rest = deadline_ns - time.monotonic_ns()
            if rest > 0:
                time.sleep(rest * 1e-9)
            return
        self._ts.tv_sec, self._ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None) == 4:  # EINTR
            pass


POLL_SLEEP_FRACTION = 4  # a polling core sleeps the last 1/4 of each period


class PollingSleeper(DeadlineSleeper):
    """`loop.idle = "poll"`: polls the clock until a quarter period before the deadline, then
    sleeps to it. The CPU never goes idle for long between cycles, so the core's code and data
    stay in its caches (a cycle after a whole period's sleep costs about twice the work on the
    virtual machines measured, docs/realtime.md). Its SCHED_FIFO time stays at 3/4 of the CPU
    at most, below the kernel's real-time throttle (sched_rt_runtime_us, 95 %), which would
    otherwise stop it for 50 ms. For a CPU of the core's own only (loop.cpu)."""

    def __init__(self, period_ns: int) -> None:
        super().__init__()
        self.margin_ns = period_ns // POLL_SLEEP_FRACTION

    def sleep_until(self, deadline_ns: int) -> None:
        end = deadline_ns - self.margin_ns
        clock = time.monotonic_ns
        while clock() < end:
            pass
        super().sleep_until(deadline_ns)


def make_sleeper(idle: str, period_ns: int) -> DeadlineSleeper:
    """The loop's wait between cycles for `loop.idle` ("sleep" or "poll")."""
    return PollingSleeper(period_ns) if idle == "poll" else DeadlineSleeper()


def apply_realtime(*, sched_fifo: bool, priority: int, cpu: int, mlockall: bool) -> list[str]:
    """Apply the configured real-time settings to the calling thread; returns notes."""
    notes = []
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
            notes.append(f"pinned to CPU {cpu}")
        except (OSError, ValueError) as e:
            notes.append(f"CPU affinity {cpu} not applied ({e}); the loop runs unpinned")
    if sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority}")
        except (OSError, AttributeError) as e:
            notes.append(f"SCHED_FIFO {priority} not permitted ({e}); running SCHED_OTHER "
                         "(grant LimitRTPRIO or CAP_SYS_NICE)")
    if mlockall:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            notes.append(f"mlockall failed ({os.strerror(err)}); memory may page "
                         "(raise LimitMEMLOCK)")
        else:
            notes.append("memory locked (mlockall)")
    return notes


def _threads() -> list[int]:
    """This process's thread ids: Linux applies a scheduling policy to one thread only."""
    return [int(t) for t in os.listdir("/proc/self/task")]


def process_background(nice: int, avoid_cpu: int) -> None:
    """Every thread of this process SCHED_BATCH at `nice`, off `avoid_cpu` (the loop's) where
    it has others; what is not permitted is left as it was."""
    for tid in _threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_BATCH, os.sched_param(0))
        except (OSError, AttributeError):
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except (OSError, AttributeError):
            pass
        _avoid(tid, avoid_cpu)


def _avoid(tid: int, cpu: int) -> bool:
    """Thread `tid` off `cpu` where it may run elsewhere; whether it now avoids it."""
    try:
        cpus = os.sched_getaffinity(tid)
        if cpu in cpus and len(cpus) > 1:
            os.sched_setaffinity(tid, cpus - {cpu})
        return cpu not in os.sched_getaffinity(tid)
    except (OSError, AttributeError):
        return False


def process_avoid_cpu(cpu: int) -> str:
    """Every thread of this process off `cpu` (the loop's: its caches and its run queue stay
    the core's); threads started later inherit it from their creator. Returns a note."""
    tids = _threads()
    moved = sum(_avoid(tid, cpu) for tid in tids)
    if moved < len(tids):
        return (f"companion kept off CPU {cpu} for {moved} of {len(tids)} threads (no other "
                "CPU is allowed for the rest)")
    return f"companion kept off CPU {cpu} ({len(tids)} threads)"


def process_fifo(priority: int) -> str:
    """SCHED_FIFO at `priority` for every thread of this process (Zenoh's included; threads
    started later inherit it from their creator); returns a note."""
    tids = _threads()
    try:
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        for tid in tids:  # all or nothing: a half-real-time process is harder to reason about
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        return f"companion SCHED_FIFO {priority} not permitted ({e}); it runs SCHED_OTHER"
    return f"companion SCHED_FIFO priority {priority} ({len(tids)} threads)"
