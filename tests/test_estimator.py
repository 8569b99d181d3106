"""Configuration estimation: exact poses give the exact configuration, the straight pose is
handled without NaN, and rates of a moving (simulated) arm match the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_model_kinematics import model, random_pcc
from test_plant import bare_plant

from sim_bus.plant import MocapConfig, MocapModel
from softarmd.estimate import ConfigurationEstimator
from softarmd.estimate.rotations import quat_from_matrix, rotvec_to_matrix

R_WB = np.diag([1.0, -1.0, -1.0])  # the hanging base, as in sim_loop.py


def world_quats(frames_base: np.ndarray, R_wb: np.ndarray = R_WB) -> np.ndarray:
    return np.array([quat_from_matrix(R_wb @ F[:3, :3]) for F in frames_base])


def wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, 2 * math.pi) - math.pi


@pytest.mark.parametrize("n", [1, 2, 3])
def test_configuration_from_exact_poses(n: int) -> None:
    rng = np.random.default_rng(n)
    m = model(n)
    q_out, dq_out = np.zeros(2 * n), np.zeros(2 * n)
    for k in range(20):
        q = random_pcc(rng, n, 0.01, 2.5)
        est = ConfigurationEstimator(n)
        R_wb = rotvec_to_matrix(rng.normal(size=3)) if k % 2 else R_WB  # any base orientation
        est.add_sample(world_quats(m.frames(q), R_wb), 1_000_000)
        assert est.estimate_into(1_000_000, q_out, dq_out)
        np.testing.assert_allclose(wrap(q_out[0::2] - q[0::2]), 0.0, atol=1e-9)
        np.testing.assert_allclose(q_out[1::2], q[1::2], atol=1e-9)
        np.testing.assert_array_equal(dq_out, 0.0)  # one sample: no motion known


def test_no_estimate_before_the_first_sample() -> None:
    est = ConfigurationEstimator(2)
    q_out = np.full(4, 7.0)
    assert est.estimate_into(0, q_out, np.zeros(4)) is False
    np.testing.assert_array_equal(q_out, 7.0)


def test_straight_pose_gives_no_nan_and_holds_phi() -> None:
    m = model(2)
    est = ConfigurationEstimator(2)
    q_out, dq_out = np.zeros(4), np.zeros(4)
    bent = np.array([0.7, 0.4, -2.0, 0.3])
    est.add_sample(world_quats(m.frames(bent)), 0)
    assert est.estimate_into(0, q_out, dq_out)
    # Straight 1 s later: the filter restarts on the long gap, so the estimate is exact.
    est.add_sample(world_quats(m.frames(np.zeros(4))), 1_000_000_000)
    assert est.estimate_into(1_000_000_000, q_out, dq_out)
    assert np.isfinite(q_out).all() and np.isfinite(dq_out).all()
    np.testing.assert_allclose(q_out[1::2], 0.0, atol=1e-12)
    np.testing.assert_allclose(q_out[0::2], bent[0::2], atol=1e-12)  # phi held
    # A fresh estimator that only ever saw the straight pose reports phi = 0.
    fresh = ConfigurationEstimator(2)
    fresh.add_sample(world_quats(m.frames(np.zeros(4))), 0)
    fresh.estimate_into(0, q_out, dq_out)
    np.testing.assert_array_equal(q_out, 0.0)


def test_bending_vector_is_smooth_through_straight() -> None:
    # One segment bent by Rz(phi) Ry(th) Rz(-phi) from an identity base: (u, v) is exact and
    # finite down to the straight pose, and phi is held below theta_min.
    uv, duv, q, dq = np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2)
    for th in (0.0, 1e-12, 1e-7, 1e-4, 0.3, 3.0):
        for phi in (0.0, 1.0, -2.5):
            axis = np.array([-math.sin(phi), math.cos(phi), 0.0])
            est = ConfigurationEstimator(1)
            est.add_sample(np.array([[1.0, 0, 0, 0], quat_from_matrix(rotvec_to_matrix(
                th * axis))]), 0)
            assert est.estimate_bending_into(0, uv, duv)
            assert np.isfinite(uv).all()
            assert uv[0] == pytest.approx(th * math.cos(phi), abs=1e-12)
            assert uv[1] == pytest.approx(th * math.sin(phi), abs=1e-12)
    est = ConfigurationEstimator(1)
    bent = quat_from_matrix(rotvec_to_matrix(np.array([-1.0, 0.0, 0.0]) * 0.2))  # phi = pi/2
    est.add_sample(np.array([[1.0, 0, 0, 0], bent]), 0)
    assert est.estimate_into(0, q, dq)
    assert q[0] == pytest.approx(math.pi / 2) and q[1] == pytest.approx(0.2)
    tiny = quat_from_matrix(rotvec_to_matrix(np.array([-1e-5, 1e-5, 0.0])))  # below theta_min
    est.add_sample(np.array([[1.0, 0, 0, 0], tiny]), 1_000_000_000)  # a long gap: restart
    assert est.estimate_into(1_000_000_000, q, dq)
    assert q[0] == pytest.approx(math.pi / 2)  # phi held
    assert q[1] == pytest.approx(math.hypot(1e-5, 1e-5))


# Rate error allowed, relative to the RMS rate: the 120 Hz constant-velocity filter lags a
# little, more so when it must predict across the mocap latency (measured: 7-9 % and 10-15 %).
@pytest.mark.parametrize(("latency_s", "rel_error"), [(0.0, 0.1), (0.008, 0.2)])
def test_rates_of_a_moving_arm_match_the_truth(latency_s: float, rel_error: float) -> None:
    # The plant moves under the paper's sin^2 pressures; mocap samples it at 120 Hz (exact
    # poses, optional latency); the estimate at each 2 ms control instant is compared with the
    # plant's true (phi, theta) and rates.
    plant = bare_plant()
    plant.set_pcc(np.array([0.3, 0.4, 0.3, 0.3]))
    cfg = MocapConfig(position_noise_m=0.0, rotation_noise_rad=0.0, dropout_prob=0.0,
                      latency_s=latency_s)
    mocap = MocapModel(cfg, R_WB, np.zeros(3))
    est = ConfigurationEstimator(2)
    dt = 0.002
    steps = 1500  # 3 s
    q_est, dq_est = np.zeros(4), np.zeros(4)
    errs, truth = [], []
    p = np.zeros(6)
    for k in range(steps):
        t = k * dt
        t_ns = round(t * 1e9)
        if mocap.due(t_ns):
            mocap.capture(t_ns, plant.frames_base())
        for fr in mocap.deliver(t_ns):
            est.add_sample(fr.quats_wxyz, fr.t_capture_ns)
        if est.estimate_into(t_ns, q_est, dq_est) and t > 1.0:
            q_true, dq_true = plant.pcc()
            errs.append(np.concatenate([wrap(q_est - q_true)[0::2], (q_est - q_true)[1::2],
                                        dq_est - dq_true]))
            truth.append(dq_true)
        # A steady bend on chamber 0 keeps theta away from 0 (where phi' is unbounded); on
        # top, rotating sin^2 pressures and a swell move phi and theta.
        swell = 1.0 + 0.5 * math.sin(2 * math.pi * t / 1.5)
        for i in range(3):
            p[i] = 0.15 * swell * math.sin(2 * math.pi * t / 4.0 + i * 2 * math.pi / 3) ** 2
            p[i + 3] = 0.3 * math.sin(2 * math.pi * t / 2.6 - i * 2 * math.pi / 3) ** 2
        p[0] += 0.6
        p[3] += 0.6
        plant.step(p, dt)
    errs, truth = np.array(errs), np.array(truth)
    rms_truth = np.sqrt((truth**2).mean(axis=0))
    rms_err = np.sqrt((errs[:, 4:] ** 2).mean(axis=0))
    assert (rms_truth > 0.5).all()  # it really moves, in every coordinate
    assert (rms_err < rel_error * rms_truth).all(), (rms_err, rms_truth)
    assert np.abs(errs[:, :4]).max() < 0.02  # angles within about a degree


def test_measured_tip_in_base_frame_predicted_to_the_control_instant() -> None:
    # A tip moving at constant velocity in the base frame, seen by mocap in the world frame of
    # a base that hangs and sits off the origin: the estimate is the base-frame position,
    # extrapolated from the last capture to the control instant, and its velocity.
    R_wb, p_wb = rotvec_to_matrix(np.array([math.pi, 0.0, 0.3])), np.array([0.5, -0.2, 1.4])
    est = ConfigurationEstimator(2)
    est.set_base_pose(R_wb, p_wb)
    tip = np.zeros(6)
    assert est.tip_into(0, tip) is False  # nothing measured yet
    x0, v = np.array([0.05, -0.03, 0.25]), np.array([0.02, 0.01, -0.005])
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    period_ns = round(1e9 / 120)
    for k in range(240):
        t_ns = k * period_ns
        x_b = x0 + v * t_ns * 1e-9
        positions = np.zeros((3, 3))
        positions[-1] = R_wb @ x_b + p_wb
        est.add_sample(quats, t_ns, positions)
    t_ctrl = 239 * period_ns + 8_000_000  # 8 ms after the last capture
    assert est.tip_into(t_ctrl, tip)
    np.testing.assert_allclose(tip[:3], x0 + v * t_ctrl * 1e-9, atol=1e-9)
    np.testing.assert_allclose(tip[3:], v, atol=1e-6)
    est.reset()
    assert est.tip_into(t_ctrl, tip) is False
