"""A `run` while RUNNING is queued: planned from where the running trajectory ends, it takes
over in the cycle that one ends (no cycle lost, no stop in between), and stop, estop or a fault
drop it. On the simulated-clock rig (tests/test_daemon_rig.py); the netns rig measures the same
hand-over across processes (tests/integration/test_netns_handover.py)."""

from __future__ import annotations

import numpy as np
from test_daemon_rig import (  # noqa: F401  (fixtures)
    Rig,
    controller,
    fresh_controller,
    hold_trajectory,
    kinematics,
    rig,
)

from softarmd.daemon import ops
from softarmd.daemon.states import State
from softarmd.wire import commands as wc

HOLD_S = 0.2


def _queue(r: Rig, target_world, name: str = "second", duration_s: float = HOLD_S):
    traj = hold_trajectory(r.loop, target_world, duration_s)
    return r.submit(lambda lp, now: ops.run(lp, now, traj, name, {}))


def _tip(r: Rig) -> np.ndarray:
    return r.loop.R_wb @ r.loop.trajectory.x[-1] + r.loop.p_wb


def test_a_queued_run_takes_over_in_the_cycle_the_running_one_ends(rig: Rig) -> None:  # noqa: F811
    rig.to_running(hold_trajectory(rig.loop, duration_s=HOLD_S), settle_cycles=0)
    first_end = _tip(rig)
    target = first_end + np.array([0.01, 0.0, 0.0])
    reply = _queue(rig, target)
    assert reply.ok and reply.data["queued_after"] == "hold", reply
    assert 0 < reply.data["starts_in_s"] <= HOLD_S
    assert rig.loop.queued_name == "second"
    t0_first, start = rig.loop.t0_ns, len(rig.log)
    rig.cycle(round(1.5 * HOLD_S * 500))  # past the first one's end, before the second's
    lp = rig.loop
    assert all(r.state == State.RUNNING for r in rig.log[start:])  # never ARMED in between
    assert lp.trajectory_name == "second" and lp.queued_name is None
    assert lp.t0_ns == t0_first + round(HOLD_S * 1e9)  # its clock starts at the old end
    np.testing.assert_allclose(lp.xd_w, target, atol=1e-9)  # and tracks the new reference
    assert any("hold finished; running second" in m for _, k, m, _ in lp.events)
    rig.cycle(round(HOLD_S * 500) + 5)
    assert lp.state == State.ARMED and lp.trajectory is None


def test_a_second_queued_run_is_refused_and_the_first_kept(rig: Rig) -> None:  # noqa: F811
    rig.to_running(hold_trajectory(rig.loop, duration_s=HOLD_S), settle_cycles=0)
    assert _queue(rig, _tip(rig)).ok
    reply = _queue(rig, _tip(rig), name="third")
    assert not reply.ok and "already queued" in reply.reason and "second" in reply.reason
    assert rig.loop.queued_name == "second"


def test_stop_and_estop_drop_the_queued_run(rig: Rig) -> None:  # noqa: F811
    for cmd, after in ((wc.Stop(), State.ARMED), (wc.EStop(), State.ESTOP)):
        rig.to_running(hold_trajectory(rig.loop, duration_s=HOLD_S), settle_cycles=0)
        assert _queue(rig, _tip(rig)).ok
        assert rig.call(cmd).ok
        lp = rig.loop
        assert lp.state == after and lp.queued is None and lp.queued_name is None
        assert any("queued run second dropped" in m for _, k, m, _ in lp.events)
        rig.cycle(round(1.5 * HOLD_S * 500))
        assert lp.state == after and lp.trajectory is None  # it never starts
        if after == State.ESTOP:
            assert rig.call(wc.Reset()).ok


def test_a_run_command_while_running_is_planned_from_where_the_running_one_ends(
        rig: Rig) -> None:  # noqa: F811
    rig.to_running(hold_trajectory(rig.loop, duration_s=30.0), settle_cycles=0)
    end = _tip(rig)
    reply = rig.call(wc.RunCircle("low"))
    assert reply.ok, reply.reason
    assert reply.data["queued_after"] == "hold"
    np.testing.assert_allclose(reply.data["start_m"], end, atol=1e-9)  # not the measured tip
    assert rig.handler.status()["queued"] == "circle-low"
    assert rig.handler.status()["trajectory"] == "hold"
