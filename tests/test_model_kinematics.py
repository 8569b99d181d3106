"""PCC kinematics of the compiled model against an independent numpy reference.

The reference below is written from the paper's geometry directly (segment transforms chained
by matrix products, mass points as arc averages by Gauss-Legendre quadrature), sharing no code
with softarmd.model. test_plant.py reuses it for the potential energy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from softarmd.model import ArmModel, ArmParams, SegmentParams, chamber_angles

# A third segment for n = 3 (lighter, shorter than the paper's second).
SEG3 = SegmentParams(0.09, 0.11, 0.06, 0.007, 0.12)
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(24)

_MODELS: dict[tuple, ArmModel] = {}


def arm(n: int, payload_kg: float = 0.0, gravity: tuple[float, float, float] | None = None
        ) -> ArmParams:
    """The paper's arm for n <= 2, extended with SEG3 copies beyond."""
    segs = list(ArmParams.paper().segments)[:n] + [SEG3] * max(0, n - 2)
    base = ArmParams(segs, payload_kg)
    return base if gravity is None else ArmParams(segs, payload_kg, gravity)


def model(n: int, *, payload_kg: float = 0.0, mass_at: str = "centroid", coords: str = "pcc",
          payload_columns: bool = False) -> ArmModel:
    """Compiled models are cached on disk; this also keeps them loaded for the test session."""
    key = (n, payload_kg, mass_at, coords, payload_columns)
    if key not in _MODELS:
        _MODELS[key] = ArmModel(arm(n, payload_kg), mass_at, coords=coords,
                                payload_columns=payload_columns)
    return _MODELS[key]


def random_pcc(rng: np.random.Generator, n: int, theta_min: float = 0.1,
               theta_max: float = 1.2) -> np.ndarray:
    q = np.empty(2 * n)
    q[0::2] = rng.uniform(-math.pi, math.pi, n)
    q[1::2] = rng.uniform(theta_min, theta_max, n)
    return q


# -- the numpy reference -------------------------------------------------------------------------
def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def segment_transform(phi: float, theta: float, length: float) -> np.ndarray:
    """T(phi, theta) = [Rz(phi) Ry(theta) Rz(-phi), (L/theta)(cos phi (1 - cos theta),
    sin phi (1 - cos theta), sin theta)], the straight segment at theta = 0."""
    T = np.eye(4)
    T[:3, :3] = rot_z(phi) @ rot_y(theta) @ rot_z(-phi)
    if theta == 0.0:
        T[:3, 3] = (0.0, 0.0, length)
    else:
        r = length / theta
        T[:3, 3] = (r * math.cos(phi) * (1 - math.cos(theta)),
                    r * math.sin(phi) * (1 - math.cos(theta)), r * math.sin(theta))
    return T


def reference_frames(params: ArmParams, q_pcc: np.ndarray) -> list[np.ndarray]:
    """{S0}..{Sn} in the base frame."""
    frames = [np.eye(4)]
    for i, seg in enumerate(params.segments):
        frames.append(frames[-1] @ segment_transform(q_pcc[2 * i], q_pcc[2 * i + 1], seg.length))
    return frames


def arc_centroid(phi: float, theta: float, length: float) -> np.ndarray:
    """Mean of the arc's points in the segment base frame (quadrature over arc length)."""
    s = 0.5 * length * (_GL_NODES + 1.0)
    pts = np.array([segment_transform(phi, theta * sk / length, sk)[:3, 3] for sk in s])
    return (_GL_WEIGHTS @ pts) / _GL_WEIGHTS.sum()


def mass_points(params: ArmParams, q_pcc: np.ndarray, mass_at: str = "centroid"
                ) -> list[tuple[float, np.ndarray]]:
    """(mass, base-frame position) of every segment's lumped mass, then the payload."""
    frames = reference_frames(params, q_pcc)
    out = []
    for i, seg in enumerate(params.segments):
        phi, theta = q_pcc[2 * i], q_pcc[2 * i + 1]
        local = (arc_centroid(phi, theta, seg.length) if mass_at == "centroid"
                 else segment_transform(phi, theta, seg.length)[:3, 3])
        out.append((seg.mass, frames[i][:3, :3] @ local + frames[i][:3, 3]))
    out.append((params.payload_mass, frames[-1][:3, 3]))
    return out


def gravity_potential(params: ArmParams, q_pcc: np.ndarray, mass_at: str = "centroid") -> float:
    g0 = np.asarray(params.gravity)
    return -sum(m * float(g0 @ r) for m, r in mass_points(params, q_pcc, mass_at))


def elastic_potential(params: ArmParams, q_pcc: np.ndarray) -> float:
    return 0.5 * sum(s.stiffness * q_pcc[2 * i + 1] ** 2 for i, s in enumerate(params.segments))


def numeric_gradient(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    out = np.zeros((np.size(f(x)), x.size))
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h
        out[:, k] = (np.atleast_1d(f(x + e)) - np.atleast_1d(f(x - e))) / (2 * h)
    return out


def reference_mass_matrix(params: ArmParams, q_pcc: np.ndarray, mass_at: str = "centroid"
                          ) -> np.ndarray:
    """sum_b m_b J_b^T J_b with the mass-point Jacobians by central differences."""
    masses = [s.mass for s in params.segments] + [params.payload_mass]
    M = np.zeros((q_pcc.size, q_pcc.size))
    for b, mass in enumerate(masses):
        J = numeric_gradient(lambda x, b=b: mass_points(params, x, mass_at)[b][1], q_pcc)
        M += mass * (J.T @ J)
    return M


# -- tests -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3])
def test_frames_chain_the_pcc_segment_transforms(n: int) -> None:
    rng = np.random.default_rng(10 + n)
    m = model(n)
    for _ in range(10):
        q = random_pcc(rng, n, 0.05, 1.5)
        F = m.frames(q)
        ref = reference_frames(m.params, q)
        assert F.shape == (n + 1, 4, 4)
        np.testing.assert_allclose(F[0], np.eye(4), atol=1e-15)
        for i in range(n + 1):
            np.testing.assert_allclose(F[i], ref[i], atol=1e-12)
            R = F[i, :3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tip_position_is_the_last_frame_and_jacobian_its_derivative(n: int) -> None:
    rng = np.random.default_rng(20 + n)
    m = model(n)
    for _ in range(10):
        q = random_pcc(rng, n)
        np.testing.assert_allclose(m.tip_position(q), m.frames(q)[-1, :3, 3], atol=1e-15)
        J_num = numeric_gradient(m.tip_position, q)
        np.testing.assert_allclose(m.jacobian(q), J_num, atol=1e-8)


def test_straight_arm_tip_is_the_total_length_down_z() -> None:
    m = model(3)
    for phis in ([0, 0, 0], [1.0, -2.0, 3.0]):
        q = np.zeros(6)
        q[0::2] = phis
        total = sum(s.length for s in m.params.segments)
        np.testing.assert_allclose(m.tip_position(q), [0, 0, total], atol=1e-15)


def test_uv_and_pcc_coordinates_give_the_same_kinematics() -> None:
    rng = np.random.default_rng(3)
    m_pcc, m_uv = model(2), model(2, coords="uv")
    for _ in range(10):
        q = random_pcc(rng, 2)
        uv = np.empty(4)
        uv[0::2] = q[1::2] * np.cos(q[0::2])
        uv[1::2] = q[1::2] * np.sin(q[0::2])
        np.testing.assert_allclose(m_uv.frames(uv), m_pcc.frames(q), atol=1e-13)


@pytest.mark.parametrize("mass_at", ["centroid", "tip"])
@pytest.mark.parametrize("n", [1, 2])
def test_gravity_is_the_gradient_of_the_reference_potential(n: int, mass_at: str) -> None:
    # Independent check of where the model puts the masses: centroid = arc average (paper
    # eq. 2 expressed in the segment base frame), tip = Falkenhahn's lumped tip masses.
    rng = np.random.default_rng(30 + n)
    m = model(n, payload_kg=0.02, mass_at=mass_at)
    for _ in range(6):
        q = random_pcc(rng, n)
        g_ref = numeric_gradient(lambda x: gravity_potential(m.params, x, mass_at), q)[0]
        np.testing.assert_allclose(m.gravity(q), g_ref, rtol=1e-6, atol=1e-9)
        k_ref = numeric_gradient(lambda x: elastic_potential(m.params, x), q)[0]
        np.testing.assert_allclose(m.elastic(q), k_ref, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("mass_at", ["centroid", "tip"])
def test_mass_matrix_is_the_reference_kinetic_energy(mass_at: str) -> None:
    rng = np.random.default_rng(40)
    m = model(2, payload_kg=0.02, mass_at=mass_at)
    for _ in range(4):
        q = random_pcc(rng, 2)
        M_ref = reference_mass_matrix(m.params, q, mass_at)
        np.testing.assert_allclose(m.mass_matrix(q), M_ref, rtol=1e-6,
                                   atol=1e-8 * np.abs(M_ref).max())


def test_centroid_lies_inside_the_arc_and_halfway_when_straight() -> None:
    L = 0.135
    np.testing.assert_allclose(arc_centroid(0.3, 1e-12, L), [0, 0, L / 2], atol=1e-12)
    # Closed form of the arc centroid in its bending plane (not the tip, not beyond it).
    th = 1.1
    c = arc_centroid(0.0, th, L)
    expected = [L * (th - math.sin(th)) / th**2, 0, L * (1 - math.cos(th)) / th**2]
    np.testing.assert_allclose(c, expected, atol=1e-12)


def test_tip_mass_variant_differs_from_the_centroid_model() -> None:
    cen, tip = model(2), model(2, mass_at="tip")
    q = np.array([0.4, 0.9, -1.2, 0.7])
    assert np.abs(tip.mass_matrix(q) - cen.mass_matrix(q)).max() > 0.3 * np.abs(
        cen.mass_matrix(q)).max()
    assert np.linalg.norm(tip.gravity(q) - cen.gravity(q)) > 0.3 * np.linalg.norm(cen.gravity(q))
    # Mass at the tip is farther from the base: more inertia, more gravity torque on theta.
    assert tip.mass_matrix(q)[1, 1] > cen.mass_matrix(q)[1, 1]
    assert tip.gravity(q)[1] > cen.gravity(q)[1] > 0
    # Kinematics, stiffness, damping and actuation do not depend on where the mass is.
    np.testing.assert_allclose(tip.frames(q), cen.frames(q), atol=1e-15)
    for f in ("elastic", "damping", "actuation"):
        np.testing.assert_allclose(getattr(tip, f)(q), getattr(cen, f)(q), atol=1e-15)


def test_actuation_matrix_follows_the_chamber_convention() -> None:
    # A_theta,j = -G cos(phi - psi_j), A_phi,j = G theta sin(phi - psi_j) (params.py).
    m = model(2)
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = random_pcc(rng, 2)
        A = m.actuation(q)
        for i, seg in enumerate(m.params.segments):
            phi, th = q[2 * i], q[2 * i + 1]
            for j, psi in enumerate(chamber_angles(seg.chambers)):
                col = 3 * i + j
                assert A[2 * i + 1, col] == pytest.approx(-seg.actuator_gain * math.cos(phi - psi))
                assert A[2 * i, col] == pytest.approx(seg.actuator_gain * th * math.sin(phi - psi))
                other = [r for r in range(4) if r // 2 != i]
                np.testing.assert_array_equal(A[other, col], 0.0)


@pytest.mark.parametrize("chamber", [0, 1, 2])
def test_pressurizing_one_chamber_bends_toward_psi_plus_pi(chamber: int) -> None:
    # Without gravity the static equilibrium k(q) = A(q) p of a single pressurized chamber is
    # theta = G p / k_s in the plane phi = psi_j + pi, and nowhere else.
    params = arm(1, gravity=(0.0, 0.0, 0.0))
    m = ArmModel(params)
    seg = params.segments[0]
    p = np.zeros(3)
    p[chamber] = 0.5
    psi = chamber_angles(3)[chamber]
    theta_eq = seg.actuator_gain * 0.5 / seg.stiffness
    q_eq = np.array([psi + math.pi, theta_eq])
    residual = m.elastic(q_eq) + m.gravity(q_eq) - m.actuation(q_eq) @ p
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    # Bent toward the chamber itself the pressure pushes theta back (generalized force < 0),
    # and at a sideways plane it turns phi toward psi + pi.
    assert (m.actuation(np.array([psi, 0.3])) @ p)[1] < 0
    side = m.actuation(np.array([psi + math.pi / 2, 0.3])) @ p
    assert side[0] > 0  # d phi > 0 moves psi + pi/2 toward psi + pi
    # The tip of the equilibrium pose points along psi + pi in the base xy plane.
    x = m.tip_position(q_eq)
    assert math.atan2(x[1], x[0]) == pytest.approx(math.remainder(psi + math.pi, 2 * math.pi))
