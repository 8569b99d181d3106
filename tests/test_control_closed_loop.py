"""The adaptive controller in closed loop with the simulated arm (realistic valves and mocap),
run by the daemon's own loop on a simulated clock (sim_bus.experiments.sim_loop):
it beats the inverse-dynamics benchmark, stays under the pressure ceiling, and its stiffness
estimates move toward the plant's; plus the law-level identities those results rest on."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bus.experiments.sim_loop import RunLog, Scenario, run
from sim_bus.plant import truth
from softarmd.control import AdaptiveGains, Controller
from softarmd.model import PRESSURE_LIMIT_BAR, ArmModel, ArmParams
from softarmd.trajectory import Trajectory, circle

# The straight arm's tip (x, x') in the base frame: the paper's segments, 0.135 m each.
STRAIGHT_TIP = np.array([0.0, 0.0, 0.27, 0.0, 0.0, 0.0])

# 13.9 s of approach from the straight pose, then 6 s of the paper's slow circle.
RUN_S = 20.0

# What a_hat's stiffness entries should approach: the plant is stiffer/softer by STIFFNESS and
# its chambers weaker/stronger by ACTUATOR_GAIN, and the regressor cannot scale A, so the
# coefficient that reproduces the statics is k_s,true / (G_true / G_nominal).
KS_TARGET = tuple(k / g for k, g in zip(truth.STIFFNESS, truth.ACTUATOR_GAIN, strict=True))


def _short_circle() -> Trajectory:
    full = circle("low")
    n = int(RUN_S / full.dt) + 1
    return Trajectory(full.name, full.dt, full.x[:n], full.v[:n], full.a[:n], full.path_start_s)


@pytest.fixture(scope="module")
def runs() -> dict[str, tuple[RunLog, Controller]]:
    out = {}
    traj = _short_circle()
    for name in ("AC", "ID"):
        ctrl = Controller(ArmParams.paper())
        sc = Scenario(traj, controller=name, payload_kg=0.012)
        out[name] = (run(sc, controller=ctrl), ctrl)
    return out


def test_ac_beats_id_and_meets_the_circle_target(runs) -> None:
    ac, idc = runs["AC"][0].tracking(), runs["ID"][0].tracking()
    assert ac["mean_error_cm"] <= 0.5  # the circle target
    assert ac["mean_error_cm"] < 0.2 * idc["mean_error_cm"]  # far beyond the paper's 0.62
    assert ac["max_error_cm"] < 1.0


def test_ac_stays_under_the_ceiling_without_saturating(runs) -> None:
    log = runs["AC"][0]
    assert log.p_cmd.max() <= PRESSURE_LIMIT_BAR
    assert log.p_meas.max() <= PRESSURE_LIMIT_BAR + 1e-9
    assert log.tracking()["saturated_fraction"] == 0.0
    # No chatter: cycle-to-cycle command changes are mocap noise, ~0.02 bar (0.09 bar when the
    # (phi, theta) law chattered segment 2 near the straight pose).
    assert np.diff(log.p_cmd, axis=0).std(axis=0).max() < 0.04


def test_adaptation_moves_stiffness_toward_the_plant(runs) -> None:
    log, ctrl = runs["AC"]
    names = ctrl.layout.names
    for i, target in enumerate(KS_TARGET):
        k = names.index(f"ks{i + 1}")
        rel = log.a_hat[-1, k] / ctrl.a_nominal[k]
        # Started at 1 (nominal): moved the right way by at least a third of the gap, and ends
        # closer to the plant than it started.
        assert (1.0 - rel) / (1.0 - target) > 1 / 3, (names[k], rel, target)
        assert abs(rel - target) < abs(1.0 - target), (names[k], rel, target)
    # Nothing ran to the projection bounds (the drift the bounds used to catch).
    rel_all = log.a_hat[-1] / ctrl.a_nominal
    assert (rel_all > 0.5).all() and (rel_all < 2.0).all()


# -- law-level identities --------------------------------------------------------------------

@pytest.fixture(scope="module")
def uv_model() -> ArmModel:
    return ArmModel(ArmParams.paper(), coords="uv")


def _sig(e: np.ndarray, alpha: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
    r2 = e * e + eps * eps
    return e * r2 ** ((alpha - 1) / 2), r2 ** ((alpha - 3) / 2) * (alpha * e * e + eps * eps)


def test_regressor_sees_reference_rates_as_given(uv_model: ArmModel) -> None:
    # Curvature-space AC in (u, v): q'_r and q''_r have closed forms, so tau (with K_D = 0 and
    # b_hat = 0) must equal the model's Y(q, q', q'_r, q''_r) a exactly. Differentiating
    # q'_r(q) inside the regressor (the old bug) broke this by ~10 % of tau.
    g = AdaptiveGains(K_D=0.0, Psi=0.0, preview=0.0)
    c = Controller(ArmParams.paper(), coords="uv", gains=g)
    c.select("ac_curvature")
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-0.8, 0.8, 4)
        dq = rng.normal(0.0, 0.5, 4)
        q_d, v_d, a_d = q + rng.normal(0, 0.05, 4), rng.normal(0, 0.3, 4), rng.normal(0, 1, 4)
        c.reset_adaptation()
        res = c.step(q, dq, np.concatenate([q_d, v_d, a_d]), np.zeros(6))
        s_e, ds_e = _sig(q_d - q, g.alpha, g.sig_eps)
        dq_r = v_d + g.Lambda * s_e
        ddq_r = a_d + g.Lambda * ds_e * (v_d - dq)
        expected = uv_model.regressor(q, dq, dq_r, ddq_r) @ c.a_nominal
        np.testing.assert_allclose(res.tau, expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.s, dq - dq_r, rtol=1e-9, atol=1e-12)


def test_pcc_and_uv_inputs_give_the_same_pressures() -> None:
    pcc, uv = Controller(ArmParams.paper()), Controller(ArmParams.paper(), coords="uv")
    rng = np.random.default_rng(5)
    for law in ("ac_task", "id_task"):
        pcc.select(law)
        uv.select(law)
        for _ in range(10):
            q = np.array([rng.uniform(-3, 3), rng.uniform(0.1, 1.0),
                          rng.uniform(-3, 3), rng.uniform(0.1, 1.0)])
            dq = rng.normal(0, 0.3, 4)
            quv, dquv = np.zeros(4), np.zeros(4)
            for i in range(2):
                phi, th, dphi, dth = q[2 * i], q[2 * i + 1], dq[2 * i], dq[2 * i + 1]
                quv[2 * i:2 * i + 2] = th * math.cos(phi), th * math.sin(phi)
                dquv[2 * i:2 * i + 2] = (dth * math.cos(phi) - th * math.sin(phi) * dphi,
                                         dth * math.sin(phi) + th * math.cos(phi) * dphi)
            ref = np.concatenate([[0.05, -0.03, 0.24], rng.normal(0, 0.02, 3), np.zeros(3)])
            pcc.reset_adaptation()
            uv.reset_adaptation()
            tip = np.concatenate([[0.05, -0.03, 0.245], rng.normal(0, 0.02, 3)])
            p1 = pcc.step(q, dq, ref, tip).p_bar.copy()
            p2 = uv.step(quv, dquv, ref, tip).p_bar.copy()
            np.testing.assert_allclose(p1, p2, atol=1e-9)
            np.testing.assert_allclose(pcc.a_hat, uv.a_hat, rtol=1e-12)


def test_leakage_pulls_a_hat_toward_nominal_at_rest() -> None:
    # Straight, at rest, on target: s = 0, so only the leakage moves a_hat.
    g = AdaptiveGains(leakage=0.5)
    c = Controller(ArmParams.paper(), gains=g, dt=0.002)
    a0 = 1.5 * c.a_nominal
    c.a_hat[:] = a0
    ref = np.array([0.0, 0.0, 0.27, 0, 0, 0, 0, 0, 0])
    res = c.step(np.zeros(4), np.zeros(4), ref, STRAIGHT_TIP)
    np.testing.assert_allclose(res.s, 0.0, atol=1e-12)
    expected = a0 - 0.002 * 0.5 * (a0 - c.a_nominal)
    np.testing.assert_allclose(c.a_hat, expected, rtol=1e-12)


def test_straight_pose_gives_no_force_and_no_nan() -> None:
    # The pose where (phi, theta) is singular: the law runs in (u, v) and stays regular.
    c = Controller(ArmParams.paper())
    ref = np.array([0.0, 0.0, 0.27, 0, 0, 0, 0, 0, 0])
    for law in ("ac_task", "id_task"):
        c.select(law)
        c.reset_adaptation()
        res = c.step(np.array([1.3, 0.0, -2.0, 0.0]), np.zeros(4), ref, STRAIGHT_TIP)
        assert res.finite
        np.testing.assert_allclose(res.p_bar, 0.0, atol=1e-9)
        np.testing.assert_allclose(res.tau, 0.0, atol=1e-12)


def test_curvature_space_reference_in_pcc_tracks_through_phi_wrap() -> None:
    # A phi reference running across +-pi: the (u, v) law has no angle to wrap.
    from sim_bus.plant import ArmPlant, ValveBank, true_params

    c = Controller(ArmParams.paper())
    c.select("ac_curvature")
    plant, valves = ArmPlant(true_params(0.0)), ValveBank(6)
    errs = []
    for k in range(int(12.0 / 0.002)):
        t = k * 0.002
        q, dq = plant.pcc()
        q_d = np.array([2.5 + 0.6 * t, 0.5, 2.8 + 0.6 * t, 0.4])
        ref = np.concatenate([q_d, [0.6, 0.0, 0.6, 0.0], np.zeros(4)])
        res = c.step(q, dq, ref, np.zeros(6))
        plant.step(valves.step(res.p_bar), 0.002)
        if t > 8.0:
            e = q - q_d
            e[0::2] = np.remainder(e[0::2] + math.pi, 2 * math.pi) - math.pi
            errs.append(np.abs(e))
    assert np.max(errs) < 0.05


def test_preview_equals_the_extrapolated_reference() -> None:
    h = 0.02
    ahead = Controller(ArmParams.paper(), gains=AdaptiveGains(preview=h))
    plain = Controller(ArmParams.paper(), gains=AdaptiveGains(preview=0.0))
    q, dq = np.array([0.4, 0.5, -0.3, 0.4]), np.array([0.1, -0.2, 0.05, 0.1])
    x, v, a = np.array([0.06, -0.04, 0.23]), np.array([0.05, 0.02, -0.01]), np.array([0.1, 0, 0])
    tip = np.array([0.05, -0.03, 0.24, 0.01, 0.0, 0.0])
    p1 = ahead.step(q, dq, np.concatenate([x, v, a]), tip).p_bar.copy()
    p2 = plain.step(q, dq, np.concatenate([x + h * v + h * h / 2 * a, v + h * a, a]), tip).p_bar
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    # The ID benchmark ignores it.
    ahead.select("id_task")
    plain.select("id_task")
    ref = np.concatenate([x, v, a])
    np.testing.assert_array_equal(ahead.step(q, dq, ref, tip).p_bar,
                                  plain.step(q, dq, ref, tip).p_bar)
