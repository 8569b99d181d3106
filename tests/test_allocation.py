"""Pressure allocation and saturation: every commanded pressure is in [0, 1.2] bar, whatever
goes in, and a feasible generalized force is realized exactly with non-negative chambers."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from softarmd.control import LAWS, Controller
from softarmd.control.allocation import allocate
from softarmd.model import PRESSURE_LIMIT_BAR, ArmModel, ArmParams

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
# Mostly plausible values, sometimes anything at all (NaN, inf, 1e308, subnormals).
PLAUSIBLE = st.floats(-3.0, 3.0)
MIXED = st.one_of(PLAUSIBLE, PLAUSIBLE, PLAUSIBLE, ANY_FLOAT)


def vec(size: int, elements: st.SearchStrategy = MIXED) -> st.SearchStrategy:
    return arrays(np.float64, size, elements=elements)


@pytest.fixture(scope="module")
def controller() -> Controller:
    return Controller(ArmParams.paper())


@pytest.fixture(scope="module")
def nominal_model() -> ArmModel:
    return ArmModel(ArmParams.paper())


@pytest.fixture(scope="module")
def allocator() -> ca.Function:
    """allocate() on its own: (tau, A, lam, p_max, p_offset) -> (p, saturated)."""
    tau, A = ca.SX.sym("tau", 4), ca.SX.sym("A", 4, 6)
    lam, p_max, p_off = ca.SX.sym("lam"), ca.SX.sym("p_max"), ca.SX.sym("p_off")
    p, sat = allocate(tau, A, [3, 3], lam, p_max, p_off)
    return ca.Function("alloc", [tau, A, lam, p_max, p_off], [p, sat])


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(law=st.sampled_from(LAWS), q=vec(4), dq=vec(4), ref=vec(12), tip=vec(6),
       a_scale=vec(11), b_hat=vec(4), w=vec(7), junk=st.booleans())
def test_controller_step_pressures_stay_in_range_for_any_input(
        controller: Controller, law: str, q: np.ndarray, dq: np.ndarray, ref: np.ndarray,
        tip: np.ndarray, a_scale: np.ndarray, b_hat: np.ndarray, w: np.ndarray,
        junk: bool) -> None:
    c = controller
    c.select(law)
    c.reset_adaptation()
    if junk:  # a corrupted adaptive state (the API refuses it; the law must still be safe)
        c.a_hat[:] = c.a_nominal * a_scale
        c.b_hat[:] = b_hat
        c.w[:] = w
    before = c.state()
    res = c.step(q, dq, ref if law == "ac_curvature" else ref[:9], tip)
    assert res.p_bar.shape == (6,)
    assert np.isfinite(res.p_bar).all()
    assert (res.p_bar >= 0.0).all() and (res.p_bar <= PRESSURE_LIMIT_BAR).all()
    if not res.finite:  # a non-finite step leaves the adaptive state as it was
        np.testing.assert_array_equal(c.a_hat, before.a_hat)
        np.testing.assert_array_equal(c.b_hat, before.b_hat)
        np.testing.assert_array_equal(c.w, before.w)


def test_controller_with_lower_limit_respects_it() -> None:
    c = Controller(ArmParams.paper(), p_max_bar=0.5)
    rng = np.random.default_rng(3)
    hit = False
    for law in LAWS:
        c.select(law)
        for _ in range(50):
            c.reset_adaptation()
            q = np.array([rng.uniform(-3, 3), rng.uniform(0.05, 1.0),
                          rng.uniform(-3, 3), rng.uniform(0.05, 1.0)])
            ref = rng.normal(0, 1.0, 12)  # mostly far away: large forces
            tip = rng.normal(0, 0.1, 6)
            res = c.step(q, rng.normal(0, 1.0, 4), ref if law == "ac_curvature" else ref[:9],
                         tip)
            assert (res.p_bar >= 0.0).all() and (res.p_bar <= 0.5).all()
            hit |= bool(res.saturated) and res.p_bar.max() == pytest.approx(0.5)
    assert hit  # the limit was reached, so the bound above was tested


def _random_bent(rng: np.random.Generator) -> np.ndarray:
    q = np.empty(4)
    q[0::2] = rng.uniform(-math.pi, math.pi, 2)
    q[1::2] = rng.uniform(0.05, 1.3, 2)
    return q


def test_feasible_force_is_reproduced_with_non_negative_least_pressure(
        allocator: ca.Function, nominal_model: ArmModel) -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = _random_bent(rng)
        A = nominal_model.actuation(q)
        p_true = rng.uniform(0.0, 0.5, 6)
        tau = A @ p_true
        p, sat = (np.asarray(v).ravel() for v in allocator(tau, A, 1e-9, PRESSURE_LIMIT_BAR, 0.0))
        assert sat[0] == 0.0
        assert (p >= 0.0).all() and (p <= PRESSURE_LIMIT_BAR).all()
        np.testing.assert_allclose(A @ p, tau, rtol=1e-7, atol=1e-10)
        # (1, 1, 1) is the null direction of each segment: the allocation adds no more common
        # pressure than needed, so one chamber per segment is empty, and it never uses more
        # total pressure than the pressures that produced tau.
        assert p[:3].min() == pytest.approx(0.0, abs=1e-12)
        assert p[3:].min() == pytest.approx(0.0, abs=1e-12)
        assert p[:3].sum() <= p_true[:3].sum() + 1e-9
        assert p[3:].sum() <= p_true[3:].sum() + 1e-9


def test_infeasible_force_saturates_and_is_flagged(allocator: ca.Function,
                                                   nominal_model: ArmModel) -> None:
    q = np.array([0.3, 0.6, -1.0, 0.5])
    A = nominal_model.actuation(q)
    tau = A @ np.array([3.0, 0.0, 0.0, 0.0, 2.5, 0.0])
    p, sat = (np.asarray(v).ravel() for v in allocator(tau, A, 1e-9, PRESSURE_LIMIT_BAR, 0.0))
    assert sat[0] == 1.0
    assert p.max() == pytest.approx(PRESSURE_LIMIT_BAR)
    assert (p >= 0.0).all()
    # A p_max above the project's ceiling is capped at 1.2 bar all the same.
    p, _ = (np.asarray(v).ravel() for v in allocator(tau, A, 1e-9, 5.0, 0.0))
    assert p.max() == pytest.approx(PRESSURE_LIMIT_BAR)


def test_offset_and_straight_pose_allocation(allocator: ca.Function,
                                             nominal_model: ArmModel) -> None:
    # At theta = 0 the phi row of A vanishes; the damped inverse still gives a finite answer
    # that realizes the theta force, and the offset lifts every chamber by exactly that much.
    q = np.array([0.8, 0.0, 0.0, 0.0])
    A = nominal_model.actuation(q)
    tau = np.array([0.0, 0.05, 0.0, 0.02])
    p, _ = (np.asarray(v).ravel() for v in allocator(tau, A, 1e-6, PRESSURE_LIMIT_BAR, 0.0))
    p_off, _ = (np.asarray(v).ravel() for v in allocator(tau, A, 1e-6, PRESSURE_LIMIT_BAR, 0.1))
    assert np.isfinite(p).all()
    np.testing.assert_allclose(A @ p, tau, rtol=1e-6)
    np.testing.assert_allclose(p_off, p + 0.1, atol=1e-12)


def test_controller_realizes_its_generalized_force_when_not_saturated(
        controller: Controller, nominal_model: ArmModel) -> None:
    # The compiled law's own allocation (damped, lam = 0.005) reproduces tau = A p closely.
    rng = np.random.default_rng(1)
    c = controller
    c.select("ac_curvature")
    checked = 0
    for _ in range(200):
        c.reset_adaptation()
        q = _random_bent(rng)
        q[1::2] = rng.uniform(0.2, 1.0, 2)
        ref = np.zeros(12)
        ref[:4] = q + rng.normal(0, 0.05, 4)
        res = c.step(q, rng.normal(0, 0.1, 4), ref, np.zeros(6))  # tip unused in curvature
        if res.saturated:
            continue
        checked += 1
        A = nominal_model.actuation(q)
        assert (res.p_bar >= 0).all()
        np.testing.assert_allclose(A @ res.p_bar, res.tau, rtol=2e-2,
                                   atol=2e-3 * np.abs(res.tau).max())
    assert checked > 50
