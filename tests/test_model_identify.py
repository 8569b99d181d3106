"""Stiffness/damping identification (sim_bus.experiments.identify) on short exact runs.

The bare plant (the model's own Lagrangian, no rotational inertia) is driven with the paper's
sin^2 pressures; identification must then return its k_s, k_d almost exactly, from arrays and
from an MCAP recording of the same cycles."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from test_plant import BARE_DT_S, bare_plant

from sim_bus.experiments.identify import (
    Run,
    concatenate,
    identify_from_arrays,
    identify_from_mcap,
    sin2_pressures,
    split_runs,
)
from softarmd.model import CoefficientLayout
from softarmd.recording import CycleLayout, Recorder
from softarmd.recording.layout import RUNNING_STATE

DT_S = 0.002
EXPERIMENTS = ((0.4, 4.0), (0.8, 6.0))  # (A bar, T s), shortened from the paper's 8-24 s


def _run(A: float, T: float, duration_s: float) -> Run:
    plant = bare_plant()
    steps = round(duration_s / DT_S)
    t = np.arange(steps) * DT_S
    q, p = np.zeros((steps, 4)), np.zeros((steps, 6))
    for k in range(steps):
        q[k] = plant.pcc()[0]
        seg = sin2_pressures(t[k] + DT_S / 2, A, T)  # the pressure held over this cycle
        p[k] = np.concatenate([seg, seg])
        plant.step(p[k], DT_S)
    # Stamp each pressure at its cycle's middle, where it acts (see identify.py on timing).
    p_at_t = np.column_stack([np.interp(t, t + DT_S / 2, p[:, j]) for j in range(6)])
    return Run(t, q, p_at_t, f"A={A} T={T}")


@pytest.fixture(scope="module")
def runs() -> list[Run]:
    assert DT_S / BARE_DT_S == round(DT_S / BARE_DT_S)
    return [_run(A, T, 2 * T) for A, T in EXPERIMENTS]


def _true(params) -> np.ndarray:
    return np.array([s.stiffness for s in params.segments] + [s.damping for s in params.segments])


def test_identifies_stiffness_and_damping_from_arrays(runs: list[Run]) -> None:
    params = bare_plant().params
    ident = identify_from_arrays(*concatenate(runs), params)
    assert ident.runs == 2
    assert ident.names == ["ks1", "ks2", "kd1", "kd2"]
    np.testing.assert_allclose(ident.a2, _true(params), rtol=0.01)
    np.testing.assert_array_equal(ident.ks, ident.a2[:2])
    assert all(v > 500 for v in ident.rows.values())  # ~18 s of rows at 50 Hz


def test_phi_rows_near_straight_are_not_used(runs: list[Run]) -> None:
    params = bare_plant().params
    run = runs[0]
    base = identify_from_arrays(run.t, run.q, run.p_meas, params)
    assert base.rows["phi1"] == base.rows["theta1"]  # bent throughout (after settling)
    q = run.q.copy()
    near = (run.t > 3.0) & (run.t < 4.0)
    q[near, 1] = 0.05  # pretend segment 1 passes close to straight for a second
    ident = identify_from_arrays(run.t, q, run.p_meas, params)
    assert ident.rows["theta1"] == base.rows["theta1"]
    assert base.rows["phi1"] - ident.rows["phi1"] >= 40  # ~50 rows at 50 Hz dropped
    assert ident.rows["phi2"] == base.rows["phi2"]


def test_pressure_timing_matters_and_a_known_delay_is_corrected(runs: list[Run]) -> None:
    params = bare_plant().params
    delay = 0.02
    late = [Run(r.t, r.q, np.column_stack([np.interp(r.t - delay, r.t, r.p_meas[:, j])
                                           for j in range(6)])) for r in runs]
    wrong = identify_from_arrays(*concatenate(late), params)
    kd_err = np.abs(wrong.kd / _true(params)[2:] - 1)
    assert kd_err.max() > 0.2  # 20 ms of lag looks like a lot more damping
    fixed = identify_from_arrays(*concatenate(late), params, pressure_delay_s=delay)
    np.testing.assert_allclose(fixed.a2, _true(params), rtol=0.02)


def test_identifies_from_an_mcap_recording(runs: list[Run], tmp_path: Path) -> None:
    params = bare_plant().params
    layout = CycleLayout(n_bodies=3, n_q=4, n_chambers=6, n_coeffs=CoefficientLayout.build(2).size)
    running = layout.state_names.index(RUNNING_STATE)
    t0_ns = 10**12
    with Recorder(tmp_path / "log", layout, queue_len=1 << 16) as rec:
        for r in runs:
            for k in range(r.t.size):
                slot = rec.slot()
                assert slot is not None
                slot["t_mono_ns"] = t0_ns + round(r.t[k] * 1e9)
                slot["q"] = r.q[k]
                slot["pressure_meas_bar"] = r.p_meas[k]
                slot["state"] = running
                rec.commit()
            # A few idle cycles (not running, no pressures) between the runs are skipped.
            for k in range(5):
                slot = rec.slot()
                slot["t_mono_ns"] = t0_ns + round((r.t[-1] + 0.1 * (k + 1)) * 1e9)
                slot["q"] = r.q[-1]
                rec.commit()
            t0_ns += round((r.t[-1] + 2.0) * 1e9)
    from_log = identify_from_mcap(tmp_path / "log", params)
    from_arrays = identify_from_arrays(*concatenate(runs), params)
    assert from_log.runs == 2
    np.testing.assert_allclose(from_log.a2, from_arrays.a2, rtol=1e-6)


def test_split_runs_at_gaps_and_backward_steps() -> None:
    t = np.concatenate([np.arange(0, 1, 0.002), np.arange(5, 6, 0.002), np.arange(2, 3, 0.002)])
    parts = split_runs(t)
    assert [(s.start, s.stop) for s in parts] == [(0, 500), (500, 1000), (1000, 1500)]
    assert split_runs(np.zeros(1)) == [slice(0, 1)]


def test_bad_input_is_refused_clearly() -> None:
    params = bare_plant().params
    t = np.arange(0, 1.0, DT_S)
    with pytest.raises(ValueError, match=r"need q \(500, 4\) and p_meas \(500, 6\)"):
        identify_from_arrays(t, np.zeros((500, 3)), np.zeros((500, 6)), params)
    with pytest.raises(ValueError, match="no usable data"):
        identify_from_arrays(t, np.zeros((500, 4)), np.zeros((500, 6)), params)
    with pytest.raises(ValueError, match="pressure_delay_s"):
        identify_from_arrays(t, np.zeros((500, 4)), np.zeros((500, 6)), params,
                             pressure_delay_s=math.nan)
    with pytest.raises(FileNotFoundError):
        identify_from_mcap(Path("/nonexistent/log.mcap"))
