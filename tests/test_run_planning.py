"""Issue 8, items 1-3 on the rig: a run is planned off the command path, estop/stop/disarm are
answered and vent while it plans (and cancel it), references beyond the limits are refused,
and nothing starts once the requester's timeout has passed."""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future
from dataclasses import replace

import numpy as np
import pytest
from test_daemon_rig import REAL_TIME_BOUND_S, Rig, controller, fresh_controller, kinematics, rig

from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.planner import WORKER_NICE, PlanRequest, ProcessPlanner, ThreadPlanner, plan
from softarmd.daemon.states import State
from softarmd.wire import commands as wc

__all__ = ["controller", "fresh_controller", "kinematics", "rig"]  # fixtures used here

TIP = (0.0, 0.0, -0.27)  # the rig's straight hanging tip (world)


class GatedPlanner:
    """A planner whose plans finish when the test says so (with a real plan, or an error)."""

    def __init__(self, model) -> None:
        self.model = model
        self.generation = 0
        self.requests: list[tuple[PlanRequest, Future]] = []

    def submit(self, req: PlanRequest):
        fut: Future = Future()
        self.requests.append((req, fut))
        return fut

    def finish(self, k: int = -1) -> None:
        """Resolve plan k from a thread of its own, as a real planner does (its callback
        waits for the loop, which the test thread drives)."""
        req, fut = self.requests[k]
        result = plan(req, self.model)
        threading.Thread(target=fut.set_result, args=(result,), daemon=True).start()

    def cancel(self) -> None:
        self.generation += 1

    def close(self) -> None:
        pass


def _settle(rig: Rig, fut: Future) -> wc.Reply:
    """Cycle the loop until the Future reply resolves (bounded)."""
    t_end = time.monotonic() + REAL_TIME_BOUND_S
    while not fut.done():
        assert time.monotonic() < t_end, "the run got no reply"
        rig.cycle()
        time.sleep(1e-4)
    return fut.result()


@pytest.fixture
def gated(rig: Rig, kinematics):
    planner = GatedPlanner(kinematics)
    rig.handler.planner = planner
    return planner


@pytest.mark.parametrize("verb", ["estop", "stop", "disarm"])
def test_safety_commands_answer_and_vent_while_a_run_plans_and_cancel_it(
        rig: Rig, gated: GatedPlanner, verb: str) -> None:
    rig.to_armed()
    pending = rig.handler(wc.RunCircle("high"))
    assert isinstance(pending, Future) and not pending.done()  # the callback thread is free
    # Only one plan in flight.
    second = rig.handler(wc.RunStar("low"))
    assert isinstance(second, wc.Reply) and not second.ok and "already being planned" in \
        second.reason
    assert rig.call(wc.Status()).data["planning"] == "circle-high"
    cmd = {"estop": wc.EStop(), "stop": wc.Stop(), "disarm": wc.Disarm()}[verb]
    reply = rig.call(cmd)
    assert reply.ok, reply.reason
    want = {"estop": State.ESTOP, "stop": State.ARMED, "disarm": State.IDLE}[verb]
    assert rig.loop.state == want and rig.log[-1].vented
    # The plan finishes afterwards: its result is discarded, nothing starts.
    gated.finish(0)
    late = _settle(rig, pending)
    assert not late.ok and "cancelled" in late.reason
    rig.cycle(5)
    assert rig.loop.state == want and rig.loop.trajectory is None
    assert all(rec.vented for rec in rig.log[-5:])


def test_a_finished_plan_starts_between_cycles_and_the_reply_says_how(
        rig: Rig, gated: GatedPlanner) -> None:
    rig.to_armed()
    pending = rig.handler(wc.RunWaypoints(((0.05, 0.0, -0.25),), (1.0,)))
    rig.cycle(3)
    assert rig.loop.state == State.ARMED  # nothing moves before the plan is in
    gated.finish()
    reply = _settle(rig, pending)
    assert reply.ok, reply.reason
    assert rig.loop.state == State.RUNNING
    d = reply.data
    assert d["trajectory"] == "waypoints" and d["duration_s"] > d["path_start_s"] > 2.0
    np.testing.assert_allclose(d["start_m"], TIP, atol=1e-3)  # approach from the measured tip
    assert d["plan_s"] >= 0


ISSUE_REPRODUCTIONS = {
    # Issue 8 item 2: a point 29 cm outside the workspace between 0.25 s reachability samples.
    "excursion": wc.RunWaypoints((TIP, TIP, (0.3, 0.0, -0.1), TIP), (0.0, 0.05, 0.125, 0.2)),
    # 2 ms bang-bang steps of 4 cm.
    "bang-bang": wc.RunWaypoints(tuple((0.04 * (k % 2), 0.0, -0.26) for k in range(20)),
                                 tuple(1.0 + 0.002 * k for k in range(20))),
    # Issue 8 item 1: the 3600 s, 1.9 m waypoint pair (refused up front, nothing planned).
    "absurd": wc.RunWaypoints(((0.12, 0.0, -0.23), (1.9, 1.9, -1.9)), (0.0, 3600.0)),
}


@pytest.mark.parametrize("cmd", list(ISSUE_REPRODUCTIONS.values()),
                         ids=list(ISSUE_REPRODUCTIONS))
def test_issue_reproductions_are_refused_with_a_reason(rig: Rig, cmd) -> None:
    rig.to_armed()
    reply = rig.call(cmd)
    assert not reply.ok
    assert "limit" in reply.reason or "reachable" in reply.reason, reply.reason
    rig.cycle(3)
    assert rig.loop.state == State.ARMED and rig.loop.trajectory is None


def test_absurd_run_is_refused_before_any_planning(rig: Rig, gated: GatedPlanner) -> None:
    rig.to_armed()
    reply = rig.handler(ISSUE_REPRODUCTIONS["absurd"])
    assert isinstance(reply, wc.Reply) and not reply.ok
    assert "trajectory_duration_max_s" in reply.reason
    assert gated.requests == []


def test_a_run_whose_requester_gave_up_during_planning_does_not_start(
        rig: Rig, gated: GatedPlanner) -> None:
    rig.to_armed()
    cmd = replace(wc.RunCircle("low"), timeout_s=0.05,
                  deadline_ns=time.monotonic_ns() + 50_000_000)
    pending = rig.handler(cmd)
    time.sleep(0.06)
    gated.finish()
    reply = _settle(rig, pending)
    assert not reply.ok and "timeout" in reply.reason
    assert rig.loop.state == State.ARMED and rig.loop.trajectory is None


@pytest.mark.parametrize("cmd", [wc.Arm(), wc.SelectController("ID"), wc.ResetAdaptation(),
                                 wc.RunCircle("low")])
def test_an_expired_command_changes_nothing(rig: Rig, cmd) -> None:
    rig.to_idle() if isinstance(cmd, wc.Arm) else rig.to_armed()
    before = (rig.loop.state, rig.loop.controller_name)
    late = replace(cmd, timeout_s=1.0, deadline_ns=time.monotonic_ns() - 1)
    reply = rig.call(late)
    assert not reply.ok and "timeout" in reply.reason and "nothing was done" in reply.reason
    assert (rig.loop.state, rig.loop.controller_name) == before


def test_estop_is_carried_out_even_when_late(rig: Rig) -> None:
    rig.to_running()
    reply = rig.call(replace(wc.EStop(), timeout_s=1.0, deadline_ns=time.monotonic_ns() - 1))
    assert reply.ok and rig.loop.state == State.ESTOP and rig.log[-1].vented


def test_the_thread_planner_cancels_within_a_batch(kinematics) -> None:
    planner = ThreadPlanner(kinematics)
    try:
        req = PlanRequest("star", "low")
        fut = planner.submit(req)
        planner.cancel()
        with pytest.raises(Exception) as info:
            fut.result(timeout=REAL_TIME_BOUND_S)
        assert type(info.value).__name__ == "PlanCancelled"
        ok = planner.submit(PlanRequest("circle", "high"))
        assert ok.result(timeout=60).name == "circle-high"
    finally:
        planner.close()


def test_a_measured_start_just_outside_the_model_is_snapped_onto_it(kinematics) -> None:
    # Hanging straight, the tip is on the edge of the model's reach (0.27 m from the base):
    # 3 mm further out (noise, a stretched arm) the approach is planned from the closest
    # reachable tip instead of being refused; 3 cm out, the start is refused, saying why.
    beyond = plan(PlanRequest("circle", "low", rest_m=(0.0, 0.0, -0.273)), kinematics)
    assert np.linalg.norm(beyond.base.x[0]) <= 0.27 + 1e-6
    assert np.linalg.norm(beyond.base.x[0] - [0.0, 0.0, 0.273]) < 4e-3
    inside = plan(PlanRequest("circle", "low", rest_m=(0.01, 0.0, -0.265)), kinematics)
    np.testing.assert_allclose(inside.base.x[0], [0.01, 0.0, 0.265], atol=1e-9)
    with pytest.raises(ValueError, match=r"measured tip .* outside the model's reachable"):
        plan(PlanRequest("circle", "low", rest_m=(0.0, 0.0, -0.30)), kinematics)


@pytest.mark.parametrize(("realtime", "nice"), [(True, 0), (False, WORKER_NICE)])
def test_the_planner_worker_runs_batch_at_its_niceness(realtime: bool, nice: int) -> None:
    """A real-time daemon's worker plans at nice 0 (its FIFO threads preempt it anyway);
    without real time it stays below the daemon's threads."""
    planner = ProcessPlanner(DaemonConfig.default().arm.params(), realtime=realtime)
    try:
        worker = planner._pool.submit(os.sched_getscheduler, 0).result(timeout=120)
        niceness = planner._pool.submit(os.getpriority, os.PRIO_PROCESS, 0).result(timeout=60)
    finally:
        planner.close()
    assert (worker, niceness) == (os.SCHED_BATCH, nice)
