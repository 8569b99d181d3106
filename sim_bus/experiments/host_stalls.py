"""The host's own stalls, seen by deadline loops that no process of a rig can preempt.

A virtual machine's CPUs stop now and then while the hypervisor runs something else on them,
one CPU at a time, for up to tens of ms on the 2-CPU hosts this project is measured on. No
process can ride through that, so a measurement that wants to tell the daemon's own late steps
and faults from the host's records those stalls beside it: one sentinel per CPU, pinned, at a
real-time priority above every process it watches, waking every millisecond on absolute
deadlines. Two wake-ups further apart than the period plus `late_ns` bound a stall: the stall
lies between them (it can begin anywhere after the earlier one), so that interval is recorded.

Used by the netns hand-over test and by `benchmarks/bench_loop.py --sentinels`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np

PERIOD_NS = 1_000_000
LATE_NS = 300_000  # a stall shorter than this beyond the period goes unseen
MAX_S = 900.0  # a sentinel ends by itself after this long

# Stdlib only (starts at once, next to no work per wake-up): wakes every period on absolute
# deadlines until its stdin closes or the time is up; prints the stalls [last wake-up, wake-up]
# (those further apart than period + late) as JSON.
_SENTINEL = r"""
import json, os, select, sys, time
period, late, max_s = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {int(sys.argv[4])})
stalls, wakes = [], 0
start = deadline = last = time.monotonic_ns()
end = start + int(max_s * 1e9)
print("sentinel ready", flush=True)
while deadline < end:
    wait = (deadline - time.monotonic_ns()) / 1e9
    if select.select([sys.stdin], [], [], max(0.0, wait))[0]:
        break
    now = time.monotonic_ns()
    wakes += 1
    if now - last > period + late and len(stalls) < 100000:
        stalls.append((last, now))
    last = now
    deadline += period
    if deadline < now:
        deadline = now - (now - deadline) % period + period
print(json.dumps({"wakes": wakes, "stalls": stalls}), flush=True)
"""


def why_not(priority: int) -> str | None:
    """Why this process may not start SCHED_FIFO `priority` processes; None if it may."""
    if shutil.which("chrt") is None:
        return "no chrt(1) here"
    r = subprocess.run(["chrt", "-f", str(priority), "true"], capture_output=True, text=True)
    return None if r.returncode == 0 else (r.stderr.strip() or f"chrt exited {r.returncode}")


class HostSentinels:
    """One sentinel pinned to each CPU of this process, at SCHED_FIFO `priority`; `stop()`
    collects their stalls (CLOCK_MONOTONIC ns, as (k, 2) [start, end] rows; with the CPU
    each was seen on). Where real-time priority is not permitted none run and no stall is
    seen (`running` is False, `why_not` says why)."""

    def __init__(self, priority: int, *, late_ns: int = LATE_NS, max_s: float = MAX_S) -> None:
        self.stalls = np.zeros((0, 2), np.int64)
        self.cpus = np.zeros(0, np.int64)
        self.wakes = 0
        self._procs: list[tuple[int, subprocess.Popen]] = []
        self.why_not: str | None = why_not(priority)  # None: the sentinels run
        if self.why_not is not None:
            return
        try:
            for cpu in sorted(os.sched_getaffinity(0)):
                proc = subprocess.Popen(
                    ["chrt", "-f", str(priority), sys.executable, "-S", "-c", _SENTINEL,
                     str(PERIOD_NS), str(late_ns), str(max_s), str(cpu)],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                    text=True)
                self._procs.append((cpu, proc))
                if proc.stdout.readline().strip() != "sentinel ready":
                    raise RuntimeError(f"the sentinel on CPU {cpu} did not start: "
                                       f"{proc.stderr.read().strip()}")
        except BaseException:
            self._kill()
            raise

    @property
    def running(self) -> bool:
        """Whether the sentinels ran (and, once stopped, their stalls are the host's)."""
        return self.why_not is None

    def _kill(self) -> None:
        for _, proc in self._procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    def stop(self, timeout_s: float = 10.0) -> None:
        stalls, cpus = [self.stalls], [self.cpus]
        try:
            for cpu, proc in self._procs:
                out, err = proc.communicate(input="", timeout=timeout_s)
                if proc.returncode != 0:
                    raise RuntimeError(f"the sentinel on CPU {cpu} failed: {err.strip()}")
                got = json.loads(out)
                self.wakes += got["wakes"]
                s = np.asarray(got["stalls"], np.int64).reshape(-1, 2)
                stalls.append(s)
                cpus.append(np.full(len(s), cpu, np.int64))
        finally:
            self._kill()
            self._procs = []
        self.stalls, self.cpus = np.concatenate(stalls), np.concatenate(cpus)

    @property
    def lengths_ns(self) -> np.ndarray:
        """Each stall's length beyond the sentinel's period (its two wake-ups' interval less
        the period it would have slept anyway) [ns]."""
        return self.stalls[:, 1] - self.stalls[:, 0] - PERIOD_NS

    def _hits(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        s = self.stalls
        return (s[:, 0] <= t1_ns) & (s[:, 1] >= t0_ns)

    def overlaps(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether the host stalled at some instant of [t0, t1]."""
        return bool(self._hits(t0_ns, t1_ns).any())

    def overlapping(self, t0_ns: np.ndarray, t1_ns: np.ndarray) -> np.ndarray:
        """`overlaps` for many intervals [t0[i], t1[i]] at once: some stall began before an
        interval's end and ended after its start (the running maximum of the ends, by start)."""
        t0_ns, t1_ns = np.asarray(t0_ns), np.asarray(t1_ns)
        if not len(self.stalls):
            return np.zeros(t0_ns.shape, bool)
        by_start = np.argsort(self.stalls[:, 0], kind="stable")
        ends = np.maximum.accumulate(self.stalls[by_start, 1])
        j = np.searchsorted(self.stalls[by_start, 0], t1_ns, side="right") - 1
        return (j >= 0) & (ends[np.maximum(j, 0)] >= t0_ns)

    def longest_within(self, t0_ns: int, t1_ns: int) -> int:
        """The longest stall overlapping [t0, t1], beyond the period [ns]; 0 for none."""
        hit = self._hits(t0_ns, t1_ns)
        return int(self.lengths_ns[hit].max()) if hit.any() else 0
