"""Structural identities of the Lagrangian model: what the controller and its proof rely on."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_model_kinematics import arm, model, numeric_gradient, random_pcc

from softarmd.model import ArmModel, CoefficientLayout


def _random_state(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    q = random_pcc(rng, n)
    dq, dq_r, ddq_r = (rng.normal(0, 1.0, 2 * n) for _ in range(3))
    return q, dq, dq_r, ddq_r


@pytest.mark.parametrize("n", [1, 2, 3])
def test_mass_matrix_symmetric_positive_definite_away_from_straight(n: int) -> None:
    rng = np.random.default_rng(n)
    m = model(n, payload_kg=0.025)
    for _ in range(20):
        M = m.mass_matrix(random_pcc(rng, n))
        np.testing.assert_allclose(M, M.T, atol=1e-15 * np.abs(M).max())
        assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("n", [1, 2, 3])
def test_pcc_mass_matrix_is_singular_at_theta_zero_and_uv_is_not(n: int) -> None:
    # At theta_i = 0, phi_i does not move anything: its row and column of M vanish. That is
    # the nature of (phi, theta), not a defect; the plant integrates in (u, v) instead.
    rng = np.random.default_rng(100 + n)
    # (The payload variants: the same compiled models as the tests above, fewer builds.)
    m_pcc, m_uv = model(n, payload_kg=0.025), model(n, payload_kg=0.025, coords="uv")
    for straight in range(n):
        q = random_pcc(rng, n)
        q[2 * straight + 1] = 0.0
        M = m_pcc.mass_matrix(q)
        np.testing.assert_array_equal(M[2 * straight], 0.0)
        np.testing.assert_array_equal(M[:, 2 * straight], 0.0)
        assert np.linalg.matrix_rank(M, tol=1e-12 * np.abs(M).max()) == 2 * n - 1
    # (u, v) = theta (cos phi, sin phi): positive definite at and around the straight pose.
    for scale in (0.0, 1e-9, 1e-4, 0.5):
        uv = scale * rng.normal(size=2 * n)
        M = m_uv.mass_matrix(uv)
        np.testing.assert_allclose(M, M.T, atol=1e-15 * np.abs(M).max())
        assert np.linalg.eigvalsh(M).min() > 1e-6 * np.linalg.eigvalsh(M).max()


@pytest.mark.parametrize("coords", ["pcc", "uv"])
@pytest.mark.parametrize("n", [1, 2, 3])
def test_mdot_minus_two_c_is_skew_symmetric(n: int, coords: str) -> None:
    rng = np.random.default_rng(200 + n)
    m = model(n, payload_kg=0.025, coords=coords)
    h = 1e-6
    for _ in range(10):
        q, dq, *_ = _random_state(rng, n)
        # M' = dM/dq . q' by central differences along q'
        Mdot = (m.mass_matrix(q + h * dq) - m.mass_matrix(q - h * dq)) / (2 * h)
        S = Mdot - 2 * m.coriolis(q, dq)
        scale = np.abs(Mdot).max()
        np.testing.assert_allclose(S + S.T, 0.0, atol=1e-7 * scale)
        assert np.abs(S).max() > 1e-3 * scale  # not trivially zero: the test can fail


@pytest.mark.parametrize("n", [1, 2, 3])
def test_coriolis_force_equals_the_christoffel_form(n: int) -> None:
    # C q' = M' q' - 1/2 d/dq (q'^T M q'): the Lagrangian's velocity terms, not just any C
    # that makes M' - 2C skew.
    rng = np.random.default_rng(300 + n)
    m = model(n, payload_kg=0.025)
    h = 1e-6
    for _ in range(10):
        q, dq, *_ = _random_state(rng, n)
        Mdot = (m.mass_matrix(q + h * dq) - m.mass_matrix(q - h * dq)) / (2 * h)
        grad_T = numeric_gradient(lambda x, v=dq: v @ m.mass_matrix(x) @ v, q)[0]
        expected = Mdot @ dq - 0.5 * grad_T
        np.testing.assert_allclose(m.coriolis(q, dq) @ dq, expected, rtol=1e-5,
                                   atol=1e-6 * np.abs(expected).max())


@pytest.mark.parametrize(("n", "payload_columns", "payload_kg"), [
    (n, cols, kg) for n in (1, 2, 3) for cols, kg in ((False, 0.0), (True, 0.0), (True, 0.025))
    if not (n == 3 and cols and kg == 0.0)  # one n = 3 build fewer; n = 1, 2 cover it
])
def test_regressor_identity(n: int, payload_columns: bool, payload_kg: float) -> None:
    # Y(q, q', q'_r, q''_r) a = M q''_r + C q'_r + D q' + g + k  (paper eq. 4 and 8)
    rng = np.random.default_rng(400 + n)
    m = model(n, payload_kg=payload_kg, payload_columns=payload_columns)
    a = m.coefficients()
    assert a.size == m.layout.size == m.r
    for _ in range(10):
        q, dq, dq_r, ddq_r = _random_state(rng, n)
        M, C, D = m.mass_matrix(q), m.coriolis(q, dq), m.damping(q)
        rhs = M @ ddq_r + C @ dq_r + D @ dq + m.gravity(q) + m.elastic(q)
        Y = m.regressor(q, dq, dq_r, ddq_r)
        assert Y.shape == (2 * n, m.r)
        np.testing.assert_allclose(Y @ a, rhs, rtol=1e-10, atol=1e-12 * np.abs(rhs).max())


@pytest.mark.parametrize("n", [1, 2])
def test_payload_columns_extend_the_regressor_by_exactly_the_payload_terms(n: int) -> None:
    rng = np.random.default_rng(500 + n)
    bare = model(n, payload_columns=False)
    cols = model(n, payload_columns=True)
    loaded = model(n, payload_kg=0.025)
    r0 = bare.r
    assert cols.layout.names[:r0] == bare.layout.names
    assert all(name.startswith("mp") for name in cols.layout.names[r0:])
    a_payload = CoefficientLayout.build(n, True).values(arm(n, 0.025))[r0:]
    for _ in range(5):
        q, dq, dq_r, ddq_r = _random_state(rng, n)
        Y_bare, Y_cols = bare.regressor(q, dq, dq_r, ddq_r), cols.regressor(q, dq, dq_r, ddq_r)
        np.testing.assert_allclose(Y_cols[:, :r0], Y_bare, rtol=1e-13, atol=1e-15)
        # The payload's share of the dynamics: the loaded model minus the bare one.
        dM = loaded.mass_matrix(q) - bare.mass_matrix(q)
        dC = loaded.coriolis(q, dq) - bare.coriolis(q, dq)
        dg = loaded.gravity(q) - bare.gravity(q)
        expected = dM @ ddq_r + dC @ dq_r + dg
        assert np.abs(expected).max() > 0
        np.testing.assert_allclose(Y_cols[:, r0:] @ a_payload, expected, rtol=1e-9,
                                   atol=1e-12 * np.abs(expected).max())


def test_regressor_is_linear_in_the_coefficients_of_other_parameters() -> None:
    # Y does not depend on the parameters: models of different arms (same n) share it.
    rng = np.random.default_rng(7)
    m1 = model(2)
    m2 = ArmModel(arm(2).scaled(mass=1.3, stiffness=0.7, damping=2.0))
    for _ in range(3):
        q, dq, dq_r, ddq_r = _random_state(rng, 2)
        Y1, Y2 = m1.regressor(q, dq, dq_r, ddq_r), m2.regressor(q, dq, dq_r, ddq_r)
        np.testing.assert_allclose(Y1, Y2, rtol=1e-13, atol=1e-15)
        rhs2 = (m2.mass_matrix(q) @ ddq_r + m2.coriolis(q, dq) @ dq_r + m2.damping(q) @ dq
                + m2.gravity(q) + m2.elastic(q))
        np.testing.assert_allclose(Y1 @ m2.coefficients(), rhs2, rtol=1e-10)


@pytest.mark.parametrize("coords", ["pcc", "uv"])
@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-4])
def test_every_output_is_finite_at_and_near_the_straight_pose(theta: float, coords: str) -> None:
    rng = np.random.default_rng(8)
    m = model(2, payload_kg=0.025, coords=coords, payload_columns=True)
    for straight in ([0], [1], [0, 1]):
        for _ in range(5):
            q = random_pcc(rng, 2)
            for i in straight:
                q[2 * i + 1] = theta
            if coords == "uv":
                q = np.column_stack([q[1::2] * np.cos(q[0::2]),
                                     q[1::2] * np.sin(q[0::2])]).ravel()
            dq, dq_r, ddq_r = (rng.normal(size=4) for _ in range(3))
            outputs = [*m._dyn(q, dq), m.frames(q), m.tip_position(q), m.jacobian(q),
                       m.regressor(q, dq, dq_r, ddq_r)]
            for out in outputs:
                assert np.isfinite(out).all()
            m.update(q, dq)  # the per-cycle path too
            for name in ("M", "C", "D", "g", "k", "A"):
                assert np.isfinite(getattr(m, name)).all(), name


def test_model_is_continuous_through_the_series_switch() -> None:
    # pcc.py switches to Taylor series below theta^2 = 1e-3; both sides must agree.
    m = model(2)
    phi = 0.7
    below, above = math.sqrt(1e-3) * (1 - 1e-9), math.sqrt(1e-3) * (1 + 1e-9)
    dq = np.array([0.3, -0.2, 0.5, 0.1])
    for i in range(2):
        qa, qb = np.array([phi, 0.4, -phi, 0.4]), np.array([phi, 0.4, -phi, 0.4])
        qa[2 * i + 1], qb[2 * i + 1] = below, above
        for fa, fb in zip(m._dyn(qa, dq), m._dyn(qb, dq), strict=True):
            np.testing.assert_allclose(fa, fb, rtol=1e-6, atol=1e-9 * max(np.abs(fa).max(), 1))


def test_update_fills_the_workspace_with_the_analysis_values() -> None:
    m = model(2)
    q, dq = np.array([0.3, 0.5, -1.0, 0.8]), np.array([0.1, -0.4, 0.2, 0.3])
    m.update(q, dq)
    for name, ref in zip(("M", "C", "D", "g", "k", "A"), m._dyn(q, dq), strict=True):
        np.testing.assert_allclose(getattr(m, name), np.asarray(ref).reshape(
            getattr(m, name).shape), rtol=1e-15)


def test_each_user_has_its_own_workspace_on_one_model() -> None:
    m = model(2)
    states = [(np.array([0.3, 0.5, -1.0, 0.8]), np.array([0.1, -0.4, 0.2, 0.3])),
              (np.array([-0.7, 0.2, 0.4, 1.1]), np.array([0.5, 0.0, -0.3, 0.2]))]
    d1, d2 = m.create_data(), m.create_data()
    m.update(np.zeros(4), np.zeros(4))
    M_own = m.M.copy()
    for d, (q, dq) in zip((d1, d2), states, strict=True):
        d.update(q, dq)
    for d, (q, dq) in zip((d1, d2), states, strict=True):
        for name, ref in zip(("M", "C", "D", "g", "k", "A"), m._dyn(q, dq), strict=True):
            np.testing.assert_allclose(getattr(d, name), np.asarray(ref).reshape(
                getattr(d, name).shape), rtol=1e-15)
    np.testing.assert_array_equal(m.M, M_own)  # the model's own workspace untouched


def test_damping_and_elastic_forms() -> None:
    # Rayleigh 1/2 k_d |d(u, v)/dt|^2 -> D = k_d diag(theta^2, 1) per segment in (phi, theta);
    # U_e = 1/2 k_s theta^2 -> k = (0, k_s theta).
    m = model(2)
    q = np.array([0.3, 0.5, -1.0, 0.8])
    ks = [s.stiffness for s in m.params.segments]
    kd = [s.damping for s in m.params.segments]
    np.testing.assert_allclose(m.damping(q), np.diag([kd[0] * 0.25, kd[0], kd[1] * 0.64, kd[1]]),
                               atol=1e-15)
    np.testing.assert_allclose(m.elastic(q), [0, ks[0] * 0.5, 0, ks[1] * 0.8], atol=1e-15)


def test_coefficients_are_the_papers_eleven_vector_for_two_segments() -> None:
    m = model(2)
    assert m.layout.names == ["m1*L1^2", "m2*L1^2", "m2*L2^2", "m2*L1*L2", "m1*L1", "m2*L1",
                              "m2*L2", "ks1", "ks2", "kd1", "kd2"]
    # Table I: 154 g, 122 g, 13.5 cm each, k_s 0.124 / 0.083, k_d 0.011 / 0.009.
    m1, m2, L1, L2 = 0.154, 0.122, 0.135, 0.135
    expected = [m1 * L1**2, m2 * L1**2, m2 * L2**2, m2 * L1 * L2, m1 * L1, m2 * L1, m2 * L2,
                0.124, 0.083, 0.011, 0.009]
    np.testing.assert_allclose(m.coefficients(), expected, rtol=1e-15)


def test_forward_dynamics_solves_the_equation_of_motion() -> None:
    rng = np.random.default_rng(9)
    m = model(2)
    q, dq, *_ = _random_state(rng, 2)
    p = np.array([0.4, 0.3, 0.0, 1.1, 0.8, 0.0])
    tau = np.array([0.001, -0.002, 0.0005, 0.001])
    ddq = m.forward_dynamics(q, dq, p, tau)
    lhs = (m.mass_matrix(q) @ ddq + (m.coriolis(q, dq) + m.damping(q)) @ dq + m.gravity(q)
           + m.elastic(q))
    np.testing.assert_allclose(lhs, m.actuation(q) @ p + tau, rtol=1e-9)


def test_wrong_sizes_give_a_clear_error() -> None:
    m = model(2)
    with pytest.raises(ValueError, match="q: expected 4 values, got 3"):
        m.mass_matrix(np.zeros(3))
    with pytest.raises(ValueError, match="dq_r: expected 4 values"):
        m.regressor(np.zeros(4), np.zeros(4), np.zeros(5), np.zeros(4))
    with pytest.raises(ValueError, match="mass_at"):
        ArmModel(arm(1), "middle")
