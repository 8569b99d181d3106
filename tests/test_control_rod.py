"""AC on the independent rod plant (not constant curvature): closed on the measured tip it meets
the issue's circle target where the former law, closed on the estimate's PCC tip, cannot. Both
run in the daemon's loop on a simulated clock (sim_bus.experiments.sim_loop)."""

from __future__ import annotations

import pytest

from sim_bus.experiments.sim_loop import Scenario, run
from softarmd.model import PRESSURE_LIMIT_BAR
from softarmd.trajectory import Trajectory, circle

# The approach from the straight pose (13.9 s), then 4 s of the paper's slow circle.
RUN_S = 18.0


def _short_circle() -> Trajectory:
    full = circle("low")
    n = int(RUN_S / full.dt) + 1
    return Trajectory(full.name, full.dt, full.x[:n], full.v[:n], full.a[:n], full.path_start_s)


@pytest.mark.slow
def test_ac_on_the_measured_tip_meets_the_rod_circle_target() -> None:
    traj = _short_circle()
    out = {}
    for tip_source in ("measured", "model"):
        log = run(Scenario(traj, controller="AC", plant="rod", tip_source=tip_source))
        assert log.end_state == "ARMED" and log.faults == [], (tip_source, log.faults)
        out[tip_source] = log.tracking()
    measured, model = out["measured"], out["model"]
    assert measured["mean_error_cm"] <= 0.3  # issue 11, rod plant, circle
    assert measured["saturated_fraction"] <= 0.05
    assert measured["max_commanded_bar"] <= PRESSURE_LIMIT_BAR
    # The former law tracks its belief: the PCC tip of the estimate is ~1 cm off the arm's.
    assert model["mean_error_cm"] > 3 * measured["mean_error_cm"]
