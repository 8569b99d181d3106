"""The practitioners' baseline (static inverse + task-space PID): its inverse kinematics reaches
x_d, its statics feedforward holds q_d on the nominal PCC arm, and its integral winds up no
further while the valves are at the ceiling."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sim_bus.plant import ArmPlant
from softarmd.control import Controller, StaticPidGains
from softarmd.model import ArmModel, ArmParams

IK_CYCLES = 400  # cycles at a fixed reference: the warm-started IK has converged long before
SETTLE_S = 6.0  # the nominal arm's slowest mode settles within ~1 s


@pytest.fixture(scope="module")
def feedforward_only() -> Controller:
    c = Controller(ArmParams.paper(), coords="uv",
                   pid_gains=StaticPidGains(Kp=0.0, Ki=0.0, Kd=0.0))
    c.select("static_pid")
    return c


@pytest.fixture(scope="module")
def uv_model() -> ArmModel:
    return ArmModel(ArmParams.paper(), coords="uv")


def _converge(c: Controller, x_d: np.ndarray, q: np.ndarray) -> np.ndarray:
    ref = np.concatenate([x_d, np.zeros(6)])
    tip = np.concatenate([x_d, np.zeros(3)])
    c.reset_adaptation()
    for _ in range(IK_CYCLES):
        p = c.step(q, np.zeros(4), ref, tip).p_bar.copy()
    return p


@settings(max_examples=6, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(uv=arrays(float, 4, elements=st.floats(-0.7, 0.7)))
def test_statics_feedforward_holds_q_d_on_the_nominal_pcc_arm(
        feedforward_only: Controller, uv_model: ArmModel, uv: np.ndarray) -> None:
    c = feedforward_only
    x_d = uv_model.tip_position(uv)  # a reachable target
    p_ff = _converge(c, x_d, uv)
    q_d = c.w[3:].copy()
    # IK reached x_d, to the bias its damped inverse leaves against the null-space pull
    np.testing.assert_allclose(uv_model.tip_position(q_d), x_d, atol=1e-5)
    assert (p_ff >= 0).all() and (p_ff <= 1.2).all()
    plant = ArmPlant(ArmParams.paper())  # the nominal PCC arm, ideal valves
    plant.step(p_ff, SETTLE_S)
    # To the allocation's damped inverse (A p = 0.9998 tau): 1 mrad, 0.2 mm at the tip.
    np.testing.assert_allclose(plant.q, q_d, atol=1e-3)
    np.testing.assert_allclose(plant.tip_base(), x_d, atol=2e-4)
    np.testing.assert_allclose(plant.dq, 0.0, atol=1e-4)


def test_ik_prefers_least_bending(feedforward_only: Controller, uv_model: ArmModel) -> None:
    # Two postures reach the same tip; the null-space step settles on the one bending less.
    c = feedforward_only
    s_shape = np.array([0.6, 0.0, -0.3, 0.0])
    x_d = uv_model.tip_position(s_shape)
    _converge(c, x_d, s_shape)
    q_d = c.w[3:]
    assert np.sum(q_d**2) < np.sum(s_shape**2) - 1e-3
    np.testing.assert_allclose(uv_model.tip_position(q_d), x_d, atol=1e-5)


def test_integral_is_frozen_at_the_ceiling() -> None:
    c = Controller(ArmParams.paper(), coords="uv", p_max_bar=0.3,
                   pid_gains=StaticPidGains(Kp=50.0, Ki=100.0, Kd=0.0, i_max=1.0))
    c.select("static_pid")
    c.reset_adaptation()
    x_d = np.array([0.02, 0.0, 0.269])
    ref = np.concatenate([x_d, np.zeros(6)])
    straight = np.array([0.0, 0.0, 0.27, 0.0, 0.0, 0.0])  # the tip far from x_d: saturates
    for _ in range(50):
        res = c.step(np.zeros(4), np.zeros(4), ref, straight)
        assert res.saturated
    np.testing.assert_array_equal(c.w[:3], 0.0)
    # Off the ceiling the integral runs, clipped to i_max.
    near = np.concatenate([x_d - 1e-4, np.zeros(3)])
    res = c.step(np.zeros(4), np.zeros(4), ref, near)
    assert not res.saturated
    np.testing.assert_allclose(c.w[:3], np.full(3, 1e-4 * c.dt), rtol=1e-9)
