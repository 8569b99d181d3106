"""Every safe-state trigger vents the valves within two cycles and holds them vented until an
explicit reset; nothing the controller outputs puts more than 1.2 bar on the bus.

"Within two cycles": the setpoint frames of the cycle after the one in which the trigger
condition first holds (and every cycle after it) decode to 0 bar, the loop is in FAULT (ESTOP
for the emergency stop) and names the fault. What is on the wire is read back from the bus.
"""

# The shared fixtures are imported from test_daemon_rig; test arguments of the same name
# are how pytest hands them over, not redefinitions.
# ruff: noqa: F811

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_daemon_rig import (  # noqa: F401  (fixtures)
    IDS,
    LIMIT_BAR,
    N_CHAMBERS,
    Rig,
    _arm_request,
    assert_vented_from,
    controller,
    fresh_controller,
    hold_trajectory,
    kinematics,
    rig,
    start_trajectory,
)

from drivers import protocol
from softarmd.control.laws import LAWS
from softarmd.daemon.cycle_step import COMMITTED, LAW
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.loop import NODE_GRACE_CYCLES
from softarmd.daemon.mocap_input import FROZEN_FRAMES
from softarmd.daemon.states import State
from softarmd.wire import commands as wc

MAX_CYCLES = 400  # bound on every wait for a trigger (the slowest, tracking, needs ~255)


def ns(seconds: float) -> int:
    return round(seconds * 1e9)


def cycle_until(rig: Rig, condition: Callable[[], bool], what: str) -> int:
    """Cycle until `condition()` holds after a cycle; returns that cycle's index. Before it,
    the run must go on undisturbed (RUNNING, pressure on the wire)."""
    for _ in range(MAX_CYCLES):
        rec = rig.cycle()
        if condition():
            return rec.index
        assert rec.state == State.RUNNING, f"cycle {rec.index}: {rec.state.name} before {what}"
    raise AssertionError(f"{what} never happened in {MAX_CYCLES} cycles")


# -- the triggers ----------------------------------------------------------------------------------
# Each takes a rig in RUNNING, causes its fault, and returns the index of the cycle in which the
# trigger condition first holds, the faults and state expected, and how to remove the cause.


@dataclass
class Triggered:
    index: int
    faults: set[str]
    undo: Callable[[], None]
    state: State = State.FAULT


def trigger_mocap_stale(rig: Rig, monkeypatch) -> Triggered:
    last_rx = rig.log[-1].now_ns
    limit = ns(rig.cfg.limits.mocap_stale_s)
    assert limit == ns(0.05)
    rig.mocap_live = False
    # Undisturbed while the last frame is younger than the limit (minus one period of slack).
    for _ in range(MAX_CYCLES):
        rec = rig.cycle()
        if rec.now_ns - last_rx > limit:
            break
        if rec.now_ns - last_rx <= limit - rig.period_ns:
            assert rec.state == State.RUNNING and rec.wire_bar.max() > 0
    return Triggered(rec.index, {"MOCAP_STALE"}, lambda: setattr(rig, "mocap_live", True))


def trigger_mocap_frozen(rig: Rig, monkeypatch) -> Triggered:
    rig.mocap_noise_m = 0.0  # from now on every frame repeats the same poses bit for bit
    frozen_frames = [0]

    def repeats() -> bool:
        frozen_frames[0] += 1
        return frozen_frames[0] - 1 >= FROZEN_FRAMES  # the first frozen frame is new

    index = cycle_until(rig, repeats, "the mocap froze")
    return Triggered(index, {"MOCAP_FROZEN"}, lambda: setattr(rig, "mocap_noise_m", 1e-5))


def trigger_heartbeat_lost(rig: Rig, monkeypatch) -> Triggered:
    rig.node.silent = True
    limit_s = rig.cfg.limits.valve_heartbeat_timeout_s
    index = cycle_until(rig, lambda: rig.driver.heartbeat_age_s(rig.log[-1].now_ns) > limit_s,
                        "the heartbeat timed out")
    return Triggered(index, {"VALVE_HEARTBEAT"}, lambda: setattr(rig.node, "silent", False))


def trigger_feedback_lost(rig: Rig, monkeypatch) -> Triggered:
    """NodeStatus keeps arriving, the pressure feedback frames stop: its own fault, not the
    node-vented one (whose flag comes from those very frames) nor a heartbeat loss."""
    rig.node.silent_feedback = True
    limit_s = rig.cfg.limits.valve_heartbeat_timeout_s
    index = cycle_until(rig, lambda: rig.driver.feedback_age_s(rig.log[-1].now_ns) > limit_s,
                        "the feedback timed out")
    assert rig.driver.heartbeat_age_s(rig.log[-1].now_ns) < limit_s
    return Triggered(index, {"VALVE_FEEDBACK"},
                     lambda: setattr(rig.node, "silent_feedback", False))


def _tracking(rig: Rig, measured: np.ndarray) -> Triggered:
    lim = rig.cfg.limits
    tol_cycles = round(lim.pressure_tracking_time_s / rig.cfg.loop.period_s)
    rig.measured_bar = measured

    def far() -> bool:
        worst = np.max(np.abs(rig.driver.measured_bar - rig.loop.p_cmd))
        return not worst <= lim.pressure_tracking_tolerance_bar

    first_far = cycle_until(rig, far, "the measured pressure went off")
    # Far for longer than the allowed time: the condition holds tol_cycles cycles later.
    for _ in range(tol_cycles - 1):
        rec = rig.cycle()
        assert far()
        assert rec.state == State.RUNNING, f"faulted after {rec.index - first_far} cycles"
    rig.cycle()
    return Triggered(first_far + tol_cycles, {"PRESSURE_TRACKING"},
                     lambda: setattr(rig, "measured_bar", None))


def trigger_tracking_high(rig: Rig, monkeypatch) -> Triggered:
    return _tracking(rig, np.full(N_CHAMBERS, 1.25))  # a stuck-open valve


def trigger_tracking_sensor_invalid(rig: Rig, monkeypatch) -> Triggered:
    measured = np.zeros(N_CHAMBERS)
    measured[2] = math.nan  # sent as "sensor invalid", which must count as far off
    return _tracking(rig, measured)


class _PatchedStep:
    """The loop's cycle step with its call replaced by `fn(real, flags, t)`."""

    def __init__(self, real, fn: Callable) -> None:
        self._real, self._fn = real, fn

    def __getattr__(self, name: str):
        return getattr(self._real, name)

    def __call__(self, flags: int, t: float = 0.0) -> int:
        return self._fn(self._real, flags, t)


def _patch_step(rig: Rig, monkeypatch, fn: Callable) -> Callable[[], None]:
    lp = rig.loop
    real = lp._step
    monkeypatch.setattr(lp, "_step", _PatchedStep(real, fn))
    return lambda: monkeypatch.setattr(lp, "_step", real)


def _uncommitted(real, flags: int, t: float) -> int:
    """The law's step does not commit, as the compiled check reports a NaN or inf pressure
    (tests/test_native.py checks that rule itself)."""
    return real(flags, t) & ~COMMITTED


def trigger_non_finite_flagged(rig: Rig, monkeypatch) -> Triggered:
    undo = _patch_step(rig, monkeypatch, _uncommitted)
    return Triggered(rig.cycle().index, {"NON_FINITE"}, undo)


def trigger_estop(rig: Rig, monkeypatch) -> Triggered:
    assert rig.call(wc.EStop()).ok
    return Triggered(rig.log[-1].index, {"ESTOP"}, lambda: None, State.ESTOP)


def trigger_exception_in_mocap(rig: Rig, monkeypatch) -> Triggered:
    rig.mocap.raise_on_read = RuntimeError("tracker exploded")
    index = rig.cycle().index
    assert any("RuntimeError" in e[2] and "tracker exploded" in e[2] for e in rig.loop.events)
    return Triggered(index, {"EXCEPTION"}, lambda: setattr(rig.mocap, "raise_on_read", None))


def _blows_up(real, flags: int, t: float) -> int:
    if flags & LAW:
        raise FloatingPointError("solver blew up")
    return real(flags, t)


def trigger_exception_in_controller(rig: Rig, monkeypatch) -> Triggered:
    undo = _patch_step(rig, monkeypatch, _blows_up)
    return Triggered(rig.cycle().index, {"EXCEPTION"}, undo)


def trigger_overruns(rig: Rig, monkeypatch) -> Triggered:
    """Every cycle's work takes 1.5 periods (fake clock), through the real ControlLoop.run."""
    clock = rig.fake_clock
    slow_ns = rig.period_ns * 3 // 2

    def slow() -> None:
        clock.now_ns += slow_ns

    rig.mocap.on_read = slow
    first = len(rig.log)
    n_max = rig.cfg.loop.max_consecutive_overruns
    rig.run(n_max + 5)
    states = [rec.state for rec in rig.log[first:]]
    assert State.FAULT in states, states
    index = first + states.index(State.FAULT)
    # The (max + 1)-th overrun in a row faults; the cycles before ran on undisturbed.
    assert index - first == n_max, states
    assert all(rec.wire_bar.max() > 0 for rec in rig.log[first:index])
    assert rig.loop.overruns > n_max
    return Triggered(index, {"OVERRUNS"}, lambda: setattr(rig.mocap, "on_read", None))


def trigger_node_vented(rig: Rig, monkeypatch) -> Triggered:
    """A second sender corrupts the setpoint stream every cycle: the node keeps rejecting
    frames, stays vented and says so in its feedback."""
    import can

    rogue = can.Message(arbitration_id=IDS.setpoint[0], is_extended_id=False, data=bytes(8))

    def corrupt(now_ns: int) -> None:
        rig.spy.bus.send(rogue)  # bad CRC

    rig.hooks.append(corrupt)
    loop = rig.loop
    running_since = loop.state_since_cycle  # the node may take a few frames to go ACTIVE
    index = cycle_until(rig, lambda: rig.driver.node_reports_vented
                        and loop.cycle - 1 - running_since > NODE_GRACE_CYCLES,
                        "the node reported vented past the grace period")
    return Triggered(index, {"NODE_VENTED"}, lambda: rig.hooks.remove(corrupt))


TRIGGERS = {
    "mocap-stale": trigger_mocap_stale,
    "mocap-frozen": trigger_mocap_frozen,
    "heartbeat-lost": trigger_heartbeat_lost,
    "feedback-lost": trigger_feedback_lost,
    "tracking-stuck-valve": trigger_tracking_high,
    "tracking-sensor-invalid": trigger_tracking_sensor_invalid,
    "non-finite-output": trigger_non_finite_flagged,
    "overruns": trigger_overruns,
    "node-vented": trigger_node_vented,
    "estop": trigger_estop,
    "exception-mocap-read": trigger_exception_in_mocap,
    "exception-controller": trigger_exception_in_controller,
}


@pytest.mark.parametrize("trigger", list(TRIGGERS.values()), ids=list(TRIGGERS))
def test_trigger_vents_within_two_cycles_until_reset(rig: Rig, monkeypatch, trigger) -> None:
    rig.to_running()
    before = rig.log[-1]
    assert before.state == State.RUNNING and before.wire_bar.max() > 0

    t = trigger(rig, monkeypatch)
    assert_vented_from(rig, t.index + 1, faults=t.faults, state=t.state)
    fault_events = [e for e in rig.loop.events if e[1] == "fault"]
    if t.state == State.FAULT:
        assert {n for e in fault_events for n in e[3]["fault"]} >= t.faults

    # The cause is gone, but the loop holds the safe state: recovery needs `reset`.
    t.undo()
    rig.cycle(30)
    assert rig.loop.state == t.state and all(rec.vented for rec in rig.log[-30:])
    assert not rig.call(wc.Arm()).ok
    assert not rig.call(wc.RunCircle("low")).ok
    assert rig.loop.state == t.state

    reply = rig.call(wc.Reset())
    assert reply.ok and set(reply.data["cleared"]) >= t.faults
    assert rig.loop.state == State.IDLE and rig.loop.faults == Fault.NONE
    rig.cycle(5)
    assert rig.call(wc.Arm()).ok
    assert rig.submit(start_trajectory(hold_trajectory(rig.loop))).ok
    rig.cycle(10)
    assert rig.loop.state == State.RUNNING, fault_names(int(rig.loop.faults))
    assert rig.log[-1].wire_bar.max() > 0


@pytest.mark.parametrize("cause", ["mocap-stale", "heartbeat-lost"])
def test_armed_checks_the_same_limits(rig: Rig, cause: str) -> None:
    rig.to_armed()
    if cause == "mocap-stale":
        rig.mocap_live = False
        expected = "MOCAP_STALE"
    else:
        rig.node.silent = True
        expected = "VALVE_HEARTBEAT"
    for _ in range(MAX_CYCLES):
        if rig.cycle().state != State.ARMED:
            break
    assert rig.loop.state == State.FAULT
    assert fault_names(int(rig.loop.faults)) == [expected]
    assert all(rec.vented for rec in rig.log)


def test_faults_of_one_cycle_accumulate_and_reset_clears_them_all(rig: Rig) -> None:
    """Mocap and node go quiet so that both limits run out in the same cycle."""
    rig.to_running()
    lim = rig.cfg.limits
    rig.node.silent = True
    lead_ns = ns(lim.valve_heartbeat_timeout_s - lim.mocap_stale_s)
    for _ in range(MAX_CYCLES):  # until the last heartbeat is `lead_ns` old
        rec = rig.cycle()
        if round(rig.driver.heartbeat_age_s(rec.now_ns) * 1e9) >= lead_ns:
            break
    assert round(rig.driver.heartbeat_age_s(rec.now_ns) * 1e9) == lead_ns
    rig.mocap_live = False  # the frame of this cycle was the last one
    for _ in range(MAX_CYCLES):
        if rig.cycle().state != State.RUNNING:
            break
    assert set(fault_names(int(rig.loop.faults))) == {"MOCAP_STALE", "VALVE_HEARTBEAT"}
    assert rig.log[-1].vented
    rig.mocap_live = True
    rig.node.silent = False
    rig.cycle(5)
    reply = rig.call(wc.Reset())
    assert set(reply.data["cleared"]) == {"MOCAP_STALE", "VALVE_HEARTBEAT"}
    assert rig.loop.faults == Fault.NONE


class FailingRecorder:
    """A recorder whose ring breaks: slot() raises (run() calls it after each cycle)."""

    def __init__(self) -> None:
        self.broken = False

    def slot(self):
        if self.broken:
            raise MemoryError("ring buffer gone")
        return None

    def commit(self) -> None:
        pass

    def event(self, kind: str, message: str, data: dict | None = None) -> None:
        pass


def test_exception_outside_the_cycle_still_faults_and_vents(rig: Rig) -> None:
    rig.to_running()
    recorder = FailingRecorder()
    rig.loop.recorder = recorder
    recorder.broken = True
    frames = rig.run(5)  # the loop survives the broken recorder and vents on its way out
    assert frames, "nothing was sent when the loop stopped"
    assert all(f.vent_request or not any(f.raw) for f in frames)
    assert rig.loop.cycle >= 5  # it kept cycling after the first exception
    assert rig.loop.state == State.FAULT
    assert "EXCEPTION" in fault_names(int(rig.loop.faults))


# -- non-finite controller output, the other ways ------------------------------------------------

def _nan_pose_frame(rig: Rig) -> None:
    quat = np.tile([0.0, 1.0, 0.0, 0.0], (3, 1))
    quat[2] = math.nan
    rig.mocap.publish(rig.now_ns, quat=quat)


def test_nan_state_faults_non_finite_within_two_cycles(rig: Rig) -> None:
    rig.to_running()
    rig.mocap_live = False
    _nan_pose_frame(rig)  # a NaN pose reaches the estimator: q and q' are NaN
    index = rig.cycle().index
    assert not np.isfinite(rig.loop.q).all()
    rig.mocap.quat[2] = [0.0, 1.0, 0.0, 0.0]
    rig.mocap_live = True
    assert_vented_from(rig, index + 1, faults={"NON_FINITE"})


def test_after_a_nan_state_reset_allows_running_again(rig: Rig) -> None:
    rig.to_running()
    rig.mocap_live = False
    _nan_pose_frame(rig)
    rig.cycle()
    rig.mocap.quat[2] = [0.0, 1.0, 0.0, 0.0]
    rig.mocap_live = True
    rig.cycle(20)  # good frames again, no gap
    assert rig.loop.state == State.FAULT
    assert rig.call(wc.Reset()).ok
    rig.cycle(5)
    assert rig.call(wc.Arm()).ok
    assert rig.submit(start_trajectory(hold_trajectory(rig.loop))).ok
    rig.cycle(10)
    assert rig.loop.state == State.RUNNING, fault_names(int(rig.loop.faults))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_reference_faults_and_its_output_is_never_commanded(rig: Rig,
                                                                         value: float) -> None:
    """A corrupted trajectory table reaches the compiled law: its step does not commit."""
    rig.to_running()
    p_before = rig.loop.p_cmd.copy()
    rig.loop.trajectory.table[:] = value
    index = rig.cycle().index
    np.testing.assert_array_equal(rig.loop.p_cmd, p_before)
    assert_vented_from(rig, index, faults={"NON_FINITE"})


# -- nothing above 1.2 bar on the bus -------------------------------------------------------------

class _ScriptedLaw:
    """A law step (an InPlaceCall's interface, not native): writes the scripted pressures
    and reports the scripted validity."""

    native = False

    def __init__(self, ctrl: ScriptedController) -> None:
        self.ctrl = ctrl

    def __call__(self) -> int:
        np.copyto(self.ctrl.p_bar, self.ctrl.p_next)
        return 1 if self.ctrl.finite_next else 0


class ScriptedController:
    """Stands in for the compiled Controller: its laws output whatever the test scripts."""

    n, nq, n_chambers, r = 2, 4, N_CHAMBERS, 1

    def __init__(self) -> None:
        self.law = "ac_task"
        self.a_hat, self.b_hat, self.s = np.zeros(1), np.zeros(4), np.zeros(4)
        self.p_bar = np.zeros(N_CHAMBERS)
        self.p_next = np.zeros(N_CHAMBERS)
        self.finite_next = True
        self.law_calls = {law: _ScriptedLaw(self) for law in LAWS}

    def select(self, law: str) -> None:
        self.law = law

    def bind_inputs(self, q, dq, ref, tip) -> None:
        pass  # reads nothing


_EDGES = [math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, 1e-3, 1.1975, 1.2,
          1.2000000000000002, 1.2025, 1.25, 1e308, -1e308]
any_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(_EDGES))
_SCALE = protocol.layout().pressure_scale_bar


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=st.lists(st.tuples(st.lists(any_float, min_size=N_CHAMBERS, max_size=N_CHAMBERS),
                                st.booleans()), min_size=1, max_size=6))
def test_no_controller_output_puts_more_than_1_2_bar_on_the_bus(steps) -> None:
    ctrl = ScriptedController()
    rig = Rig(ctrl, tag="limit")
    try:
        rig.to_armed()
        assert rig.submit(start_trajectory(hold_trajectory(rig.loop))).ok
        for values, finite in steps:
            was_running = rig.loop.state == State.RUNNING
            ctrl.p_next[:] = values
            ctrl.finite_next = finite
            rec = rig.cycle()
            all_finite = finite and all(math.isfinite(v) for v in values)
            if was_running and all_finite:  # what the controller asked for, within the limits
                expect = [min(v, LIMIT_BAR) if v > 0 else 0.0 for v in values]
                np.testing.assert_allclose(rec.wire_bar, expect, atol=_SCALE / 2 + 1e-12)
            elif was_running:  # any non-finite output is a fault: vented, whatever the flag
                assert rec.state == State.FAULT and rec.vented
        rig.node.step(rig.now_ns)
        assert rig.spy.all_frames
        for f in rig.spy.all_frames:
            assert all(0.0 <= b <= LIMIT_BAR for b in f.bar), f
        assert rig.node.counters["limit_errors"] == 0  # the node never saw one over its limit
        assert rig.node.setpoints_bar.max() <= LIMIT_BAR
    finally:
        rig.close()


def test_running_outputs_never_exceed_the_configured_limit(fresh_controller) -> None:
    from softarmd.daemon.config import DaemonConfig

    cfg = DaemonConfig.default().with_overrides({"limits": {"pressure_max_bar": 0.5}})
    ctrl = ScriptedController()
    rig = Rig(ctrl, cfg=cfg, tag="limit05")
    try:
        rig.to_armed()
        assert rig.submit(start_trajectory(hold_trajectory(rig.loop))).ok
        ctrl.p_next[:] = [1.2, 0.7, 0.5, 0.49, 1e9, -3.0]
        rec = rig.cycle()
        np.testing.assert_allclose(rec.wire_bar, [0.5, 0.5, 0.5, 0.49, 0.5, 0.0])
    finally:
        rig.close()


def test_scripted_controller_rig_is_armable() -> None:
    rig = Rig(ScriptedController(), tag="scripted")
    try:
        assert rig.submit(_arm_request).ok is False  # INIT: refused
        rig.to_armed()
        assert rig.loop.state == State.ARMED
    finally:
        rig.close()


@pytest.mark.parametrize("stage", ["before-arm", "while-armed"])
def test_missing_feedback_with_live_heartbeat_refuses_arm_and_faults_armed(rig: Rig,
                                                                          stage: str) -> None:
    """A node that sends NodeStatus but no feedback frames used to be armed and then fault
    as "vented on its own ... BOOT" on run; it is its own fault with its own message."""
    limit_cycles = round(rig.cfg.limits.valve_heartbeat_timeout_s / rig.cfg.loop.period_s)
    if stage == "before-arm":
        rig.to_idle()
        rig.node.silent_feedback = True
        rig.cycle(limit_cycles + 5)
        reply = rig.call(wc.Arm())
        assert not reply.ok and reply.reason.startswith("valve feedback missing"), reply.reason
        assert "NodeStatus heartbeat arrives" in reply.reason
        assert rig.loop.state == State.IDLE and rig.loop.faults == Fault.NONE
    else:
        rig.to_armed()
        rig.node.silent_feedback = True
        rig.cycle(limit_cycles + 5)
        assert rig.loop.state == State.FAULT
        assert fault_names(int(rig.loop.faults)) == ["VALVE_FEEDBACK"]
        messages = [e[2] for e in rig.loop.events if e[1] == "fault"]
        assert any(m.startswith("valve feedback missing") for m in messages), messages
    assert all(rec.vented for rec in rig.log[-limit_cycles:])
