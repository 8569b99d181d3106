"""A `run` planned and handed over with the loop live never delays a cycle: measured in the
daemon's MCAP log on the netns rig at 500 Hz (docs/realtime.md; docs/zenoh.md, "Running a path").

Each round, three hand-overs between two cycles:

1. from ARMED: a short hold (`run_hold`) starts;
2. queued: a second hold sent while the first is RUNNING is planned from where the first ends
   and takes over in the cycle the first ends (RUNNING throughout); a third `run` while one is
   queued is refused up front;
3. a maximal `run` (star-low, the longest paper path: each of its ~69 k table rows is checked
   by inverse kinematics in the planner worker, seconds of CPU on the two shared cores) sent
   while the second hold is RUNNING: planned while the loop runs; queued or, when the hold has
   ended first, started from ARMED; then `stop`.

Over the cycles of each window (from the send to HANDOVER_AFTER_S after the hand-over, or after
the reply):

- no cycle missing: the counter +1 each and no step of t_mono_ns above 2 periods + GAP_TOL_NS;
- no overrun added, no fault; the states the hand-over implies (ARMED up to the first, RUNNING
  across the queued one);
- the hand-over cycle's work within max(HANDOVER_WORK_FACTOR x, + HANDOVER_WORK_SLACK_NS) of
  the run's median.

The host itself sometimes stops every real-time task of the rig at once (this 2-core VM: 110-140
ms, core and companion alike, with no plan in flight). A sentinel process above the rig's
priority (`_SENTINEL`, one pinned to each CPU: a VM's CPUs also stall one at a time, when the
hypervisor runs something else on one) records such stalls; a late step or overrun of the core
that overlaps one is the host's, reported and excused. No process of the rig can delay the
sentinels, so a delay the daemon causes itself (a plan, a table copy, a hand-over) is excused
only where it coincides with a stall of the host.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import pytest

from softarmd.wire.commands import Reply

from .netns_bus import RT_PRIORITY
from .procs import HOLD_POINT_M, PLAN_TIMEOUT_S, Rig, contiguous, read_until
from .test_netns_tracking import netns_bus, require_pace, rig  # noqa: F401 (this module's rig)

pytestmark = pytest.mark.netns

ROUNDS = 3
HOLD_S = 2.0  # each hold's duration after its approach
TRAJECTORY, SPEED = "star", "low"  # the longest paper path: the planner's longest job
HANDOVER_AFTER_S = 0.1  # each window goes on this long after the hand-over (or last reply)
# Without an overrun every step between cycles is under 2 periods (each cycle ends before the
# next deadline); the step bound tells a late cycle (one overrun, the next one starts at once)
# from lost ones (a core held up by a plan for tens of ms skips periods).
GAP_TOL_NS = 1_000_000
# The hand-over cycle also unpickles the envelope, makes the table view, pickles the state
# event and the reply, and samples the new path: measured 0.54-1.39 ms against run medians of
# 0.27-0.33 ms (the runs' slowest cycle 1.4-1.5 ms). The bound (1.8 ms at those medians) stays
# within the 2 ms period; a core that waited on the planning (tens of ms) is far above it.
HANDOVER_WORK_FACTOR = 5.0
HANDOVER_WORK_SLACK_NS = 1_500_000
REFUSAL_S = 1.0  # a refusal up front is answered at once: no planning behind it
REFUSAL = "already queued"
SENTINEL_PERIOD_NS = 1_000_000
SENTINEL_LATE_NS = 1_000_000  # a wake-up this late is a stall of the host
SENTINEL_PRIORITY = RT_PRIORITY + 10  # above every process of the rig
SENTINEL_MAX_S = 900.0

# Stdlib only (starts at once, next to no work per wake-up): wakes every period on absolute
# deadlines until its stdin closes or the time is up; prints the stalls [due, woke] as JSON.
_SENTINEL = r"""
import json, os, select, sys, time
period, late, max_s = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
os.sched_setaffinity(0, {int(sys.argv[4])})
stalls, wakes = [], 0
start = deadline = time.monotonic_ns()
end = start + int(max_s * 1e9)
print("sentinel ready", flush=True)
while deadline < end:
    wait = (deadline - time.monotonic_ns()) / 1e9
    if select.select([sys.stdin], [], [], max(0.0, wait))[0]:
        break
    now = time.monotonic_ns()
    wakes += 1
    if now - deadline > late and len(stalls) < 100000:
        stalls.append((deadline, now))
    deadline += period
    if deadline < now:
        deadline = now - (now - deadline) % period + period
print(json.dumps({"wakes": wakes, "stalls": stalls}), flush=True)
"""


class Sentinel:
    """The host's stalls, as seen by deadline loops no process of the rig can preempt: one
    pinned to each CPU, since a virtual machine's CPUs stall one at a time (the hypervisor
    runs something else on one of them) and a loop sees only its own CPU's stalls."""

    def __init__(self) -> None:
        self.stalls = np.zeros((0, 2), np.int64)
        self.wakes = 0
        self.procs: list[subprocess.Popen] = []
        if shutil.which("chrt") is None or subprocess.run(
                ["chrt", "-f", str(SENTINEL_PRIORITY), "true"], capture_output=True).returncode:
            return  # no real-time priority here: nothing is excused
        for cpu in sorted(os.sched_getaffinity(0)):
            proc = subprocess.Popen(
                ["chrt", "-f", str(SENTINEL_PRIORITY), sys.executable, "-S", "-c", _SENTINEL,
                 str(SENTINEL_PERIOD_NS), str(SENTINEL_LATE_NS), str(SENTINEL_MAX_S),
                 str(cpu)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True)
            self.procs.append(proc)
            assert proc.stdout.readline().strip() == "sentinel ready", proc.stderr.read()

    def stop(self, timeout_s: float) -> None:
        stalls = [self.stalls]
        for proc in self.procs:
            try:
                out, err = proc.communicate(input="", timeout=timeout_s)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            assert proc.returncode == 0, err
            got = json.loads(out)
            self.wakes += got["wakes"]
            stalls.append(np.asarray(got["stalls"], np.int64).reshape(-1, 2))
        self.stalls = np.concatenate(stalls)

    def overlaps(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether the host stalled at some instant of [t0, t1]."""
        s = self.stalls
        return bool(np.any((s[:, 0] <= t1_ns) & (s[:, 1] >= t0_ns)))


@dataclass
class Window:
    """A hand-over's instants (CLOCK_MONOTONIC ns, the core's clock too) and reply."""

    name: str
    t_send: int
    t_reply: int
    data: dict
    refused: tuple[float, Reply] | None = None  # (seconds, reply) of a run while queued


def _window(c: dict, t0_ns: int, t1_ns: int) -> slice:
    """The recorded cycles in [t0, t1], plus the one before (the window's first step)."""
    t = c["t_mono_ns"]
    i0 = max(0, int(np.searchsorted(t, t0_ns, side="left")) - 1)
    return slice(i0, int(np.searchsorted(t, t1_ns, side="right")))


def _health(c: dict, w: slice, period_ns: int, host: Sentinel) -> dict:
    """Cycle counter, late steps, overruns and faults over the rows `w`; a late step or an
    overrun that overlaps a stall of the host is counted apart (excused)."""
    t = c["t_mono_ns"][w].astype(np.int64)
    ov = c["overrun_count"][w].astype(np.int64)
    steps = np.diff(t)
    late = {"late": 0, "overruns": 0, "excused_late": 0, "excused_overruns": 0}
    # A step ending in an overrun began one period earlier than the cycle that overran.
    for k in np.flatnonzero((steps > 2 * period_ns + GAP_TOL_NS) | (np.diff(ov) > 0)):
        own = "excused_" if host.overlaps(int(t[k]) - period_ns, int(t[k + 1])) else ""
        late[own + "overruns"] += int(ov[k + 1] - ov[k])
        late[own + "late"] += int(steps[k] > 2 * period_ns + GAP_TOL_NS)
    return {"cycles": int(t.size), "contiguous": contiguous(c["cycle"][w]),
            "max_gap_ms": float(steps.max()) * 1e-6 if steps.size else float("nan"),
            "faults": int(np.bitwise_or.reduce(c["fault_mask"][w].astype(np.int64))), **late}


def _describe(h: dict) -> str:
    excused = (f" (excused, the host stalled: {h['excused_late']} late steps, "
               f"{h['excused_overruns']} overruns)"
               if h["excused_late"] or h["excused_overruns"] else "")
    return (f"{h['cycles']} cycles, max step {h['max_gap_ms']:.2f} ms, {h['late']} late steps, "
            f"overruns +{h['overruns']}{excused}")


def _hold() -> dict:
    p = [float(c) for c in HOLD_POINT_M]
    return {"trajectory": "waypoints", "points_m": [p, p], "times_s": [0.0, HOLD_S]}


def _send(r: Rig, name: str, **fields) -> Window:
    t = time.monotonic_ns()
    reply = r.command("run", timeout_s=max(r.io_timeout_s, PLAN_TIMEOUT_S), **fields)
    assert reply.ok, f"{name}: {reply.reason}\n{r.tails()}"
    return Window(name, t, time.monotonic_ns(), reply.data)


def test_a_run_planned_and_handed_over_with_the_loop_live_delays_no_cycle(
        rig: Rig) -> None:  # noqa: F811
    require_pace(rig)
    rig.recover()
    rig.arm()
    windows: list[list[Window]] = []
    host = Sentinel()
    try:
        for _ in range(ROUNDS):
            st = rig.wait_state("ARMED")
            assert st["faults"] == [], st
            first = _send(rig, "from ARMED", **_hold())
            time.sleep(2 * HANDOVER_AFTER_S)
            queued = _send(rig, "queued", **_hold())
            assert queued.data.get("queued_after") == "waypoints", queued.data
            t = time.monotonic()
            reply = rig.command("run", trajectory=TRAJECTORY, speed=SPEED)
            queued.refused = (time.monotonic() - t, reply)
            # The queued hold takes over at the first one's end; then the maximal plan.
            end_ns = first.t_reply + int((first.data["duration_s"] + 2 * HANDOVER_AFTER_S) * 1e9)
            time.sleep(max(0.0, (end_ns - time.monotonic_ns()) * 1e-9))
            st = rig.status()
            assert st["state"] == "RUNNING" and st["queued"] is None, st
            maximal = _send(rig, "maximal while RUNNING", trajectory=TRAJECTORY, speed=SPEED)
            time.sleep(2 * HANDOVER_AFTER_S)
            st = rig.status()
            assert st["state"] == "RUNNING" and st["faults"] == [], st
            assert rig.command("stop").ok
            windows.append([first, queued, maximal])
        st = rig.wait_state("ARMED")
        assert st["faults"] == [], st
    finally:
        host.stop(rig.io_timeout_s)
    last = windows[-1][-1].t_reply + int(2 * HANDOVER_AFTER_S * 1e9)
    log = read_until(rig.record_dir, last, rig.io_timeout_s)
    rig.recover()

    c = log.cycles
    names = [str(n) for n in c["state_names"]]
    armed, running = names.index("ARMED"), names.index("RUNNING")
    period_ns = round(1e9 / rig.timing.rate_hz)
    after_ns = int(HANDOVER_AFTER_S * 1e9)
    t_all = c["t_mono_ns"].astype(np.int64)
    work = c["work_ns"].astype(np.int64)
    run_rows = _window(c, windows[0][0].t_send, last)
    run_work = work[run_rows]
    median_ns = float(np.median(run_work))
    bound_ns = max(HANDOVER_WORK_FACTOR * median_ns, median_ns + HANDOVER_WORK_SLACK_NS)
    swaps = [e for e in log.events if e["kind"] == "info" and "; running " in e["message"]]
    report, failures = [], []
    for k, (first, queued, maximal) in enumerate(windows):
        # 1. from ARMED: the first RUNNING cycle after the send
        i = int(np.flatnonzero((t_all >= first.t_send) & (c["state"] == running))[0])
        t_first = int(t_all[i])
        w1 = _window(c, first.t_send, t_first + after_ns)
        h1 = _health(c, w1, period_ns, host)
        rows = np.arange(w1.start, w1.stop)
        sent = rows[t_all[rows] >= first.t_send]
        pre = c["state"][sent[sent < i]]
        # 2. queued: the first cycle past the first hold's end, RUNNING from the send on
        j = int(np.flatnonzero(t_all - t_first > first.data["duration_s"] * 1e9)[0])
        # its planning (send to reply), then the swap itself (the end +- HANDOVER_AFTER_S)
        h2p = _health(c, _window(c, queued.t_send, queued.t_reply + after_ns), period_ns, host)
        w2 = _window(c, int(t_all[j]) - after_ns, int(t_all[j]) + after_ns)
        h2 = _health(c, w2, period_ns, host)
        swap = [e for e in swaps if queued.t_send <= e["t_mono_ns"] <= int(t_all[j]) + after_ns]
        # 3. the maximal plan, from its send to its reply
        w3 = _window(c, maximal.t_send, maximal.t_reply + after_ns)
        h3 = _health(c, w3, period_ns, host)
        refused_s, refusal = queued.refused
        report.append(
            f"round {k}: from ARMED (cycle work {work[i] / 1e3:.0f} us): {_describe(h1)}; "
            f"queued (planned while RUNNING: {_describe(h2p)}), swapped in "
            f"{(int(t_all[j]) - t_first) / 1e9 - first.data['duration_s']:.4f} s after the first"
            f" one's end (work {work[j] / 1e3:.0f} us): {_describe(h2)}; "
            f"{TRAJECTORY}-{SPEED} planned in {maximal.data['plan_s']:.2f} s while RUNNING "
            f"({'queued' if 'queued_after' in maximal.data else 'started from ARMED'}): "
            f"{_describe(h3)}; a run while queued refused in {refused_s * 1e3:.0f} ms; "
            f"hand-over work bound {bound_ns / 1e3:.0f} us")
        checks = {
            "cycle counter not contiguous": all(h["contiguous"] for h in (h1, h2p, h2, h3)),
            "a step above 2 periods + tolerance": all(h["late"] == 0 for h in (h1, h2p, h2, h3)),
            "overruns added": all(h["overruns"] == 0 for h in (h1, h2p, h2, h3)),
            "a fault recorded": all(h["faults"] == 0 for h in (h1, h2p, h2, h3)),
            "not ARMED up to the first hand-over": bool(pre.size)
            and bool(np.all(pre == armed)),
            "left RUNNING across the queued hand-over": bool(np.all(c["state"][w2] == running)),
            "not one swap event": len(swap) == 1,
            "hand-over work above the bound": work[i] <= bound_ns and work[j] <= bound_ns,
            "a run while queued not refused up front": not refusal.ok
            and REFUSAL in refusal.reason and refused_s <= REFUSAL_S,
        }
        failures += [f"round {k}: {what}" for what, ok in checks.items() if not ok]
    sentinel = (f"{len(host.stalls)} host stalls over {host.wakes} wake-ups of the sentinels "
                f"(longest {np.ptp(host.stalls, axis=1).max() / 1e6:.1f} ms)"
                if host.stalls.size else
                f"no host stall over {host.wakes} wake-ups of the sentinels"
                if host.procs else "no sentinel (no SCHED_FIFO here): nothing excused")
    text = "\n".join(f"netns rig hand-over {ln}" for ln in report) + (
        f"\nnetns rig hand-over: the run's work median {median_ns / 1e3:.0f} us, p99 "
        f"{np.percentile(run_work, 99) / 1e3:.0f} us, max {run_work.max() / 1e3:.0f} us over "
        f"{run_work.size} cycles, max step {np.diff(t_all[run_rows]).max() / 1e6:.2f} ms; "
        f"{sentinel}")
    print(text)
    assert not failures, "\n".join(failures) + "\n" + text
