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
- no fault; the states the hand-over implies (ARMED up to the first, RUNNING across the queued
  one);
- the hand-over cycle's work within max(HANDOVER_WORK_FACTOR x, + HANDOVER_WORK_SLACK_NS) of
  the run's median, unless the host stalled during it;

and over all the windows together, overruns no more frequent than in the rest of the run
(OWN_OVERRUN_RATE_*).

This module's rig runs the daemon as a lab runs it (loop.sched_fifo: the core at
RIG_CORE_PRIORITY, above the plant's 50 and the companion's own 10). At the plant's and the
companion's priority, as `chrt` alone leaves the core in the tracking rig, the core waited for
them: in one run 4 steps of 5+ ms with no stall of either CPU.

The host itself sometimes stops every real-time task of the rig at once (this 2-core VM: 110-140
ms, core and companion alike, with no plan in flight). Sentinel processes above the rig's
priority (`sim_bus.experiments.host_stalls`, one pinned to each CPU: a VM's CPUs also stall one
at a time, when the hypervisor runs something else on one) record such stalls; a late step or
overrun of the core that overlaps one is the host's, reported and excused. No process of the rig
can delay the sentinels, so a delay the daemon causes itself (a plan, a table copy, a hand-over)
is excused only where it coincides with a stall of the host. A few overruns remain that no
sentinel saw a stall behind (cycles of up to 1 ms work at p99 on this host, plus stalls shorter
than the sentinels' threshold); they come as often with no plan in flight, hence the rate
comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest

from sim_bus.experiments.host_stalls import HostSentinels
from softarmd.wire.commands import Reply

from .netns_bus import RIG_CORE_PRIORITY, RT_PRIORITY
from .procs import HOLD_POINT_M, PLAN_TIMEOUT_S, Rig, contiguous, read_until
from .test_netns_tracking import netns_bus, require_pace, running_rig  # noqa: F401 (fixture)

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
# Overruns no stall of the host explains, in the windows: at most 1 + this share of their
# cycles, or this factor times the share in the rest of the run. Before the planner worker's
# threads were all demoted, 1-30 % of the planning windows' cycles overran.
OWN_OVERRUN_RATE_FLOOR = 1e-3
OWN_OVERRUN_RATE_FACTOR = 2.0
REFUSAL_S = 1.0  # a refusal up front is answered at once: no planning behind it
REFUSAL = "already queued"
SENTINEL_PRIORITY = RT_PRIORITY + 10  # above every process of the rig


@dataclass
class Window:
    """A hand-over's instants (CLOCK_MONOTONIC ns, the core's clock too) and reply."""

    name: str
    t_send: int
    t_reply: int
    data: dict
    refused: tuple[float, Reply] | None = None  # (seconds, reply) of a run while queued


@pytest.fixture(scope="module")
def rig(netns_bus, io_timeout_s: float, tmp_path_factory):  # noqa: F811
    """The lab's real-time arrangement (loop.sched_fifo): the core above the plant and above
    the daemon's own companion."""
    with running_rig(netns_bus, io_timeout_s, tmp_path_factory.mktemp("handover"),
                     "netns-handover",
                     {"loop": {"sched_fifo": True, "priority": RIG_CORE_PRIORITY}}) as r:
        yield r


def _window(c: dict, t0_ns: int, t1_ns: int) -> slice:
    """The recorded cycles in [t0, t1], plus the one before (the window's first step)."""
    t = c["t_mono_ns"]
    i0 = max(0, int(np.searchsorted(t, t0_ns, side="left")) - 1)
    return slice(i0, int(np.searchsorted(t, t1_ns, side="right")))


def _excused(t: np.ndarray, k: int, period_ns: int, host: HostSentinels) -> bool:
    """Whether the host stalled during the step t[k] -> t[k + 1]. A step ending in an overrun
    began one period earlier than the cycle that overran."""
    return host.overlaps(int(t[k]) - period_ns, int(t[k + 1]))


def _own_overruns(c: dict, w: slice, period_ns: int, host: HostSentinels) -> np.ndarray:
    """Per step between the rows `w`: the overruns that no stall of the host overlaps."""
    t = c["t_mono_ns"][w].astype(np.int64)
    added = np.diff(c["overrun_count"][w].astype(np.int64))
    for k in np.flatnonzero(added > 0):
        if _excused(t, k, period_ns, host):
            added[k] = 0
    return added


def _health(c: dict, w: slice, period_ns: int, host: HostSentinels) -> dict:
    """Cycle counter, late steps, overruns and faults over the rows `w`; a late step or an
    overrun that overlaps a stall of the host is counted apart (excused)."""
    t = c["t_mono_ns"][w].astype(np.int64)
    ov = c["overrun_count"][w].astype(np.int64)
    steps = np.diff(t)
    late = {"late": 0, "overruns": 0, "excused_late": 0, "excused_overruns": 0}
    for k in np.flatnonzero((steps > 2 * period_ns + GAP_TOL_NS) | (np.diff(ov) > 0)):
        own = "excused_" if _excused(t, k, period_ns, host) else ""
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
        rig: Rig) -> None:
    require_pace(rig)
    rig.recover()
    rig.arm()
    windows: list[list[Window]] = []
    host = HostSentinels(SENTINEL_PRIORITY)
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
    in_window = np.zeros(run_rows.stop - run_rows.start - 1, bool)  # per step of the run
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
        w2p = _window(c, queued.t_send, queued.t_reply + after_ns)
        h2p = _health(c, w2p, period_ns, host)
        w2 = _window(c, int(t_all[j]) - after_ns, int(t_all[j]) + after_ns)
        h2 = _health(c, w2, period_ns, host)
        swap = [e for e in swaps if queued.t_send <= e["t_mono_ns"] <= int(t_all[j]) + after_ns]
        # 3. the maximal plan, from its send to its reply
        w3 = _window(c, maximal.t_send, maximal.t_reply + after_ns)
        h3 = _health(c, w3, period_ns, host)
        for w in (w1, w2p, w2, w3):
            in_window[w.start - run_rows.start:w.stop - run_rows.start - 1] = True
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
            "a fault recorded": all(h["faults"] == 0 for h in (h1, h2p, h2, h3)),
            "not ARMED up to the first hand-over": bool(pre.size)
            and bool(np.all(pre == armed)),
            "left RUNNING across the queued hand-over": bool(np.all(c["state"][w2] == running)),
            "not one swap event": len(swap) == 1,
            "hand-over work above the bound": all(
                work[x] <= bound_ns or host.overlaps(int(t_all[x]), int(t_all[x] + work[x]))
                for x in (i, j)),
            "a run while queued not refused up front": not refusal.ok
            and REFUSAL in refusal.reason and refused_s <= REFUSAL_S,
        }
        failures += [f"round {k}: {what}" for what, ok in checks.items() if not ok]
    # Overruns while a plan or a hand-over is in flight, against the rest of the same run.
    own = _own_overruns(c, run_rows, period_ns, host)
    n_in, n_out = int(own[in_window].sum()), int(own[~in_window].sum())
    steps_in, steps_out = int(in_window.sum()), int((~in_window).sum())
    allowed = 1 + steps_in * max(OWN_OVERRUN_RATE_FLOOR,
                                 OWN_OVERRUN_RATE_FACTOR * n_out / max(steps_out, 1))
    if n_in > allowed:
        failures.append(f"overruns while planning or handing over: {n_in} in {steps_in} cycles"
                        f" (at most {allowed:.1f}), {n_out} in the other {steps_out}")
    sentinel = (f"{len(host.stalls)} host stalls over {host.wakes} wake-ups of the sentinels "
                f"(longest {np.ptp(host.stalls, axis=1).max() / 1e6:.1f} ms)"
                if host.stalls.size else
                f"no host stall over {host.wakes} wake-ups of the sentinels"
                if host.running else "no sentinel (no SCHED_FIFO here): nothing excused")
    text = "\n".join(f"netns rig hand-over {ln}" for ln in report) + (
        f"\nnetns rig hand-over: the run's work median {median_ns / 1e3:.0f} us, p99 "
        f"{np.percentile(run_work, 99) / 1e3:.0f} us, max {run_work.max() / 1e3:.0f} us over "
        f"{run_work.size} cycles, max step {np.diff(t_all[run_rows]).max() / 1e6:.2f} ms; "
        f"overruns no stall of the host overlaps: {n_in} in the {steps_in} cycles of the windows"
        f" (at most {allowed:.1f}), {n_out} in the other {steps_out}; {sentinel}")
    print(text)
    assert not failures, "\n".join(failures) + "\n" + text
