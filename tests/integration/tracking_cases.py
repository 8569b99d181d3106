"""The closed-loop cases, shared by the rigs that run them: SocketCAN vcan0 and the private
network namespace (test_vcan_tracking.py, test_netns_tracking.py), each with its thresholds.

- circle and star at the paper's high speed, tracked by the daemon: the tip error in its MCAP
  log is of the same order as the offline run of the same case (sim_bus.experiments.sim_loop,
  the daemon's loop on a simulated clock: same trajectory, controller, true plant, valves, mocap
  and loop rate);
- a payload added during a hold visibly disturbs it and is adapted to.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest

from softarmd.recording.metrics import tracking_metrics

from .procs import HOLD_POINT_M, Rig, read_until, select

TRAJECTORIES = ("circle", "star")
SPEED = "high"  # the shorter of the paper's two speeds: 38.6 s and 39.9 s
PAYLOAD_KG = 0.025  # the paper's largest payload
# Payload case (s): before the change, the transient after it, the late window.
BEFORE_S, TRANSIENT_S, SETTLE_S, LATE_S = 4.0, 4.0, 10.0, 4.0


@dataclass(frozen=True)
class Thresholds:
    """What "tracks like the offline simulation" and "adapted to" mean on one rig."""

    # Same order of error: within `factor` of the offline figure, or `slack_cm` above it.
    factor: float = 3.0
    slack_cm: float = 1.0
    # The payload visibly disturbs the hold: p95 of the first TRANSIENT_S > this x before.
    disturbed_p95: float = 2.0
    # Back to before's accuracy: late mean <= max(mean_factor x, + mean_cm) of before's,
    # late p95 <= max(p95_factor x, + p95_cm) of before's.
    mean_factor: float = 1.5
    mean_cm: float = 0.2
    p95_factor: float = 2.0
    p95_cm: float = 0.3

    def same_order(self, daemon_cm: float, offline_cm: float) -> bool:
        return (offline_cm / self.factor <= daemon_cm
                <= max(self.factor * offline_cm, offline_cm + self.slack_cm))


def require_realtime(rig: Rig) -> None:
    if not rig.pace.realtime:
        pytest.xfail(f"closed-loop figures need a plant that keeps real time; here "
                     f"{rig.pace.describe()}")


def offline_tracking(name: str, rate_hz: float, payload_change=None) -> dict[str, float]:
    """The same case offline: the daemon's loop on a simulated clock (sim_loop)."""
    from sim_bus.experiments.sim_loop import Scenario, run
    from softarmd.trajectory import paper_trajectory

    log = run(Scenario(paper_trajectory(name, SPEED), rate_hz=rate_hz,
                       payload_change=payload_change))
    return log.tracking()


def tracks_like_the_offline_simulation(rig: Rig, th: Thresholds) -> list[str]:
    """Runs circle and star, asserts against the offline run; the report lines."""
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
                      f"{m['max_commanded_bar']:.2f} bar, missing cycles "
                      f"{m['missing_cycles']}, overruns {m['overruns']}")
        assert m["missing_cycles"] == 0, report[-1]
        assert m["max_commanded_bar"] <= 1.2, report[-1]
        # Mean and RMS: the maximum is one cycle's worth, a scheduling hiccup of the host
        # (1.5 cm for 0.14 cm offline seen in-process), so it is reported, not compared.
        assert th.same_order(m["mean_error_cm"], ref["mean_error_cm"]), report[-1]
        assert th.same_order(m["rms_error_cm"], ref_rms), report[-1]
    print("\n".join(report))
    return report


def _window(c: dict, t0_ns: int, t1_ns: int) -> np.ndarray:
    """Tip errors [cm] of the RUNNING cycles recorded in [t0, t1)."""
    running = c["state"] == list(c["state_names"]).index("RUNNING")
    sel = running & (c["t_mono_ns"] >= t0_ns) & (c["t_mono_ns"] < t1_ns)
    err = np.linalg.norm(c["x"][sel] - c["x_d"][sel], axis=1) * 100.0
    return err[np.isfinite(err)]


def payload_added_mid_hold_is_adapted_to(rig: Rig, th: Thresholds) -> str:
    """25 g added 4 s into a hold: disturbed, then back; the report line."""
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
    assert p95[1] > th.disturbed_p95 * p95[0], text
    # ... and the adaptive controller got back to its accuracy before the change.
    assert late.mean() <= max(th.mean_factor * before.mean(), before.mean() + th.mean_cm), text
    assert p95[2] <= max(th.p95_factor * p95[0], p95[0] + th.p95_cm), text
    return text
