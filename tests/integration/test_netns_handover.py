"""A `run` planned and handed over while the loop is live never delays a cycle: measured in the
daemon's MCAP log on the netns rig at 500 Hz (docs/realtime.md; docs/zenoh.md, "Running a path").

Each round: ARMED, a maximal `run` (star-low, the longest paper path: each of its ~69 k table
rows is checked by inverse kinematics in the planner worker, seconds of CPU on the two shared
cores), swapped in between two cycles (RUNNING); while it runs, more maximal `run`s; `stop`.
A `run` needs state ARMED (docs/zenoh.md, step 1), so one sent while RUNNING is refused up
front, in the command callback and without planning, and the running path goes on.

The hand-over is the first cycle recorded RUNNING after the send: the core swaps the table in
at the start of that cycle and the path's clock starts there (the companion records the core's
"ARMED -> RUNNING" event when it next drains the core's message ring, a few ms later). Over the
cycles from each send to HANDOVER_AFTER_S after its hand-over, and from the first send while
RUNNING to HANDOVER_AFTER_S after the last reply:

- no cycle missing: the counter +1 each and no step of t_mono_ns above 2 periods + GAP_TOL_NS;
- no overrun added, no fault; ARMED up to the hand-over, RUNNING from it on (and throughout
  the sends while RUNNING);
- the hand-over cycle's work within max(HANDOVER_WORK_FACTOR x, + HANDOVER_WORK_SLACK_NS) of
  the run's median.

The host itself sometimes stops every real-time task of the rig at once (this 2-core VM: 110-140
ms, core and companion alike, with no plan in flight). A sentinel process above the rig's
priority (`_SENTINEL`) records such stalls; a late step or overrun of the core that overlaps
one is the host's, reported and excused. No process of the rig can delay the sentinel, so a
delay the daemon causes itself (a plan, a table copy, a hand-over) is excused only where it
coincides with a stall of the host.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from softarmd.wire.commands import Reply

from .netns_bus import RT_PRIORITY
from .procs import Rig, contiguous, read_until
from .test_netns_tracking import netns_bus, require_pace, rig  # noqa: F401 (this module's rig)

pytestmark = pytest.mark.netns

ROUNDS = 3
SENDS_WHILE_RUNNING = 3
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
REFUSAL = "run needs state ARMED"
SENTINEL_PERIOD_NS = 1_000_000
SENTINEL_LATE_NS = 1_000_000  # a wake-up this late is a stall of the host
SENTINEL_PRIORITY = RT_PRIORITY + 10  # above every process of the rig
SENTINEL_MAX_S = 900.0

# Stdlib only (starts at once, next to no work per wake-up): wakes every period on absolute
# deadlines until its stdin closes or the time is up; prints the stalls [due, woke] as JSON.
_SENTINEL = r"""
import json, select, sys, time
period, late, max_s = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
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
    """The host's stalls, as seen by a deadline loop no process of the rig can preempt."""

    def __init__(self) -> None:
        self.stalls = np.zeros((0, 2), np.int64)
        self.wakes = 0
        self.proc: subprocess.Popen | None = None
        if shutil.which("chrt") is None or subprocess.run(
                ["chrt", "-f", str(SENTINEL_PRIORITY), "true"], capture_output=True).returncode:
            return  # no real-time priority here: nothing is excused
        self.proc = subprocess.Popen(
            ["chrt", "-f", str(SENTINEL_PRIORITY), sys.executable, "-S", "-c", _SENTINEL,
             str(SENTINEL_PERIOD_NS), str(SENTINEL_LATE_NS), str(SENTINEL_MAX_S)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "sentinel ready", self.proc.stderr.read()

    def stop(self, timeout_s: float) -> None:
        if self.proc is None:
            return
        try:
            out, err = self.proc.communicate(input="", timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
        assert self.proc.returncode == 0, err
        got = json.loads(out)
        self.wakes = got["wakes"]
        self.stalls = np.asarray(got["stalls"], np.int64).reshape(-1, 2)

    def overlaps(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether the host stalled at some instant of [t0, t1]."""
        s = self.stalls
        return bool(np.any((s[:, 0] <= t1_ns) & (s[:, 1] >= t0_ns)))


@dataclass
class Round:
    """One round's instants (CLOCK_MONOTONIC ns, the core's clock too) and replies."""

    t_send: int  # the maximal run sent from ARMED
    t_started: int  # its reply: planned, swapped in, RUNNING
    data: dict
    t_running_sends: int = 0  # the first run sent while RUNNING
    t_refused: int = 0  # the last one's reply
    refusals: list[tuple[float, Reply]] = field(default_factory=list)  # (seconds, reply)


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


def test_a_run_planned_and_handed_over_with_the_loop_live_delays_no_cycle(
        rig: Rig) -> None:  # noqa: F811
    require_pace(rig)
    rig.recover()
    rig.arm()
    rounds: list[Round] = []
    host = Sentinel()
    try:
        for _ in range(ROUNDS):
            st = rig.wait_state("ARMED")
            assert st["faults"] == [], st
            t_send = time.monotonic_ns()
            data = rig.run(TRAJECTORY, speed=SPEED)
            r = Round(t_send, time.monotonic_ns(), data)
            rounds.append(r)
            time.sleep(2 * HANDOVER_AFTER_S)
            r.t_running_sends = time.monotonic_ns()
            for _ in range(SENDS_WHILE_RUNNING):
                t = time.monotonic()
                reply = rig.command("run", trajectory=TRAJECTORY, speed=SPEED)
                r.refusals.append((time.monotonic() - t, reply))
            r.t_refused = time.monotonic_ns()
            time.sleep(2 * HANDOVER_AFTER_S)
            st = rig.status()
            assert st["state"] == "RUNNING" and st["faults"] == [], st
            assert rig.command("stop").ok
        st = rig.wait_state("ARMED")
        assert st["faults"] == [], st
    finally:
        host.stop(rig.io_timeout_s)
    log = read_until(rig.record_dir, rounds[-1].t_refused + int(2 * HANDOVER_AFTER_S * 1e9),
                     rig.io_timeout_s)
    rig.recover()

    c = log.cycles
    names = [str(n) for n in c["state_names"]]
    armed, running = names.index("ARMED"), names.index("RUNNING")
    period_ns = round(1e9 / rig.timing.rate_hz)
    after_ns = int(HANDOVER_AFTER_S * 1e9)
    t_all = c["t_mono_ns"].astype(np.int64)
    work = c["work_ns"].astype(np.int64)
    # The run's work: every cycle of the rounds (planning, hand-overs, paths) included.
    run_rows = _window(c, rounds[0].t_send, rounds[-1].t_refused)
    run_work = work[run_rows]
    median_ns = float(np.median(run_work))
    bound_ns = max(HANDOVER_WORK_FACTOR * median_ns, median_ns + HANDOVER_WORK_SLACK_NS)
    starts = [e for e in log.events if e["kind"] == "state"
              and e["data"].get("to") == "RUNNING"]
    report, failures = [], []
    for k, r in enumerate(rounds):
        after = np.flatnonzero((t_all >= r.t_send) & (c["state"] == running))
        assert after.size, f"round {k}: no RUNNING cycle recorded after the send"
        i = int(after[0])  # the hand-over cycle
        t_hand = int(t_all[i])
        hand = _window(c, r.t_send, t_hand + after_ns)
        h = _health(c, hand, period_ns, host)
        rows = np.arange(hand.start, hand.stop)
        sent = rows[t_all[rows] >= r.t_send]
        pre, post = c["state"][sent[sent < i]], c["state"][sent[sent >= i]]
        during = _window(c, r.t_running_sends, r.t_refused + after_ns)
        d = _health(c, during, period_ns, host)
        event = [e for e in starts if r.t_send <= e["t_mono_ns"] <= r.t_started]
        lag = f"{(event[0]['t_mono_ns'] - t_hand) / 1e6:.1f} ms after it" if event else "none"
        # From the plan's end (the worker's plan_s after the send) to the swap: the table's
        # way through the companion into the shared slot, and the run envelope.
        delivery_ms = (t_hand - r.t_send) / 1e6 - r.data["plan_s"] * 1e3
        report.append(
            f"round {k}: {r.data['trajectory']} planned in {r.data['plan_s']:.2f} s, handed "
            f"over {delivery_ms:.0f} ms after the plan's end; from the "
            f"send to {HANDOVER_AFTER_S * 1e3:.0f} ms after the hand-over (cycle "
            f"{int(c['cycle'][i])}, work {work[i] / 1e3:.0f} us, bound {bound_ns / 1e3:.0f} "
            f"us; state event {lag}): {_describe(h)}; {len(r.refusals)} runs while RUNNING "
            f"answered within {max(s for s, _ in r.refusals) * 1e3:.0f} ms: {_describe(d)}")
        checks = {
            "cycle counter not contiguous": h["contiguous"] and d["contiguous"],
            "a step above 2 periods + tolerance": h["late"] == 0 and d["late"] == 0,
            "overruns added": h["overruns"] == 0 and d["overruns"] == 0,
            "a fault recorded": h["faults"] == 0 and d["faults"] == 0,
            "not ARMED up to the hand-over": bool(pre.size) and bool(np.all(pre == armed)),
            "left RUNNING after the hand-over": bool(np.all(post == running))
            and bool(np.all(c["state"][during] == running)),
            "hand-over work above the bound": work[i] <= bound_ns,
            "not one ARMED -> RUNNING event in the log": len(event) == 1,
            "a run while RUNNING not refused up front": all(
                not rp.ok and REFUSAL in rp.reason and s <= REFUSAL_S for s, rp in r.refusals),
        }
        failures += [f"round {k}: {what}" for what, ok in checks.items() if not ok]
    sentinel = (f"{len(host.stalls)} host stalls over {host.wakes} wake-ups of the sentinel "
                f"(longest {np.ptp(host.stalls, axis=1).max() / 1e6:.1f} ms)"
                if host.stalls.size else
                f"no host stall over {host.wakes} wake-ups of the sentinel"
                if host.proc is not None else "no sentinel (no SCHED_FIFO here): nothing excused")
    text = "\n".join(f"netns rig hand-over {ln}" for ln in report) + (
        f"\nnetns rig hand-over: the run's work median {median_ns / 1e3:.0f} us, p99 "
        f"{np.percentile(run_work, 99) / 1e3:.0f} us, max {run_work.max() / 1e3:.0f} us over "
        f"{run_work.size} cycles, max step {np.diff(t_all[run_rows]).max() / 1e6:.2f} ms; "
        f"{sentinel}")
    print(text)
    assert not failures, "\n".join(failures) + "\n" + text
