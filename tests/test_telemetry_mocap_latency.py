"""Telemetry's `mocap_to_can_ms`: the worst, over a telemetry window, of a mocap frame's capture
stamp to the CAN frame answering it. On the simulated clock (sim_bus.experiments.sim_loop) the
mocap captures at cycle instants and the cycle's work takes no time, so it is the mocap's
latency itself."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bus.experiments.sim_loop import Scenario, SimLoop, scenario_config
from sim_bus.plant import make_plant, true_params
from sim_bus.plant.mocap import MocapConfig
from softarmd.daemon import core as c
from softarmd.daemon.companion import CoreProxy
from softarmd.daemon.states import State
from softarmd.trajectory import circle
from softarmd.wire.telemetry import TELEMETRY_FIELDS

WINDOWS = 40


def _sim(latency_s: float) -> SimLoop:
    cfg = scenario_config(Scenario(circle("low")))
    sim = SimLoop(cfg, make_plant("pcc", true_params(0.0, cfg.arm.params())),
                  mocap=MocapConfig(latency_s=latency_s, dropout_prob=0.0))
    sim.start()
    return sim


def _windows(sim: SimLoop, n: int) -> list[float | None]:
    every = sim.loop.tele_every
    out = []
    for _ in range(n):
        sim.cycles(every)
        out.append(sim.loop.tele["mocap_to_can_ms"])
    return out


@pytest.mark.parametrize("latency_ms", [8.0, 20.0])
def test_it_is_the_mocaps_latency_on_the_simulated_clock(latency_ms: float) -> None:
    sim = _sim(latency_ms / 1e3)
    _windows(sim, 5)  # the first frames on their way
    got = _windows(sim, WINDOWS)
    assert all(v == pytest.approx(latency_ms, abs=1e-6) for v in got), got


def test_it_is_null_in_a_window_without_a_new_frame() -> None:
    sim = _sim(0.3)  # nothing arrives in the first 0.3 s
    assert _windows(sim, 3) == [None, None, None]


def test_the_companion_reads_it_from_the_core_block_and_a_missing_one_as_null() -> None:
    class Link:
        def __init__(self, value: float) -> None:
            scal = [0.0] * c.N_TELE
            scal[c.T_MOCAP_MS] = value
            scal[c.T_TRAJ_T] = float("nan")
            scal[c.T_STATE] = int(State.IDLE)
            self.tele = (np.array(scal), *(np.zeros(k) for k in (3, 3, 4, 6, 6)))

        def read_tele(self):
            return self.tele

    class View:
        tele = CoreProxy.tele  # the property, on a block of our own
        trajectory_name = None

        def __init__(self, value: float) -> None:
            self.link = Link(value)

    assert View(12.5).tele["mocap_to_can_ms"] == 12.5
    assert View(float("nan")).tele["mocap_to_can_ms"] is None
    assert "mocap_to_can_ms" in TELEMETRY_FIELDS
