"""The simulated arm: energy balance, statics against the model, coordinates, valves."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_model_kinematics import elastic_potential, gravity_potential

from sim_bus.plant import ArmPlant, ValveBank, true_params
from softarmd.model import PRESSURE_LIMIT_BAR, ArmModel, ArmParams, chamber_angles

PAYLOAD_KG = 0.025
# Without rotational inertia the point masses leave a fast relative mode (about -5100 1/s,
# arm.py); RK4 needs h |lambda| < 2.8, so the bare plant steps at 0.2 ms.
BARE_DT_S = 2e-4
_PLANTS: dict[str, ArmPlant] = {}


def bare_plant() -> ArmPlant:
    """Paper arm + 25 g payload, no rotational inertia: exactly the model's Lagrangian in
    (u, v), so energy and statics can be checked against the model. Reset before use."""
    if "bare" not in _PLANTS:
        _PLANTS["bare"] = ArmPlant(ArmParams.paper(PAYLOAD_KG), inertia=[(0.0, 0.0)] * 2,
                                   dt=BARE_DT_S)
    p = _PLANTS["bare"]
    p.set_pcc(np.zeros(4))
    p.set_payload(PAYLOAD_KG)
    p.t = 0.0
    return p


def to_pcc(uv: np.ndarray) -> np.ndarray:
    q = np.empty_like(uv)
    q[0::2] = np.arctan2(uv[1::2], uv[0::2])
    q[1::2] = np.hypot(uv[0::2], uv[1::2])
    return q


def test_unforced_damped_plant_loses_exactly_the_dissipated_energy() -> None:
    # E = 1/2 q'^T M q' + U_g + U_e, dE/dt = -q'^T D q' (no pressure). M and D come from the
    # model in the plant's (u, v) coordinates, the potentials from the independent reference.
    plant = bare_plant()
    params = plant.params
    m_uv = ArmModel(params, coords="uv")
    plant.set_pcc([0.3, 0.9, 2.0, 0.7], [1.0, -2.0, 0.5, 3.0])

    def energy() -> float:
        q_pcc = to_pcc(plant.q)
        kinetic = 0.5 * plant.dq @ m_uv.mass_matrix(plant.q) @ plant.dq
        return kinetic + gravity_potential(params, q_pcc) + elastic_potential(params, q_pcc)

    def dissipation() -> float:
        return float(plant.dq @ m_uv.damping(plant.q) @ plant.dq)

    steps = 5000  # 1 s
    E = np.empty(steps + 1)
    P = np.empty(steps + 1)
    E[0], P[0] = energy(), dissipation()
    zero = np.zeros(6)
    for k in range(steps):
        plant.step(zero, BARE_DT_S)
        E[k + 1], P[k + 1] = energy(), dissipation()
    dissipated = np.concatenate([[0.0], np.cumsum(0.5 * (P[1:] + P[:-1]) * BARE_DT_S)])
    lost = E[0] - E
    assert lost[-1] > 0.5 * (E[0] - E.min())  # a real loss, not noise
    assert (np.diff(E) <= 1e-12 * abs(E[0])).all()  # never gains energy
    np.testing.assert_allclose(lost, dissipated, atol=1e-4 * lost[-1])


def test_plant_settles_where_the_model_is_in_static_equilibrium() -> None:
    # The paper's step: p = (0.4, 0.3, 0, 1.1, 0.8, 0) bar.
    plant = bare_plant()
    p = np.array([0.4, 0.3, 0.0, 1.1, 0.8, 0.0])
    plant.step(p, 8.0)
    assert np.abs(plant.dq).max() < 1e-5
    m_uv = ArmModel(plant.params, coords="uv")
    residual = m_uv.gravity(plant.q) + m_uv.elastic(plant.q) - m_uv.actuation(plant.q) @ p
    scale = np.abs(m_uv.actuation(plant.q) @ p).max()
    assert np.abs(residual).max() < 1e-6 * scale
    # And the model in the paper's coordinates sees the same equilibrium and tip.
    m_pcc = ArmModel(plant.params)
    q = to_pcc(plant.q)
    res_pcc = m_pcc.gravity(q) + m_pcc.elastic(q) - m_pcc.actuation(q) @ p
    assert np.abs(res_pcc).max() < 1e-6 * scale
    np.testing.assert_allclose(plant.tip_base(), m_pcc.tip_position(q), atol=1e-12)


def test_heavier_payload_bends_less_under_the_same_pressure() -> None:
    p = np.array([0.6, 0.0, 0.0, 0.6, 0.0, 0.0])
    thetas = []
    for kg in (0.0, 0.05):
        plant = bare_plant()
        plant.set_payload(kg)
        plant.step(p, 3.0)
        thetas.append(to_pcc(plant.q)[1::2].sum())
    assert thetas[1] < thetas[0] - 0.02


def test_pcc_round_trip_and_the_straight_pose() -> None:
    plant = bare_plant()
    q = np.array([0.7, 0.4, -2.5, 0.9])
    dq = np.array([0.3, -1.2, 2.0, 0.5])
    plant.set_pcc(q, dq)
    np.testing.assert_allclose(plant.q, [0.4 * math.cos(0.7), 0.4 * math.sin(0.7),
                                         0.9 * math.cos(-2.5), 0.9 * math.sin(-2.5)])
    q2, dq2 = plant.pcc()
    np.testing.assert_allclose(q2, q, atol=1e-14)
    np.testing.assert_allclose(dq2, dq, atol=1e-13)
    plant.set_pcc(np.array([1.0, 0.0, -1.0, 0.0]), np.array([5.0, 0.2, 5.0, 0.0]))
    q3, dq3 = plant.pcc()
    assert np.isfinite(q3).all() and np.isfinite(dq3).all()
    np.testing.assert_array_equal(q3[1::2], 0.0)


def test_frames_match_the_model() -> None:
    plant = bare_plant()
    q = np.array([0.7, 0.4, -2.5, 0.9])
    plant.set_pcc(q)
    m = ArmModel(plant.params)
    np.testing.assert_allclose(plant.frames_base(), m.frames(q), atol=1e-13)
    np.testing.assert_allclose(plant.tip_base(), m.tip_position(q), atol=1e-13)


@pytest.mark.parametrize("chamber", [0, 1, 2])
def test_one_pressurized_chamber_bends_the_hanging_arm_toward_psi_plus_pi(chamber: int) -> None:
    # The convention holds in simulation, under gravity: chamber j of both segments at 0.6 bar.
    plant = bare_plant()
    p = np.zeros(6)
    p[[chamber, 3 + chamber]] = 0.6
    plant.step(p, 3.0)
    x = plant.tip_base()
    psi = chamber_angles(3)[chamber]
    assert math.hypot(x[0], x[1]) > 0.02
    assert math.atan2(x[1], x[0]) == pytest.approx(math.remainder(psi + math.pi, 2 * math.pi),
                                                   abs=1e-6)
    q = to_pcc(plant.q)
    np.testing.assert_allclose(np.remainder(q[0::2] - psi, 2 * math.pi), math.pi, atol=1e-6)


def test_bad_inputs_are_refused() -> None:
    plant = bare_plant()
    for kg in (-0.01, math.nan, 2.0):
        with pytest.raises(ValueError, match="payload: must be in"):
            plant.set_payload(kg)
    with pytest.raises(FloatingPointError, match="non-finite"):
        plant.step(np.array([math.nan, 0, 0, 0, 0, 0]), BARE_DT_S)
    plant.set_pcc(np.zeros(4))  # usable again after the reset


def test_true_parameters_differ_from_the_nominal_model() -> None:
    nom, tru = ArmParams.paper(), true_params(0.012)
    assert tru.payload_mass == 0.012
    for s_nom, s_true in zip(nom.segments, tru.segments, strict=True):
        assert s_true.length == s_nom.length
        for f in ("mass", "stiffness", "damping", "actuator_gain"):
            assert getattr(s_true, f) != getattr(s_nom, f)


def test_valves_dead_time_then_first_order_lag() -> None:
    dt, tau, dead = 0.002, 0.03, 0.01
    v = ValveBank(2, tau_s=tau, dead_time_s=dead, dt=dt)
    out = np.array([v.step(np.array([1.0, 3.0])).copy() for _ in range(200)])
    t = (np.arange(200) + 1) * dt
    delay_steps = round(dead / dt)
    np.testing.assert_array_equal(out[:delay_steps, 0], 0.0)  # nothing before the dead time
    assert out[delay_steps, 0] > 0.0
    # First-order: 1 - exp(-k dt / tau) after k steps of the delayed setpoint.
    k = np.arange(1, 200 - delay_steps + 1)
    np.testing.assert_allclose(out[delay_steps:, 0], 1 - np.exp(-k * dt / tau), rtol=1e-12)
    assert t[-1] > 10 * tau and out[-1, 0] == pytest.approx(1.0, abs=1e-4)
    # A valve cannot exceed its supply, and the peak above the project limit is reported.
    assert out[:, 1].max() <= 2.0
    assert v.over_limit and v.peak_bar > PRESSURE_LIMIT_BAR
    v.vent()
    for _ in range(200):
        v.step(np.zeros(2))
    assert v.pressure_bar.max() < 1e-3
    with pytest.raises(ValueError, match="tau_s > 0"):
        ValveBank(1, tau_s=0.0)


def test_valves_pass_a_nan_setpoint_on_its_channel_only() -> None:
    v = ValveBank(2, tau_s=0.03, dead_time_s=0.0, dt=0.002)
    for _ in range(50):
        p = v.step(np.array([np.nan, 0.8]))
    assert np.isnan(p[0]) and 0.5 < p[1] < 0.8
    assert v.peak_bar == p[1]  # the peak follows the channels that have a value


def test_make_plant_pcc_is_the_arm_plant_unchanged() -> None:
    from sim_bus.plant import make_plant

    params = true_params(PAYLOAD_KG)
    made, direct = make_plant("pcc", params), ArmPlant(params)
    assert isinstance(made, ArmPlant) and made.dt == direct.dt == 1e-3
    assert make_plant("pcc", params, dt=5e-4).dt == 5e-4
    p = np.array([0.4, 0.3, 0.0, 1.1, 0.8, 0.0])
    for _ in range(200):
        made.step(p, 0.002)
        direct.step(p, 0.002)
    np.testing.assert_array_equal(made.q, direct.q)
    np.testing.assert_array_equal(made.frames_base(), direct.frames_base())
