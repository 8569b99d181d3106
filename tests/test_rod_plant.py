"""The rod plant (sim_bus/plant/rod.py): the PCC limit, energy, chamber directions, torsion,
payload, and the Plant interface it shares with the PCC plant."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim_bus.plant import ArmPlant, make_plant, true_params
from sim_bus.plant.arm import pcc_from_uv
from sim_bus.plant.rod import RodPlant
from sim_bus.plant.rod_model import PAYLOAD_FLOOR_KG
from softarmd.model import chamber_angles

STEP_S = 0.002  # the control step: the unit the plants are driven in
SETTINGS = settings(max_examples=8, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
_CACHE: dict[str, object] = {}


def no_gravity_params():
    return replace(true_params(0.0), gravity=(0.0, 0.0, 0.0))


def cached(name: str, build):
    if name not in _CACHE:
        _CACHE[name] = build()
    return _CACHE[name]


def run(plant, p: np.ndarray, seconds: float) -> None:
    for _ in range(round(seconds / STEP_S)):
        plant.step(p, STEP_S)


def pcc_statics_uv(params, p: np.ndarray) -> np.ndarray:
    """Gravity off: k_s (u_i, v_i) = A p, with A_j = -G (cos psi_j, sin psi_j) (dynamics.py)."""
    uv, col = np.zeros(2 * params.n), 0
    for i, seg in enumerate(params.segments):
        for psi in chamber_angles(seg.chambers):
            uv[2 * i:2 * i + 2] -= seg.actuator_gain * p[col] * np.array(
                [math.cos(psi), math.sin(psi)]) / seg.stiffness
            col += 1
    return uv


def joint_rotvecs(rod: RodPlant) -> np.ndarray:
    """(joints, 3) rotation vectors of every ball joint, child frame."""
    qpos = rod.data.qpos.reshape(-1, 4)
    out = np.zeros((len(qpos), 3))
    for k, (w, x, y, z) in enumerate(qpos):
        s = math.sqrt(x * x + y * y + z * z)
        if s > 0:
            out[k] = 2 * math.atan2(s, w) / s * np.array([x, y, z])
    return out


# ---- the PCC limit ---------------------------------------------------------------------------

@SETTINGS
@given(st.lists(st.floats(0.0, 1.2), min_size=6, max_size=6))
def test_uniform_moment_without_gravity_settles_on_arcs_at_the_pcc_statics(p_list) -> None:
    params = no_gravity_params()
    rod = cached("nog_rod", lambda: RodPlant(params))
    pcc = cached("nog_pcc", lambda: ArmPlant(params))
    p = np.array(p_list)
    rod.set_pcc(np.zeros(4))
    # 6 s: after 4 s the slowest case (one chamber of segment 1) still moved at 2e-5 rad/s,
    # 1e-5 rad from its statics; after 6 s it is at 1e-7 rad/s, 2e-8 rad.
    run(rod, p, 6.0)
    assert np.abs(rod.data.qvel).max() < 1e-6  # settled (joint rates in rad/s)
    uv = pcc_statics_uv(params, p)
    pcc.set_pcc(pcc_from_uv(uv, np.zeros_like(uv))[0])
    # the tip agrees with the PCC statics within 1 mm, and so does each segment's end
    assert np.linalg.norm(rod.tip_base() - pcc.tip_base()) < 1e-3
    assert np.abs(rod.frames_base()[:, :3, 3] - pcc.frames_base()[:, :3, 3]).max() < 1e-3
    # Segment 1 exactly; segment 2 within the junction's discretization error: the joint
    # between two arcs in different planes turns by exp(a) exp(b) (a, b: half sub-arcs),
    # whose rotation vector has a twist part |a x b| / 2 <= theta_1 theta_2 / (8 links^2)
    # that the twist spring resists, turning segment 2's plane slightly (0.013 rad at 2 rad).
    N = rod.settings.links
    np.testing.assert_allclose(rod.q[:2], uv[:2], atol=1e-5)
    th = np.hypot(uv[0::2], uv[1::2])
    assert np.abs(rod.q[2:] - uv[2:]).max() < 1e-4 + th[1] * th[0] * th[1] / (4 * N**2)
    # each segment is an arc: every joint inside it turns by the same rotation, untwisted
    rv = joint_rotvecs(rod)
    for i in range(2):
        inner = rv[i * N + 1:(i + 1) * N]
        np.testing.assert_allclose(inner, np.broadcast_to(inner[0], inner.shape), atol=1e-5)
        np.testing.assert_allclose(inner[0], np.array([-uv[2 * i + 1], uv[2 * i], 0.0]) / N,
                                   atol=1e-4)


# ---- energy ----------------------------------------------------------------------------------

def test_unforced_damped_rod_loses_exactly_the_damping_work() -> None:
    rod = RodPlant(true_params(0.025))
    rod.set_pcc([0.3, 0.9, 2.0, 0.7], [1.0, -2.0, 0.5, 3.0])
    steps = 500  # 1 s
    E, P = np.empty(steps + 1), np.empty(steps + 1)
    zero = np.zeros(6)

    def sample(k: int) -> None:
        pot, kin = rod.energy()
        E[k], P[k] = pot + kin, rod.dissipation_w()

    sample(0)
    for k in range(steps):
        rod.step(zero, STEP_S)
        sample(k + 1)
    assert np.all(np.diff(E) <= 1e-9), np.diff(E).max()  # never increases
    drop = E[0] - E[-1]
    work = float(np.sum(0.5 * (P[1:] + P[:-1])) * STEP_S)  # trapezoid of the damper power
    assert drop > 0.5 * (E[0] - E.min()) > 0
    assert abs(drop - work) < 0.03 * drop, (drop, work)


# ---- chamber directions, torsion, payload ----------------------------------------------------

@pytest.mark.parametrize("chamber", range(6))
def test_one_chamber_bends_the_hanging_rod_as_the_pcc_plant_toward_psi_plus_pi(chamber) -> None:
    params = true_params(0.0)
    p = np.zeros(6)
    p[chamber] = 0.6
    tips = []
    for plant in (cached("rod", lambda: RodPlant(params)),
                  cached("pcc", lambda: ArmPlant(params))):
        plant.set_pcc(np.zeros(4))
        run(plant, p, 2.0)
        tips.append(plant.tip_base()[:2])
    psi = chamber_angles(3)[chamber % 3] + math.pi  # params.py: toward psi_j + pi
    want = np.array([math.cos(psi), math.sin(psi)])
    for xy in tips:
        assert np.linalg.norm(xy) > 0.01 and xy @ want / np.linalg.norm(xy) > 0.99, (xy, want)


def tip_twist(rod: RodPlant) -> float:
    R = rod.frames_base()[-1, :3, :3]
    return math.atan2(R[1, 0], R[0, 0])


def test_a_twisting_torque_is_resisted_by_the_torsion_springs_and_decays() -> None:
    rod = RodPlant(true_params(0.0))
    rod.set_pcc(np.zeros(4))
    torque = 2e-3  # N m about the straight arm's axis, at the tip
    rod.data.xfrc_applied[rod.model.body("payload").id, 3:] = (0.0, 0.0, torque)
    run(rod, np.zeros(6), 4.0)
    # the rod's continuum twist T sum(L_i / GJ_i): the joints plus the tip's half link
    k_t = rod.layout.twist_stiffness
    expected = torque * float(np.sum(1.0 / k_t) + 0.5 / k_t[-1])
    assert tip_twist(rod) == pytest.approx(expected, rel=0.02)
    np.testing.assert_allclose(rod.tip_base(), [0, 0, 0.27], atol=1e-9)  # twist only
    rod.data.xfrc_applied[:] = 0.0
    run(rod, np.zeros(6), 0.2)
    partly = tip_twist(rod)
    run(rod, np.zeros(6), 4.0)
    assert 0 < partly < expected and abs(tip_twist(rod)) < 0.02 * expected


def test_payload_lowers_and_unbends_the_tip() -> None:
    rod = cached("rod", lambda: RodPlant(true_params(0.0)))
    p = np.array([0.8, 0.0, 0.0, 0.8, 0.0, 0.0])
    z, r = [], []
    for kg in (0.0, 0.012, 0.025):
        rod.set_pcc(np.zeros(4))
        rod.set_payload(kg)
        assert rod.payload_kg == kg
        run(rod, p, 3.0)
        tip = rod.tip_base()
        z.append(tip[2])  # base z points down the hanging arm: larger is lower
        r.append(math.hypot(tip[0], tip[1]))
    rod.set_payload(0.0)
    assert z[0] < z[1] < z[2] and r[0] > r[1] > r[2]
    assert z[2] - z[0] > 1e-3


def test_the_hanging_rod_stays_straight_with_its_mass_spread_along_it() -> None:
    params = true_params(0.025)
    rod = RodPlant(params)
    run(rod, np.zeros(6), 0.5)
    np.testing.assert_allclose(rod.tip_base(), [0, 0, 0.27], atol=1e-12)
    np.testing.assert_allclose(rod.q, 0.0, atol=1e-12)
    masses = rod.model.body_mass[1:-1]
    assert len(masses) == 2 * rod.settings.links
    assert masses.sum() == pytest.approx(sum(s.mass for s in params.segments))
    assert rod.payload_kg == pytest.approx(0.025)


# ---- the interface ---------------------------------------------------------------------------

@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2),
       st.lists(st.floats(0.0, 2.0), min_size=2, max_size=2))
def test_set_pcc_lays_the_arcs_the_pcc_plant_has(phis, thetas) -> None:
    params = true_params(0.0)
    rod = cached("rod", lambda: RodPlant(params))
    pcc = cached("pcc", lambda: ArmPlant(params))
    q = np.array([phis[0], thetas[0], phis[1], thetas[1]])
    rod.set_pcc(q)
    pcc.set_pcc(q)
    # chords are shorter than the arc by (theta / links)^2 / 24: < 0.5 mm at 2 rad
    assert np.abs(rod.frames_base()[:, :3, 3] - pcc.frames_base()[:, :3, 3]).max() < 5e-4
    np.testing.assert_allclose(rod.frames_base()[:, :3, :3], pcc.frames_base()[:, :3, :3],
                               atol=1e-9)
    np.testing.assert_allclose(rod.q, pcc.q, atol=1e-9)
    q_back, _ = rod.pcc()
    np.testing.assert_allclose(q_back[1::2], q[1::2], atol=1e-9)


def test_velocities_from_set_pcc_come_back_as_dq() -> None:
    params = true_params(0.0)
    rod = cached("rod", lambda: RodPlant(params))
    pcc = cached("pcc", lambda: ArmPlant(params))
    q, dq = np.array([0.3, 0.8, -1.0, 0.6]), np.array([1.0, -2.0, 0.5, 3.0])
    rod.set_pcc(q, dq)
    pcc.set_pcc(q, dq)
    # the end frame's rate is extrapolated from the last link: first order in the link angle
    np.testing.assert_allclose(rod.dq, pcc.dq, atol=0.02 * np.abs(pcc.dq).max())
    _, dq_back = rod.pcc()
    np.testing.assert_allclose(dq_back, dq, atol=0.05)


def test_factory_builds_both_plants_behind_one_interface() -> None:
    params = true_params(0.012)
    for kind in ("pcc", "rod"):
        plant = make_plant(kind, params)
        assert (plant.n, plant.nq, plant.t) == (2, 4, 0.0)
        assert plant.payload_kg == pytest.approx(0.012)
        plant.step(np.full(6, 0.1), STEP_S)
        assert plant.t == pytest.approx(STEP_S)
        assert plant.frames_base().shape == (3, 4, 4) and plant.tip_base().shape == (3,)
        assert plant.q.shape == plant.dq.shape == (4,)
    assert isinstance(make_plant("rod", params, dt=5e-4), RodPlant)
    with pytest.raises(ValueError, match="plant: must be one of pcc, rod"):
        make_plant("cosserat", params)
    rod = make_plant("rod", params)
    with pytest.raises(ValueError, match="payload"):
        rod.set_payload(-0.1)


def test_a_payload_set_at_run_time_is_the_payload_built_into_the_model() -> None:
    import mujoco

    runtime = RodPlant(true_params(0.0))
    runtime.set_payload(0.025)
    built = RodPlant(true_params(0.0))
    floor = f'mass="{PAYLOAD_FLOOR_KG!r}"'
    assert built.layout.xml.count(floor) == 1  # the payload body's
    xml = built.layout.xml.replace(floor, 'mass="0.025"')
    model = mujoco.MjModel.from_xml_string(xml)
    np.testing.assert_allclose(runtime.model.body_subtreemass, model.body_subtreemass)
    data = mujoco.MjData(model)
    p = np.array([0.4, 0.3, 0.0, 1.1, 0.8, 0.0])
    for _ in range(250):
        runtime.step(p, STEP_S)
        data.qfrc_applied[:] = runtime.layout.moment_map @ p
        mujoco.mj_step(model, data, 2)
    np.testing.assert_allclose(runtime.data.qpos, data.qpos, atol=1e-12)
