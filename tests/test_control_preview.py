"""The task-space AC's adapted preview (laws.py): the horizon grows while the measured tip lags
the reference along its velocity, shrinks while it leads, leaks back to `preview` when the
reference stands still, is frozen at the pressure ceiling, stays in [0, preview_max], and is
explicit state (state() / restore())."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bus.plant import ArmPlant
from softarmd.control import Controller, ControllerState
from softarmd.control.laws import LAG_SPEED_FLOOR
from softarmd.model import ArmParams

Q = np.array([0.3, 0.4, 0.3, 0.4])  # (phi, theta) per segment: bent, away from the straight pose
V_D = np.array([0.05, 0.0, 0.0])  # reference velocity [m/s], in the paths' range
STEPS = 50


@pytest.fixture(scope="module")
def ctl() -> Controller:
    return Controller(ArmParams.paper())


def _tip(q: np.ndarray = Q) -> np.ndarray:
    plant = ArmPlant(ArmParams.paper())
    plant.set_pcc(q, np.zeros(4))
    return plant.tip_base()


def _run(c: Controller, lag_m: float, v_d: np.ndarray = V_D, steps: int = STEPS) -> float:
    """`steps` AC cycles at rest with the measured tip `lag_m` behind x_d along v_d."""
    c.select("ac_task")
    c.reset_adaptation()
    x = _tip()
    unit = v_d / max(np.linalg.norm(v_d), 1e-12)
    ref = np.concatenate([x + lag_m * unit, v_d, np.zeros(3)])
    tip = np.concatenate([x, np.zeros(3)])
    for _ in range(steps):
        res = c.step(Q, np.zeros(4), ref, tip)
        assert res.finite and not res.saturated
    return float(c.h[0])


def test_the_preview_grows_while_the_tip_lags_and_shrinks_while_it_leads(ctl) -> None:
    h0 = ctl.gains.preview
    lag_m = 1e-3
    grown = _run(ctl, lag_m)
    # h' = rate * lag - leakage (h - preview), lag = e . v_d / (|v_d|^2 + v_0^2), Euler steps
    lag_s = lag_m * np.linalg.norm(V_D) / (np.linalg.norm(V_D) ** 2 + LAG_SPEED_FLOOR**2)
    rate = ctl._fixed["preview_rate"]
    expected = h0 + STEPS * ctl.dt * rate * lag_s  # the leakage term starts at 0
    assert grown > h0
    np.testing.assert_allclose(grown, expected, rtol=0.01)
    assert _run(ctl, -lag_m) < h0


def test_without_reference_motion_the_preview_only_leaks_back(ctl) -> None:
    c = ctl
    c.select("ac_task")
    c.reset_adaptation()
    c.h[0] = 0.05
    x = _tip()
    ref = np.concatenate([x + np.array([2e-3, 0.0, 0.0]), np.zeros(6)])
    c.step(Q, np.zeros(4), ref, np.concatenate([x, np.zeros(3)]))
    expected = 0.05 - c.dt * c.gains.leakage * (0.05 - c.gains.preview)
    np.testing.assert_allclose(c.h[0], expected, rtol=1e-9)


def test_the_preview_stays_in_its_bounds_and_is_frozen_at_the_ceiling() -> None:
    c = Controller(ArmParams.paper(), preview_max_s=0.03, preview_rate=50.0)
    assert _run(c, 0.01, steps=200) == pytest.approx(0.03)  # clipped to preview_max
    assert _run(c, -0.01, steps=200) == pytest.approx(0.0)  # and to 0
    # A reference far off saturates a chamber: the horizon does not move.
    c.select("ac_task")
    c.reset_adaptation()
    x = _tip()
    ref = np.concatenate([x + np.array([0.2, 0.0, 0.0]), V_D, np.zeros(3)])
    res = c.step(Q, np.zeros(4), ref, np.concatenate([x, np.zeros(3)]))
    assert res.saturated
    assert c.h[0] == c.gains.preview


def test_rate_zero_keeps_the_fixed_preview_and_the_benchmarks_leave_it_alone() -> None:
    fixed = Controller(ArmParams.paper(), preview_rate=0.0)
    assert _run(fixed, 1e-3) == fixed.gains.preview
    c = Controller(ArmParams.paper())
    x = _tip()
    ref = np.concatenate([x + 1e-3 * V_D / np.linalg.norm(V_D), V_D, np.zeros(3)])
    for law in ("id_task", "static_pid"):
        c.select(law)
        c.reset_adaptation()
        c.step(Q, np.zeros(4), ref, np.concatenate([x, np.zeros(3)]))
        assert c.h[0] == c.gains.preview


def test_the_preview_is_part_of_the_snapshot(ctl) -> None:
    _run(ctl, 1e-3)
    snap = ctl.state()
    assert snap.preview_s == ctl.h[0] != ctl.gains.preview
    ctl.reset_adaptation()
    ctl.restore(snap)
    assert ctl.h[0] == snap.preview_s
    bad = ControllerState(snap.a_hat, snap.b_hat, None, preview_s=-1.0)
    before = ctl.state()
    with pytest.raises(ValueError, match="preview_s"):
        ctl.restore(bad)
    assert ctl.h[0] == before.preview_s  # refused as a whole
    np.testing.assert_array_equal(ctl.a_hat, before.a_hat)
