"""Faults on real SocketCAN, daemon and virtual plant as separate processes: what must happen,
and by when.

- mocap stops (sim mocap_dropout) or freezes (mocap_freeze): FAULT, 0 bar commanded, within the
  staleness limit;
- the valve node goes silent (node_silence): FAULT on the lost heartbeat; the node vents itself;
- CAN error frames and a flood of unknown IDs: every frame counted, the loop keeps running
  and its state (and its rate, where the rig keeps real time);
- a run ended by SIGTERM: exit 0, the MCAP log complete up to a last vented cycle;
- a run ended by a fault: the MCAP log is complete, every cycle from the fault on at 0 bar;
- the daemon is killed (SIGKILL): the node vents within its watchdog timeout, and a restarted
  daemon comes back to IDLE with the valves at 0 bar.

Deadlines are asserted where the loop keeps real time (a host vcan0). In the emulated guest
(docs/integration.md) every wait is bounded by io_timeout_s and the measured times are printed,
and the faults are injected from ARMED (the loop checks every limit there too) since the plant
cannot keep real time for closed-loop motion.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import time

import numpy as np
import pytest

from drivers import protocol
from drivers.protocol import NodeState, VentReason
from drivers.valve_driver import MAX_FRAMES_PER_POLL
from softarmd.daemon.faults import Fault
from softarmd.recording import read_log

from .procs import (
    Rig,
    RigTiming,
    contiguous,
    flood_argv,
    go_active,
    log_root,
    wait_until,
)

pytestmark = pytest.mark.vcan

# On a host the daemon must react within its limit plus this (one cycle, scheduling, Zenoh).
SLACK_S = 0.05
# The node's feedback frames, which carry its Vented flag, come this often (the DBC's period).
FEEDBACK_PERIOD_S = protocol.layout().feedback_period_s
FLOOD_WINDOW_S = 5.0
# Injections per fault case in the guest: its 1 s limits (the configuration maxima) also
# measure CPU starvation, and beside a one-core hog a stall of another cause came first in 3
# tries in a row once (MOCAP_STALE, VALVE_FEEDBACK, MOCAP_STALE before MOCAP_FROZEN).
ATTEMPTS = 6
# The loop never stops: its cycle counter does not stand still for this long (telemetry
# receive time; a starved guest stands still for up to ~3 s, docs/integration.md).
STANDSTILL_MAX_S = 5.0
FLOOD_RATE_RATIO = 0.9  # loop rate during a flood / before, where the rig keeps real time


@pytest.fixture(scope="module")
def rig(vcan_channel: str, io_timeout_s: float, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("faults")
    r = Rig(channel=vcan_channel, timing=RigTiming.current(moving=False),
            io_timeout_s=io_timeout_s,
            workdir=workdir, log_dir=log_root(workdir) / "faults",
            prefix=f"softarm/vcan-faults-{os.getpid()}")
    try:
        r.start()
        r.measure_pace()
        print(f"faults rig: {r.pace.describe()}")
        yield r
    finally:
        r.close()


class PoseWatch:
    """Wall-clock receive time of the last mocap sample the test saw (any body)."""

    def __init__(self, rig: Rig) -> None:
        self.last_rx = 0.0
        self._subs = [rig.session.declare_subscriber(rig.keys.mocap(b), self._on)
                      for b in rig.keys.bodies]

    def _on(self, _sample) -> None:
        self.last_rx = time.time()

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _fault_telemetry(rig: Rig, timeout_s: float) -> dict:
    tele = rig.telemetry.wait_for(lambda s: s["state"] == "FAULT", timeout_s)
    assert tele is not None, f"no FAULT within {timeout_s:g} s\n{rig.tails()}"
    return tele


def _first_zero_frame_after(rig: Rig, t_s: float) -> float | None:
    """Kernel time of the daemon's first chamber-bank setpoint frame at 0 bar after `t_s`, or
    None (the gripper stream is always at 0 bar here: it does not count)."""
    banks = rig.monitor.ids.setpoint
    for f in rig.monitor.setpoints_since(t_s):
        if f.can_id in banks and max(f.raw) == 0:
            return f.t_s
    return None


def _inject(rig: Rig, name: str, code: Fault, **fields) -> tuple[str, float, float]:
    """From go_active(), inject the plant fault `name` and wait for FAULT; returns the state it
    started from and the wall and monotonic times of the injection.

    In the guest the timing limits also measure CPU starvation: a fault of another cause that
    came first is reset and the injection retried (ATTEMPTS). On a real-time rig it fails.
    """
    for _ in range(ATTEMPTS):
        state = go_active(rig)
        t_mono, t_inject = time.monotonic(), time.time()
        reply = rig.fault(name, **fields)
        assert reply.ok, reply
        _fault_telemetry(rig, rig.io_timeout_s)
        faults = rig.status()["faults"]
        if code.name in faults or rig.pace.realtime:
            return state, t_inject, t_mono
        print(f"{name}: {faults} tripped first (a starved guest); retrying")
        rig.recover()
    raise AssertionError(f"{name}: never tripped {code.name} first in {ATTEMPTS} attempts")


def _check_safe_state(rig: Rig, code: Fault, t_inject: float, state_before: str) -> dict:
    """FAULT with `code`, 0 bar commanded on telemetry and on the bus; the status."""
    st = rig.wait_state("FAULT")
    assert code.name in st["faults"], st
    tele = rig.telemetry.wait_for(lambda s: s["state"] == "FAULT", rig.io_timeout_s)
    assert tele is not None and max(tele["p_cmd_bar"]) == 0.0, tele
    if rig.monitor is not None:
        # Every setpoint frame since the fault carries 0 bar on every chamber.
        t_zero = _first_zero_frame_after(rig, t_inject)
        assert t_zero is not None, "no 0 bar setpoint frame after the fault"
        later = rig.monitor.setpoints_since(t_zero)
        assert later and all(max(f.raw) == 0 for f in later), later[:5]
    else:  # no CAN monitor off SocketCAN (the netns rig): what the node decoded
        zero = wait_until(lambda: max(rig.plant_status()["setpoints_bar"]) == 0.0,
                          rig.io_timeout_s, poll_s=0.05)
        assert zero, rig.plant_status()["setpoints_bar"]
    if state_before == "RUNNING":
        # The node follows: its outputs are 0, the chambers exhaust.
        p = wait_until(lambda: max(rig.plant_status()["pressures_bar"]) < 0.02,
                       rig.io_timeout_s, poll_s=0.2)
        assert p, rig.plant_status()["pressures_bar"]
    return st


def _reported_age(rig: Rig, t_mono: float, pattern: str) -> float | None:
    for ev in rig.telemetry.events_since(t_mono):
        m = re.search(pattern, ev.get("message", ""))
        if m:
            return float(m.group(1))
    return None


def test_mocap_dropout_is_a_fault_within_the_staleness_limit(rig: Rig) -> None:
    watch = PoseWatch(rig)
    try:
        assert wait_until(lambda: watch.last_rx > 0, rig.io_timeout_s)
        state, t_inject, t_mono = _inject(rig, "mocap_dropout", Fault.MOCAP_STALE, on=True)
        t_last_pose = watch.last_rx
    finally:
        watch.close()
    st = _check_safe_state(rig, Fault.MOCAP_STALE, t_inject, state)
    limit = rig.timing.mocap_stale_s
    age = _reported_age(rig, t_mono, r"no complete frame for ([0-9.]+) s")
    t_zero = _first_zero_frame_after(rig, t_inject)
    since_pose = t_zero - t_last_pose if state == "RUNNING" else None
    print(f"mocap dropout from {state}: daemon's own age at the fault {age} s (limit {limit} s)"
          f"; last pose seen {t_last_pose - t_inject:+.3f} s from the injection; 0 bar frame "
          f"{'-' if since_pose is None else f'{since_pose:.3f} s'} after the last pose")
    assert age is not None and age >= limit
    if rig.pace.realtime:
        assert age <= limit + SLACK_S
        assert since_pose is not None and since_pose <= limit + SLACK_S
    assert st["state"] == "FAULT"
    rig.recover()


@pytest.mark.realtime  # deselected in the emulated guest; the netns rig runs it too
def test_mocap_freeze_is_a_fault(rig: Rig) -> None:
    check_mocap_freeze(rig)


def check_mocap_freeze(rig: Rig) -> None:
    """Frozen poses (fresh time stamps): FAULT MOCAP_FROZEN, not staleness, 0 bar.

    In a starved guest the race against staleness is lost more often than not (MOCAP_STALE or
    VALVE_HEARTBEAT first in every one of ATTEMPTS tries, twice in a slower phase of its
    host): it needs a rig that keeps real time, here or on the netns rig
    (tests/integration/test_netns_tracking.py, last)."""
    from softarmd.daemon.mocap_input import FROZEN_FRAMES

    state, t_inject, t_mono = _inject(rig, "mocap_freeze", Fault.MOCAP_FROZEN, on=True)
    t_fault = time.time()
    _check_safe_state(rig, Fault.MOCAP_FROZEN, t_inject, state)
    n = _reported_age(rig, t_mono, r"identical poses in (\d+) consecutive frames")
    # The frozen frames keep fresh timestamps: it is the freeze, not staleness, that trips.
    st = rig.status()
    assert Fault.MOCAP_STALE.name not in st["faults"], st
    assert n is not None and n >= FROZEN_FRAMES
    rate = rig.timing.mocap_rate_hz or 120.0
    bound = FROZEN_FRAMES / rate + rig.timing.mocap_stale_s
    print(f"mocap freeze from {state}: FAULT seen {t_fault - t_inject:.3f} s after the "
          f"injection ({n} identical frames; {FROZEN_FRAMES} at {rate:g} Hz take "
          f"{FROZEN_FRAMES / rate:.3f} s)")
    if rig.pace.realtime:
        assert t_fault - t_inject <= bound + SLACK_S
    rig.recover()


def test_node_silence_is_a_fault_and_the_node_vents(rig: Rig) -> None:
    state, t_inject, _ = _inject(rig, "node_silence", Fault.VALVE_HEARTBEAT, on=True)
    t_fault = time.time()
    st = _check_safe_state(rig, Fault.VALVE_HEARTBEAT, t_inject, state)
    # The silent node ignores every frame: its own watchdog vents it (reason Timeout).
    node = wait_until(lambda: (n := rig.plant_status()["node"])["state"] == "VENTED" and n,
                      rig.io_timeout_s, poll_s=0.2)
    assert node and node["vent_reason"] == "TIMEOUT" and node["silent"], node
    limit = rig.timing.heartbeat_timeout_s
    print(f"node silence from {state}: FAULT seen {t_fault - t_inject:.3f} s after the "
          f"injection (heartbeat limit {limit} s); node {node['state']} {node['vent_reason']}; "
          f"faults {st['faults']}")
    if rig.pace.realtime:
        assert t_fault - t_inject <= limit + SLACK_S + 0.05  # + one heartbeat period
    # Back on the bus, the node recovers by the protocol's rule; the daemon by a reset.
    rig.recover()
    node = wait_until(lambda: (n := rig.plant_status()["node"])["state"] == "ACTIVE" and n,
                      rig.io_timeout_s, poll_s=0.2)
    assert node, rig.plant_status()["node"]


def longest_standstill_s(cycles: list[tuple[float, int]]) -> float:
    """Longest receive-time span [s] over which the telemetry's cycle counter did not move."""
    longest, since = 0.0, cycles[0]
    for t, c in cycles[1:]:
        if c != since[1]:
            since = (t, c)
        longest = max(longest, t - since[0])
    return longest


def test_can_flood_keeps_the_loop_rate(rig: Rig) -> None:
    # In the guest from IDLE: the loop reads and writes the bus every cycle there too, and no
    # limit checks the CPU starvation the flood adds to the emulation.
    state = go_active(rig) if rig.pace.realtime else "IDLE"
    if state == "IDLE":
        rig.recover()
    tm = rig.timing
    before, n_before = rig.cycle_rate_hz(FLOOD_WINDOW_S)
    vc0 = rig.status()["valve_counters"]
    t_flood = time.monotonic()
    flood = subprocess.Popen(
        flood_argv(rig.channel, tm.flood_error_hz, tm.flood_unknown_hz, FLOOD_WINDOW_S + 3.0),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.5)  # the sender is up (stdlib only: well under a second)
        during, n_during = rig.cycle_rate_hz(FLOOD_WINDOW_S)
        out, err = flood.communicate(timeout=rig.io_timeout_s)
    finally:
        if flood.poll() is None:
            flood.kill()
            flood.wait()
    assert flood.returncode == 0, err
    sent = {k: int(re.search(rf"sent_{k}=(\d+)", out).group(1)) for k in ("error", "unknown")}
    # Every frame sent is counted once the daemon has drained its socket (a stalled guest
    # catches up within a few cycles: a poll reads up to MAX_FRAMES_PER_POLL).
    def counted() -> dict[str, int]:
        vc = rig.status()["valve_counters"]
        return {k: vc[k] - vc0[k] for k in ("error_frames", "unknown_frames", "rx_backlog",
                                             "rx_frames")}

    seen = wait_until(lambda: (c := counted())["error_frames"] >= sent["error"]
                      and c["unknown_frames"] >= sent["unknown"] and c,
                      rig.io_timeout_s, poll_s=0.2) or counted()
    st = rig.status()
    cycles = [(t, s["cycle"]) for t, s in rig.telemetry.timed_since(t_flood) if "cycle" in s]
    text = (f"CAN flood ({tm.flood_error_hz:g} error + {tm.flood_unknown_hz:g} unknown-ID "
            f"frames/s, sent {sent}) from {state}: loop {before:.1f} cycles/s before, "
            f"{during:.1f} during ({n_before}/{n_during} telemetry samples); daemon counted "
            f"{seen}; state {st['state']} {st['faults']}")
    print(text)
    # The flood reached the daemon, which counted every frame by kind ...
    assert seen["error_frames"] == sent["error"], text
    assert seen["unknown_frames"] == sent["unknown"], text
    # ... kept its state, raised no fault ...
    assert st["state"] == state and st["faults"] == [], text
    # ... never stopped: its cycle counter never went back nor stood still for long ...
    assert n_before >= 2 and n_during >= 2 and len(cycles) >= 4, text
    assert all(b[1] >= a[1] for a, b in itertools.pairwise(cycles)), cycles
    assert longest_standstill_s(cycles) <= STANDSTILL_MAX_S, (text, cycles)
    # ... and never held a backlog beyond the per-poll cap: a capped poll read the cap's worth
    # of frames, so there can be no more capped polls than the flood filled. On a host that
    # keeps real time no poll hits the cap and the rate holds; the emulated guest shares its
    # CPU with the host's other work, so its rate says nothing about the daemon (the namespace
    # rig measures that ratio at 500 Hz in CI).
    assert seen["rx_backlog"] * MAX_FRAMES_PER_POLL <= seen["rx_frames"], text
    assert seen["rx_backlog"] <= (sent["error"] + sent["unknown"]) // MAX_FRAMES_PER_POLL, text
    if rig.pace.realtime:
        assert seen["rx_backlog"] == 0, text
        assert during >= FLOOD_RATE_RATIO * before, text
    rig.recover()


def test_run_ended_by_sigterm_leaves_a_complete_log(rig: Rig) -> None:
    state = go_active(rig)
    tele = rig.telemetry.wait_for(lambda s: s["state"] == state, rig.io_timeout_s)
    assert tele is not None
    t_signal = time.time()
    try:
        rc = rig.stop_daemon(signal.SIGTERM)
        assert rc == 0, rig.daemon.tail()
        n = rig.stopped_after_cycles()
        assert n is not None, rig.daemon.tail()
        log = read_log(rig.record_dir)
        c = log.cycles
        assert log.truncated == [] and log.bad_messages == 0, (log.truncated, log.bad_messages)
        # Nothing lost: every cycle the loop ran, from the first to the last, is in the log.
        steps = np.diff(c["cycle"].astype(np.int64))
        assert contiguous(c["cycle"]), np.flatnonzero(steps != 1)
        assert int(c["cycle"][0]) == 0 and int(c["cycle"][-1]) == n - 1, (c["cycle"][[0, -1]], n)
        assert int(c["dropped_total"][-1]) == 0
        # It ends on what the valves were told: the stop, vented, after cycles of `state`
        # (in a starved guest a timing limit may have tripped first: FAULT, which stays).
        names = list(c["state_names"])
        before = names[int(c["state"][-2])]
        assert before == state or (before == "FAULT" and not rig.pace.realtime), before
        end = "IDLE" if before in ("RUNNING", "ARMED") else before
        assert names[int(c["state"][-1])] == end and np.all(c["pressure_cmd_bar"][-1] == 0)
        if before == "RUNNING":
            assert c["pressure_cmd_bar"][-2].max() > 0.05
        if end == "IDLE":
            ev = [e["message"] for e in log.events if e["kind"] == "state"]
            assert ev and "daemon stopping" in ev[-1], ev[-3:]
        # On the bus the daemon's last frames ask the node to vent, and it did.
        last = rig.monitor.setpoints_since(t_signal)[-4:]
        assert last and all(f.vent and max(f.raw) == 0 for f in last), last
        vented = wait_until(lambda: [s for s in rig.monitor.statuses_since(t_signal)
                                     if s.state == NodeState.VENTED], rig.io_timeout_s)
        assert vented and vented[-1].vent_reason in (VentReason.HOST_REQUEST,
                                                     VentReason.TIMEOUT), vented[-1:]
        print(f"SIGTERM from {before}: exit 0, {n} cycles recorded 0..{n - 1} without a gap, "
              f"the last one {end} at 0 bar; node {vented[-1].state.name} "
              f"({vented[-1].vent_reason.name})")
    finally:
        rig.restart_daemon()  # the module's rig stays usable


def test_run_ended_by_a_fault_leaves_a_complete_log(rig: Rig) -> None:
    state, _, _ = _inject(rig, "mocap_dropout", Fault.MOCAP_STALE, on=True)
    time.sleep(1.0)  # some FAULT cycles before the end
    assert rig.fault("clear").ok  # mocap back; the FAULT stays latched until a reset
    rc = rig.stop_daemon(signal.SIGTERM)
    assert rc == 0, rig.daemon.tail()
    n = rig.stopped_after_cycles()
    log = read_log(rig.record_dir)
    c = log.cycles
    assert log.truncated == [] and log.bad_messages == 0
    assert contiguous(c["cycle"]) and int(c["cycle"][0]) == 0 and int(c["cycle"][-1]) == n - 1
    assert int(c["dropped_total"][-1]) == 0
    names = list(c["state_names"])
    fault = np.flatnonzero(c["state"] == names.index("FAULT"))
    assert fault.size > 0
    # Every fault episode of this module: from its first cycle on, 0 bar on every chamber.
    active = np.isin(c["state"], [names.index("RUNNING")])
    assert np.all(c["pressure_cmd_bar"][~active] == 0.0)
    last = slice(int(fault[-1]) - 9, int(fault[-1]) + 1)
    assert np.all(c["state"][last] == names.index("FAULT"))
    assert np.all(c["fault_mask"][last] & int(Fault.MOCAP_STALE))
    kinds = [(e["kind"], e["message"]) for e in log.events]
    assert any(k == "fault" and "mocap stale" in m for k, m in kinds), kinds
    print(f"fault-ended run ({state}): {len(c['cycle'])} cycles, contiguous, last "
          f"{len(c['cycle']) - int(fault[0])} in FAULT at 0 bar")
    rig.restart_daemon()
    st = rig.wait_state("IDLE")
    assert st["faults"] == []


def test_killed_daemon_node_vents_within_its_watchdog_and_a_restart_comes_back_idle(
        rig: Rig) -> None:
    state = go_active(rig)
    # The node runs: ACTIVE, following the daemon's stream.
    active = wait_until(lambda: (s := rig.monitor.last_status()) is not None
                        and s.state == NodeState.ACTIVE, rig.io_timeout_s)
    assert active, rig.monitor.last_status()
    killed_dir = rig.record_dir
    rig.daemon.send_signal(signal.SIGKILL)
    assert rig.daemon.wait(rig.io_timeout_s) == -signal.SIGKILL
    t_last = rig.monitor.last_setpoint().t_s  # the dead daemon's last frame
    vent = wait_until(lambda: next((f for f in rig.monitor.feedback_since(t_last)
                                    if f.vented), None), rig.io_timeout_s)
    assert vent is not None, "the node never reported Vented after the daemon died"
    status = wait_until(lambda: next((s for s in rig.monitor.statuses_since(t_last)
                                      if s.state == NodeState.VENTED), None), rig.io_timeout_s)
    assert status is not None and status.vent_reason == VentReason.TIMEOUT, status
    vent_s = vent.t_s - t_last
    watchdog = rig.timing.node_watchdog_s
    print(f"SIGKILL from {state}: node Vented (Timeout) {vent_s:.3f} s after the daemon's last "
          f"frame (watchdog {watchdog} s, feedback every {FEEDBACK_PERIOD_S} s)")
    if rig.pace.realtime:
        # Not before the watchdog (nothing else vented it), not later than one feedback period
        # after it.
        assert watchdog - FEEDBACK_PERIOD_S <= vent_s <= watchdog + FEEDBACK_PERIOD_S + SLACK_S
    # The node's own feedback (CAN only: the test's Zenoh link died with the daemon) shows the
    # chambers exhausting.
    empty = wait_until(lambda: next((f for f in rig.monitor.feedback_since(vent.t_s)
                                     if max(f.pressures_bar) < 0.02), None), rig.io_timeout_s)
    assert empty is not None, rig.monitor.feedback_since(vent.t_s)[-3:]
    # The killed daemon's log: cut (no footer) but readable up to its last chunk, contiguous.
    log = read_log(killed_dir)
    assert log.files and len(log.cycles["cycle"]) > 0
    assert contiguous(log.cycles["cycle"])
    print(f"killed daemon's log: {len(log.cycles['cycle'])} cycles readable, truncated "
          f"{[f.name for f in log.truncated]}")
    # A new daemon comes back to IDLE, with 0 bar on every chamber.
    t_restart = time.time()
    rig.restart_daemon()
    st = rig.wait_state("IDLE")
    assert st["faults"] == [], st
    frames = rig.monitor.setpoints_since(t_restart)
    assert frames and all(max(f.raw) == 0 for f in frames), frames[:5]
    node = wait_until(lambda: (s := rig.monitor.last_status()) is not None
                      and s.t_s > t_restart and s, rig.io_timeout_s)
    assert node, "no heartbeat from the node after the restart"
    plant = rig.plant_status()
    assert max(plant["pressures_bar"]) < 0.02, plant["pressures_bar"]
    print(f"restarted daemon: IDLE, node {node.state.name}, chambers "
          f"{json.dumps([round(p, 3) for p in plant['pressures_bar']])} bar")
