"""Full runs on real SocketCAN: the daemon and the virtual plant as separate processes.

The circle and the star at the paper's high speed, tracked by the daemon over vcan and
loopback Zenoh, give the same order of tip error in the daemon's MCAP log as the in-process
simulation of the same case (sim_bus.experiments.closed_loop: same trajectory, controller,
true plant, valves, mocap and loop rate); and a payload added during a hold is adapted to.

Closed-loop figures mean something only when the plant and the loop keep real time. The
emulated guest cannot (its software floating point makes one 4 ms plant step cost more than
4 ms; docs/integration.md): the cases are marked `realtime`, which the guest deselects, and a
host whose rig measures slower than real time ends them as xfail with the measured pace.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from softarmd.recording.metrics import tracking_metrics

from .procs import (
    HOLD_POINT_M,
    Rig,
    RigTiming,
    log_root,
    read_until,
    select,
)

pytestmark = pytest.mark.vcan

TRAJECTORIES = ("circle", "star")
SPEED = "high"  # the shorter of the paper's two speeds: 38.6 s and 39.9 s
# "Same order of error": within a factor 3 of the offline figure, or 1 cm above it.
FACTOR = 3.0
SLACK_CM = 1.0
PAYLOAD_KG = 0.025  # the paper's largest payload
# Payload case (s): before the change, the transient after it, the late window.
BEFORE_S, TRANSIENT_S, SETTLE_S, LATE_S = 4.0, 4.0, 10.0, 4.0


@pytest.fixture(scope="module")
def rig(vcan_channel: str, io_timeout_s: float, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("tracking")
    # The guest cannot track (see require_realtime): there the arm only hangs at rest.
    r = Rig(channel=vcan_channel, timing=RigTiming.current(moving=False),
            io_timeout_s=io_timeout_s,
            workdir=workdir, log_dir=log_root(workdir) / "tracking",
            prefix=f"softarm/vcan-tracking-{os.getpid()}")
    try:
        r.start()
        r.measure_pace()
        print(f"tracking rig: {r.pace.describe()}")
        yield r
    finally:
        r.close()


def require_realtime(rig: Rig) -> None:
    if not rig.pace.realtime:
        pytest.xfail(f"closed-loop figures need a plant that keeps real time; here "
                     f"{rig.pace.describe()}")


def offline_tracking(name: str, rate_hz: float, payload_change=None) -> dict[str, float]:
    """The in-process simulation of the same case (sim_bus.experiments.closed_loop)."""
    from sim_bus.experiments.closed_loop import Scenario, run
    from softarmd.trajectory import paper_trajectory

    log = run(Scenario(paper_trajectory(name, SPEED), rate_hz=rate_hz,
                       payload_change=payload_change))
    return log.tracking()


def same_order(daemon_cm: float, offline_cm: float) -> bool:
    return offline_cm / FACTOR <= daemon_cm <= max(FACTOR * offline_cm, offline_cm + SLACK_CM)


@pytest.mark.realtime  # deselected in the emulated guest, see .ci/vcan/in-guest
def test_circle_and_star_track_like_the_offline_simulation(rig: Rig) -> None:
    require_realtime(rig)
    rig.recover()
    rig.arm()
    runs = []
    for name in TRAJECTORIES:
        t0 = time.monotonic_ns()
        data = rig.run(name, speed=SPEED)
        st = rig.wait_state("ARMED", "FAULT", "IDLE",
                            timeout_s=data["duration_s"] + rig.io_timeout_s)
        assert st["state"] == "ARMED", f"{name}: ended {st['state']} {st['faults']}"
        runs.append((name, t0, time.monotonic_ns(), data))
    log = read_until(rig.record_dir, runs[-1][2], rig.io_timeout_s)
    c = log.cycles
    running = c["state"] == list(c["state_names"]).index("RUNNING")
    report = []
    for name, t0, t1, data in runs:
        seg = running & (c["t_mono_ns"] >= t0) & (c["t_mono_ns"] <= t1)
        assert seg.any(), f"{name}: no RUNNING cycle recorded"
        t_start = int(c["t_mono_ns"][seg][0])
        on_path = seg & (c["t_mono_ns"] >= t_start + data["path_start_s"] * 1e9)
        m = tracking_metrics(select(c, on_path))
        ref = offline_tracking(name, rig.timing.rate_hz)
        ref_rms = math.hypot(ref["mean_error_cm"], ref["std_error_cm"])
        report.append(f"{name}-{SPEED}: daemon mean {m['mean_error_cm']:.2f} rms "
                      f"{m['rms_error_cm']:.2f} max {m['max_error_cm']:.2f} cm over "
                      f"{m['cycles']} cycles, offline mean {ref['mean_error_cm']:.2f} rms "
                      f"{ref_rms:.2f} max {ref['max_error_cm']:.2f} cm; p_max "
                      f"{m['max_pressure_cmd_bar']:.2f} bar, missing cycles "
                      f"{m['missing_cycles']}, overruns {m['overruns']}")
        assert m["missing_cycles"] == 0, report[-1]
        assert m["max_pressure_cmd_bar"] <= 1.2, report[-1]
        # Mean and RMS: the maximum is one cycle's worth, a scheduling hiccup of the host
        # (1.5 cm for 0.14 cm offline seen in-process), so it is reported, not compared.
        assert same_order(m["mean_error_cm"], ref["mean_error_cm"]), report[-1]
        assert same_order(m["rms_error_cm"], ref_rms), report[-1]
    print("\n".join(report))


def _window(c: dict, t0_ns: int, t1_ns: int) -> np.ndarray:
    """Tip errors [cm] of the RUNNING cycles recorded in [t0, t1)."""
    running = c["state"] == list(c["state_names"]).index("RUNNING")
    sel = running & (c["t_mono_ns"] >= t0_ns) & (c["t_mono_ns"] < t1_ns)
    err = np.linalg.norm(c["x"][sel] - c["x_d"][sel], axis=1) * 100.0
    return err[np.isfinite(err)]


@pytest.mark.realtime  # deselected in the emulated guest, see .ci/vcan/in-guest
def test_payload_added_mid_hold_is_adapted_to(rig: Rig) -> None:
    require_realtime(rig)
    rig.recover()
    rig.arm()
    hold_s = BEFORE_S + TRANSIENT_S + SETTLE_S + LATE_S + 4.0
    data = rig.run_hold(HOLD_POINT_M, hold_s)
    # Wait until the approach is over and the hold has settled for the "before" window.
    tele = rig.telemetry.wait_for(
        lambda s: s["state"] in ("IDLE", "FAULT", "ESTOP") or (
            s["state"] == "RUNNING"
            and (s.get("trajectory_t") or 0.0) >= data["path_start_s"] + BEFORE_S),
        data["path_start_s"] + rig.io_timeout_s)
    assert tele is not None and tele["state"] == "RUNNING", tele
    t_change = time.monotonic_ns()
    reply = rig.fault("payload", kg=PAYLOAD_KG)
    assert reply.ok and reply.data["payload_kg"] == PAYLOAD_KG, reply
    try:
        time.sleep(TRANSIENT_S + SETTLE_S + LATE_S)
        t_end = time.monotonic_ns()
        st = rig.status()
        assert st["state"] == "RUNNING", st
        log = read_until(rig.record_dir, t_end, rig.io_timeout_s)
    finally:
        rig.fault("payload", kg=0.0)
        rig.recover()
    s_ns = 1e9
    before = _window(log.cycles, int(t_change - BEFORE_S * s_ns), t_change)
    transient = _window(log.cycles, t_change, int(t_change + TRANSIENT_S * s_ns))
    late = _window(log.cycles, int(t_end - LATE_S * s_ns), t_end)
    p95 = [float(np.percentile(w, 95)) if w.size else math.nan
           for w in (before, transient, late)]
    text = (f"payload {PAYLOAD_KG * 1000:.0f} g added mid-hold: error before mean "
            f"{before.mean():.3f} p95 {p95[0]:.3f} cm; first {TRANSIENT_S:g} s mean "
            f"{transient.mean():.3f} p95 {p95[1]:.3f} max {transient.max():.3f} cm; last "
            f"{LATE_S:g} s mean {late.mean():.3f} p95 {p95[2]:.3f} cm")
    print(text)
    assert min(before.size, transient.size, late.size) > 10, text
    # The payload visibly disturbed the hold (else the case proves nothing) ...
    assert p95[1] > 2 * p95[0], text
    # ... and the adaptive controller got back to its accuracy before the change.
    assert late.mean() <= max(1.5 * before.mean(), before.mean() + 0.2), text
    assert p95[2] <= max(2.0 * p95[0], p95[0] + 0.3), text
