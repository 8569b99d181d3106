"""The daemon's ControlLoop on the simulated clock (sim_bus.experiments.sim_loop): it tracks as
documented, ends a run where the loop ends it, runs the loop's own safety checks against faults
injected in the simulated valves and mocap, and its simulated devices keep the wire's rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from drivers.setpoint_encoder import SetpointEncoder
from sim_bus.experiments.gain_search import grid_points, parse_grid, pid_config
from sim_bus.experiments.payload_step import recovery
from sim_bus.experiments.sim_devices import NODE_WATCHDOG_S, SimValves
from sim_bus.experiments.sim_loop import (
    RunLog,
    Scenario,
    SimLoop,
    controller_for,
    make_plant,
    run,
    scenario_config,
)
from sim_bus.plant import true_params
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.states import State
from softarmd.trajectory import Trajectory, circle

LIMIT_BAR = 1.2
RUN_S = 20.0  # 13.9 s of approach, then 6 s of the slow circle


def _head(traj: Trajectory, seconds: float) -> Trajectory:
    n = int(seconds / traj.dt) + 1
    return Trajectory(traj.name, traj.dt, traj.x[:n], traj.v[:n], traj.a[:n], traj.path_start_s)


@pytest.fixture(scope="module")
def ac_run():
    return run(Scenario(_head(circle("low"), RUN_S), controller="AC", payload_kg=0.025))


def test_ac_on_the_slow_circle_within_the_documented_figures(ac_run) -> None:
    # docs/control.md, Table II: AC on the slow circle, 25 g: mean 0.06, max 0.11 cm (whole
    # path). Allow 2x for the shorter path and for the law's changes.
    m = ac_run.tracking()
    assert ac_run.end_state == "ARMED" and ac_run.faults == []
    assert m["mean_error_cm"] <= 0.12, m
    assert m["max_error_cm"] <= 0.25, m
    assert m["max_commanded_bar"] <= LIMIT_BAR
    assert m["saturated_fraction"] == 0.0
    # What the loop saw (the mocap tip) is what the plant did, within mocap noise and lag.
    assert abs(m["mean_error_measured_cm"] - m["mean_error_cm"]) < 0.1, m


def test_the_run_ends_where_the_loop_ends_it(ac_run) -> None:
    # Every RUNNING cycle of the trajectory, one period apart, then the loop's own ARMED.
    dt = 1 / 500
    traj_s = _head(circle("low"), RUN_S).duration_s
    assert ac_run.t[0] == 0.0
    np.testing.assert_allclose(np.diff(ac_run.t), dt, atol=1e-12)
    assert abs(ac_run.t[-1] - traj_s) <= dt
    assert np.isfinite(ac_run.x_d).all() and np.isfinite(ac_run.q).all()


def _sim(**kw) -> SimLoop:
    sc = Scenario(_head(circle("low"), 4.0))
    cfg = scenario_config(sc)
    sim = SimLoop(cfg, make_plant("pcc", true_params(0.0)), capacity_s=10.0, **kw)
    sim.start()
    assert sim.arm().ok
    assert sim.run(sc.trajectory).ok
    return sim


def _until_fault(sim: SimLoop, max_s: float) -> float:
    """Cycles until the loop leaves RUNNING; returns the simulated seconds it took."""
    t0 = sim.now_ns
    sim.until_finished(max_s)
    return (sim.now_ns - t0) * 1e-9


def _assert_vented_fault(sim: SimLoop, fault: Fault) -> None:
    lp = sim.loop
    assert lp.state == State.FAULT, lp.events
    assert set(fault_names(int(fault))) <= set(fault_names(int(lp.faults))), lp.events
    sim.cycles(5)
    c = sim.recorder.cycles()
    assert np.all(c["pressure_cmd_bar"][-5:] == 0.0)
    assert np.all(sim.valves.setpoint_bar == 0.0)  # the node was told 0 bar


def test_the_wall_clock_is_the_simulated_one() -> None:
    sim = _sim()
    sim.cycles(500)
    lp = sim.loop
    # Mocap frame -> the setpoints that answer it: the mocap's latency plus at most a cycle.
    e2e = lp.e2e_ns[:lp.e2e_count] * 1e-9
    lat = sim.mocap.model.cfg.latency_s
    assert lp.e2e_count > 50
    assert (e2e >= lat - 1e-9).all() and (e2e <= lat + 2 / 500 + 1e-9).all(), e2e
    kinds = [m for k, m, _ in sim.recorder.events if k == "state"]
    assert [k.split(":")[0] for k in kinds] == ["INIT -> IDLE", "IDLE -> ARMED",
                                                 "ARMED -> RUNNING"]


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(at_s=st.floats(0.2, 1.5), chamber=st.integers(0, 5))
def test_a_stuck_valve_is_caught_by_the_pressure_tracking_check(at_s: float,
                                                                 chamber: int) -> None:
    sim = _sim()
    sim.cycles(round(at_s * 500))
    assert sim.loop.state == State.RUNNING
    # The chamber holds 1.2 bar, far from anything the approach commands.
    sim.valves.stuck[chamber] = LIMIT_BAR
    lim = sim.cfg.limits
    took = _until_fault(sim, 3.0)
    _assert_vented_fault(sim, Fault.PRESSURE_TRACKING)
    # The loop's rule: more than pressure_tracking_time_s of it (the measured pressure arrives
    # at the node's 100 Hz, and the lag of the commanded pressure toward 1.2 bar can add time).
    assert lim.pressure_tracking_time_s < took < lim.pressure_tracking_time_s + 0.1, took


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(at_s=st.floats(0.2, 1.5))
def test_a_silent_node_is_caught_by_the_heartbeat_check(at_s: float) -> None:
    sim = _sim()
    sim.cycles(round(at_s * 500))
    sim.valves.silent = True
    took = _until_fault(sim, 2.0)
    _assert_vented_fault(sim, Fault.VALVE_HEARTBEAT)
    hb = sim.cfg.limits.valve_heartbeat_timeout_s
    assert hb - 0.05 < took <= hb + 2 / 500, took  # the last heartbeat is <= 50 ms old


def test_stale_and_frozen_mocap_are_caught() -> None:
    sim = _sim()
    sim.cycles(300)
    sim.mocap.model.silent = True
    took = _until_fault(sim, 1.0)
    _assert_vented_fault(sim, Fault.MOCAP_STALE)
    assert took <= sim.cfg.limits.mocap_stale_s + 2 / 120 + 2 / 500
    sim = _sim()
    sim.cycles(300)
    sim.mocap.model.frozen = sim.mocap.last_frame  # the tracker repeats one frame
    took = _until_fault(sim, 1.0)
    _assert_vented_fault(sim, Fault.MOCAP_FROZEN)
    assert took < 0.15  # six identical frames at 120 Hz, plus what was in flight


def test_the_node_watchdog_vents_when_setpoints_stop() -> None:
    v = SimValves(6, period_s=0.002)
    for k in range(10):
        v.now_ns = k * 2_000_000
        v.write(np.full(6, 0.5))
        v.advance()
        v.poll(v.now_ns)
    assert not v.node_reports_vented and v.setpoint_bar.max() == 0.5
    v.now_ns += round((NODE_WATCHDOG_S + 0.004) * 1e9)
    v.advance()
    v.poll(v.now_ns + 10_000_000)
    assert v.node_reports_vented and v.setpoint_bar.max() == 0.0


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, 6, elements=st.floats(allow_nan=True, allow_infinity=True,
                                                 width=64)))
def test_setpoints_keep_the_wire_rules(p: np.ndarray) -> None:
    # Whatever the loop writes, the node applies what the driver's encoder would put on the
    # wire: finite, in [0, 1.2] bar, on the DBC's scale.
    v = SimValves(6, period_s=0.002, limit_bar=LIMIT_BAR)
    v.write(p)
    enc = SetpointEncoder(LIMIT_BAR)
    expected = [enc.to_raw(float(x)) * enc.scale_bar for x in p]
    np.testing.assert_allclose(v.setpoint_bar, expected, rtol=0, atol=1e-12)
    assert np.isfinite(v.setpoint_bar).all()
    assert (v.setpoint_bar >= 0).all() and (v.setpoint_bar <= LIMIT_BAR + 1e-12).all()
    assert not math.isnan(float(v.advance().max()))


# -- the studies built on run(): payload-step recovery, the baseline's gain grid ---------------
def _step_log(steady_cm: float, high_s: float, dt: float = 0.002) -> RunLog:
    """A run whose error is steady_cm, 3x that for high_s after t = 2 s, then steady again."""
    t = np.arange(0.0, 8.0, dt)
    err = np.where((t >= 2.0) & (t < 2.0 + high_s), 3.0, 1.0) * steady_cm / 100.0
    x = np.zeros((t.size, 3))
    x[:, 0] = err
    z = np.zeros((t.size, 3))
    return RunLog(t, x, z, z, z, np.zeros((t.size, 1)), path_start_s=0.5)


@settings(max_examples=25, deadline=None)
@given(steady=st.floats(0.01, 2.0), high_s=st.floats(0.0, 4.0))
def test_a_recovery_ends_with_the_last_window_above_the_factor(steady: float,
                                                               high_s: float) -> None:
    res = recovery(_step_log(steady, high_s), 2.0, window_s=0.5, factor=1.5)
    assert res["steady_cm"] == pytest.approx(steady)
    assert res["windows"] == 12
    # Window k (0.5 s from the change) is above 1.5x steady when more than 0.125 s of it is
    # at 3x, so the last such window is the one where high_s - 0.5 k last exceeds 0.125.
    assume(abs((high_s - 0.125) % 0.5) > 0.01)
    last = math.floor((high_s - 0.125) / 0.5) if high_s > 0.125 else -1
    assert res["recovered_s"] == pytest.approx(0.5 * (last + 1))


@given(grid=st.dictionaries(st.sampled_from(["Kp", "Ki", "Kd", "i_max"]),
                            st.lists(st.floats(0.0, 100.0), min_size=1, max_size=3),
                            min_size=1))
def test_the_gain_grid_is_every_combination_into_the_daemon_config(grid: dict) -> None:
    text = ";".join(f"{k}={':'.join(repr(v) for v in vals)}" for k, vals in grid.items())
    parsed = parse_grid(text)
    assert parsed == {k: tuple(v) for k, v in grid.items()}
    points = grid_points(parsed, {"i_max": 0.5} if "i_max" not in grid else None)
    assert len(points) == math.prod(len(v) for v in grid.values())
    assert len({tuple(sorted(p.items())) for p in points}) <= len(points)
    for p in points[:3]:
        gains = pid_config(p).controller.pid.gains()
        for k, v in p.items():
            assert getattr(gains, k) == v


def test_the_tip_ablation_reaches_the_controller() -> None:
    cfg = scenario_config(Scenario(_head(circle("low"), 1.0)))
    assert controller_for(cfg, "model").tip_source == "model"
    assert controller_for(cfg).tip_source == "measured"
    with pytest.raises(ValueError, match="tip_source"):
        run(Scenario(_head(circle("low"), 1.0), tip_source="model"),
            controller=controller_for(cfg))
