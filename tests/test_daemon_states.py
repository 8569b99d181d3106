"""Lifecycle of the control loop: the transition table, the commands that walk it, and refusals
that say why and change nothing."""

# The shared fixtures are imported from test_daemon_rig; test arguments of the same name
# are how pytest hands them over, not redefinitions.
# ruff: noqa: F811

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from test_daemon_rig import (  # noqa: F401  (fixtures)
    FakeNotifier,
    Rig,
    controller,
    fresh_controller,
    hold_trajectory,
    kinematics,
    rig,
)

from softarmd.daemon.faults import Fault
from softarmd.daemon.states import ALLOWED, State, TransitionError, check_transition
from softarmd.wire import commands as wc

DOCUMENTED = {  # states.py's docstring, edge by edge
    (State.INIT, State.IDLE), (State.IDLE, State.ARMED), (State.ARMED, State.RUNNING),
    (State.RUNNING, State.ARMED), (State.ARMED, State.IDLE),
    *((s, State.FAULT) for s in State if s not in (State.FAULT, State.ESTOP)),
    *((s, State.ESTOP) for s in State if s != State.ESTOP),
    (State.FAULT, State.IDLE), (State.ESTOP, State.IDLE),
}


def test_transition_table_is_the_documented_one() -> None:
    allowed = {(src, dst) for src, dsts in ALLOWED.items() for dst in dsts}
    assert allowed == DOCUMENTED
    for src in State:
        for dst in State:
            if (src, dst) in DOCUMENTED:
                check_transition(src, dst)
            else:
                with pytest.raises(TransitionError, match=f"{src.name} to {dst.name}"):
                    check_transition(src, dst)


@pytest.mark.parametrize("src", list(State))
def test_refused_transition_changes_nothing(rig: Rig, src: State) -> None:
    loop = rig.loop
    for dst in State:
        if dst == src or dst in ALLOWED[src]:
            continue
        loop.state = src  # white box: stand the loop in `src`
        events = len(loop.events)
        with pytest.raises(TransitionError):
            loop.transition(dst, "test")
        assert loop.state == src
        assert len(loop.events) == events


def test_run_goes_from_init_to_idle_reports_ready_and_vents_on_exit(
        fresh_controller) -> None:
    notifier = FakeNotifier()
    r = Rig(fresh_controller, notifier=notifier)
    try:
        assert r.loop.state == State.INIT
        tail = r.run(40)
        assert r.loop.state == State.IDLE
        assert notifier.calls[0][0] == "ready"
        assert r.loop.cycle == 40
        assert all(rec.vented for rec in r.log)
        assert len(r.log) == 40
        assert len(tail) == 3 * 2  # what run() sent on its way out: 3 vents of both streams
        assert all(f.vent_request and not any(f.raw) for f in tail)
    finally:
        r.close()


def test_init_sends_vented_setpoints_and_refuses_arm(rig: Rig) -> None:
    rig.cycle(30)
    assert rig.loop.state == State.INIT
    assert all(rec.vented for rec in rig.log)
    reply = rig.call(wc.Arm())
    assert not reply.ok and "IDLE" in reply.reason and "INIT" in reply.reason
    assert rig.loop.state == State.INIT


def test_lifecycle_through_commands(rig: Rig) -> None:
    loop = rig.loop
    rig.to_idle()
    assert rig.call(wc.Arm()).data["state"] == "ARMED"
    rig.cycle(10)
    assert all(rec.vented for rec in rig.log[-10:])  # armed: live checks, vented valves

    reply = rig.call(wc.RunCircle("low"))
    assert reply.ok, reply.reason
    assert loop.state == State.RUNNING and loop.trajectory_name == "circle-low"
    status = rig.call(wc.Status()).data
    assert status["state"] == "RUNNING" and status["armed"] and status["trajectory"]

    assert rig.call(wc.Stop()).ok
    assert loop.state == State.ARMED and loop.trajectory is None
    assert rig.log[-1].vented  # the cycle that applied stop already sent 0 bar

    assert rig.call(wc.RunWaypoints(((0.05, 0.0, -0.25),), (1.0,))).ok
    assert loop.state == State.RUNNING
    assert rig.call(wc.Disarm()).data["state"] == "IDLE"  # from RUNNING, through ARMED
    assert loop.trajectory is None and rig.log[-1].vented

    assert rig.call(wc.Arm()).ok
    assert rig.call(wc.Disarm()).ok
    assert loop.state == State.IDLE
    names = [e[3]["to"] for e in loop.events if e[1] == "state"]
    assert names == ["IDLE", "ARMED", "RUNNING", "ARMED", "RUNNING", "ARMED", "IDLE",
                     "ARMED", "IDLE"]


def test_running_commands_pressure_and_a_finished_trajectory_returns_to_armed(
        rig: Rig) -> None:
    rig.to_running(hold_trajectory(rig.loop, duration_s=0.1), settle_cycles=0)
    rig.cycle(5)
    assert all(rec.wire_bar.max() > 0 for rec in rig.log[-5:])
    for _ in range(100):
        if rig.cycle().state != State.RUNNING:
            break
    assert rig.loop.state == State.ARMED
    assert rig.log[-1].vented
    assert any("finished" in e[2] for e in rig.loop.events)


def test_estop_from_running_then_reset_then_arm_again(rig: Rig) -> None:
    rig.to_running()
    reply = rig.call(wc.EStop())
    assert reply.ok and reply.data["state"] == "ESTOP"
    assert rig.log[-1].state == State.ESTOP and rig.log[-1].vented
    assert rig.loop.faults & Fault.ESTOP
    rig.cycle(5)
    assert rig.loop.state == State.ESTOP  # stays until reset, mocap and node alive or not
    reply = rig.call(wc.Reset())
    assert reply.ok and reply.data["cleared"] == ["ESTOP"]
    assert rig.loop.state == State.IDLE and rig.loop.faults == Fault.NONE
    assert rig.call(wc.Arm()).ok


def test_faults_while_in_estop_stay_in_estop_and_accumulate(rig: Rig) -> None:
    rig.to_armed()
    assert rig.call(wc.EStop()).ok
    rig.mocap_live = False
    rig.cycle(40)  # mocap would be stale, but ESTOP does not check; fault() directly:
    rig.loop.fault(Fault.MOCAP_STALE, "test")
    assert rig.loop.state == State.ESTOP
    assert rig.loop.faults == Fault.ESTOP | Fault.MOCAP_STALE
    assert all(rec.vented for rec in rig.log[-40:])


# -- refusals ------------------------------------------------------------------------------------

def _reach(rig: Rig, state: State) -> None:
    if state == State.INIT:
        rig.cycle(30)
    elif state == State.IDLE:
        rig.to_idle()
    elif state == State.ARMED:
        rig.to_armed()
    elif state == State.RUNNING:
        rig.to_running()
    elif state == State.FAULT:
        rig.to_armed()
        rig.mocap_live = False
        rig.cycle(40)
        rig.mocap_live = True
        rig.cycle(5)
    else:
        rig.to_armed()
        assert rig.call(wc.EStop()).ok
    assert rig.loop.state == state


def _queue_one(rig: Rig, then: wc.Command) -> wc.Command:
    _reach(rig, State.RUNNING)
    reply = rig.call(wc.RunCircle("low"))
    assert reply.ok and reply.data["queued_after"] == "hold", reply
    return then


def _snapshot(rig: Rig) -> tuple:
    lp = rig.loop
    return (lp.state, int(lp.faults), lp.trajectory_name if lp.trajectory else None,
            lp.queued_name, lp.controller_name, lp.controller.law, lp.controller.gains,
            len(lp.events))


def _stale_arm(rig: Rig) -> wc.Command:
    rig.to_idle()
    rig.mocap_live = False
    rig.cycle(40)
    return wc.Arm()


def _deaf_arm(rig: Rig) -> wc.Command:
    rig.to_idle()
    rig.node.silent = True
    rig.cycle(150)  # heartbeat timeout 0.2 s = 100 cycles
    return wc.Arm()


REFUSALS: list[tuple[str, Callable[[Rig], wc.Command], str]] = [
    ("arm-armed", lambda r: (_reach(r, State.ARMED), wc.Arm())[1], "needs state IDLE"),
    ("arm-running", lambda r: (_reach(r, State.RUNNING), wc.Arm())[1], "RUNNING"),
    ("arm-fault", lambda r: (_reach(r, State.FAULT), wc.Arm())[1], "FAULT"),
    ("arm-estop", lambda r: (_reach(r, State.ESTOP), wc.Arm())[1], "ESTOP"),
    ("arm-mocap-stale", _stale_arm, "mocap"),
    ("arm-no-heartbeat", _deaf_arm, "valve node"),
    ("run-idle", lambda r: (_reach(r, State.IDLE), wc.RunCircle("low"))[1], "needs state ARMED"),
    ("run-queued-twice", lambda r: _queue_one(r, wc.RunStar("low")), "already queued"),
    ("run-fault", lambda r: (_reach(r, State.FAULT), wc.RunCircle("low"))[1], "FAULT"),
    ("run-unreachable", lambda r: (_reach(r, State.ARMED),
                                   wc.RunWaypoints(((1.0, 0.0, -0.25),), (1.0,)))[1],
     "reachable"),
    ("stop-armed", lambda r: (_reach(r, State.ARMED), wc.Stop())[1], "needs state RUNNING"),
    ("stop-idle", lambda r: (_reach(r, State.IDLE), wc.Stop())[1], "IDLE"),
    ("disarm-idle", lambda r: (_reach(r, State.IDLE), wc.Disarm())[1], "IDLE"),
    ("disarm-fault", lambda r: (_reach(r, State.FAULT), wc.Disarm())[1], "FAULT"),
    ("disarm-estop", lambda r: (_reach(r, State.ESTOP), wc.Disarm())[1], "ESTOP"),
    ("reset-idle", lambda r: (_reach(r, State.IDLE), wc.Reset())[1], "needs state FAULT"),
    ("reset-armed", lambda r: (_reach(r, State.ARMED), wc.Reset())[1], "ARMED"),
    ("reset-running", lambda r: (_reach(r, State.RUNNING), wc.Reset())[1], "RUNNING"),
    ("select-running", lambda r: (_reach(r, State.RUNNING), wc.SelectController("ID"))[1],
     "RUNNING"),
    ("gains-invalid", lambda r: (_reach(r, State.ARMED), wc.SetGains((("alpha", 0.3),)))[1],
     "alpha"),
]


@pytest.mark.parametrize(("setup", "expect"), [(s, e) for _, s, e in REFUSALS],
                         ids=[name for name, _, _ in REFUSALS])
def test_refused_command_says_why_and_changes_nothing(rig: Rig, setup, expect: str) -> None:
    cmd = setup(rig)
    before = _snapshot(rig)
    was_running = rig.loop.state == State.RUNNING
    reply = rig.call(cmd)
    assert not reply.ok
    assert reply.reason and expect in reply.reason
    assert _snapshot(rig) == before
    rig.cycle(3)
    if was_running:  # a refusal does not interrupt a run
        assert rig.loop.state == State.RUNNING
        assert all(rec.wire_bar.max() > 0 for rec in rig.log[-3:])
    else:
        assert all(rec.vented for rec in rig.log[-3:])


def test_a_failing_request_is_answered_and_does_not_fault_the_loop(rig: Rig) -> None:
    rig.to_running()

    def broken(lp, now):
        raise KeyError("oops")

    reply = rig.submit(broken)
    assert not reply.ok and "KeyError" in reply.reason
    assert rig.loop.state == State.RUNNING and rig.loop.faults == Fault.NONE
    assert rig.log[-1].wire_bar.max() > 0


def test_select_controller_when_not_running_switches_the_law(rig: Rig) -> None:
    rig.to_armed()
    reply = rig.call(wc.SelectController("ID"))
    assert reply.ok
    assert rig.loop.controller_name == "ID" and rig.loop.controller.law == "id_task"
    assert rig.call(wc.SelectController("AC")).ok
    assert rig.loop.controller.law == "ac_task"
    np.testing.assert_array_equal(rig.log[-1].wire_bar, 0.0)


def test_status_right_after_a_command_shows_its_effect(rig: Rig) -> None:
    """Status is served from a short-lived snapshot; one asked right after a command's reply
    must not be the snapshot from before it (a client that reads RUNNING after its stop was
    answered sends stop again and never disarms)."""
    rig.to_idle()
    assert rig.call(wc.Arm()).ok
    assert rig.call(wc.RunCircle("low")).ok
    assert rig.call(wc.Status()).data["state"] == "RUNNING"
    assert rig.call(wc.Stop()).ok
    assert rig.call(wc.Status()).data["state"] == "ARMED"
    assert rig.call(wc.Disarm()).ok
    assert rig.call(wc.Status()).data["state"] == "IDLE"
