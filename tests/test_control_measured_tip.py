"""The task-space laws on the measured tip: the same law as on the estimate's PCC tip when the arm
is PCC and mocap is exact, and a different one when the measured tip disagrees with the model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sim_bus.plant import ArmPlant
from softarmd.control import Controller
from softarmd.model import ArmModel, ArmParams

TASK_LAWS = ("ac_task", "id_task")
FD_STEP_S = 1e-6  # central difference of the plant's tip along (q, q'): O(h^2) ~ 1e-12 m/s


@pytest.fixture(scope="module")
def pair() -> tuple[Controller, Controller, ArmPlant]:
    nominal = ArmParams.paper()
    return (Controller(nominal, tip_source="measured"), Controller(nominal, tip_source="model"),
            ArmPlant(nominal))


def _exact_mocap_tip(plant: ArmPlant, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """The tip body an exact mocap sees on a PCC plant in (phi, theta, ...) state (q, q')."""
    plant.set_pcc(q + FD_STEP_S * dq, dq)
    ahead = plant.tip_base()
    plant.set_pcc(q - FD_STEP_S * dq, dq)
    behind = plant.tip_base()
    plant.set_pcc(q, dq)
    return np.concatenate([plant.tip_base(), (ahead - behind) / (2 * FD_STEP_S)])


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(law=st.sampled_from(TASK_LAWS),
       phi=arrays(float, 2, elements=st.floats(-3.0, 3.0)),
       theta=arrays(float, 2, elements=st.floats(0.05, 1.2)),
       dq=arrays(float, 4, elements=st.floats(-1.0, 1.0)),
       offset=arrays(float, 9, elements=st.floats(-0.02, 0.02)))
def test_measured_tip_law_equals_the_model_tip_law_on_a_pcc_arm_with_exact_mocap(
        pair, law: str, phi: np.ndarray, theta: np.ndarray, dq: np.ndarray,
        offset: np.ndarray) -> None:
    measured, model, plant = pair
    q = np.array([phi[0], theta[0], phi[1], theta[1]])
    tip = _exact_mocap_tip(plant, q, dq)
    ref = np.concatenate([tip[:3], tip[3:], np.zeros(3)]) + offset
    for c in (measured, model):
        c.select(law)
        c.reset_adaptation()
    r1 = measured.step(q, dq, ref, tip)
    p1, tau1, a1 = r1.p_bar.copy(), r1.tau.copy(), measured.a_hat.copy()
    r2 = model.step(q, dq, ref, np.full(6, 1e3))  # the model-tip law ignores the tip input
    np.testing.assert_allclose(p1, r2.p_bar, atol=1e-7)
    np.testing.assert_allclose(tau1, r2.tau, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(a1, model.a_hat, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(r1.x, tip[:3], atol=1e-15)  # x reported is the measured tip


def test_straight_pose_is_exact_with_the_measured_tip(pair) -> None:
    # Straight, at rest, the tip on the reference: no force, no pressure, finite everything.
    measured, _, _ = pair
    tip = np.array([0.0, 0.0, 0.27, 0.0, 0.0, 0.0])
    ref = np.concatenate([tip[:3], np.zeros(6)])
    for law in TASK_LAWS:
        measured.select(law)
        measured.reset_adaptation()
        res = measured.step(np.array([0.4, 0.0, -1.0, 0.0]), np.zeros(4), ref, tip)
        assert res.finite
        np.testing.assert_allclose(res.p_bar, 0.0, atol=1e-9)
        np.testing.assert_allclose(res.tau, 0.0, atol=1e-12)


def test_a_measured_tip_off_the_model_changes_the_command(pair) -> None:
    # The arm's true tip 1 cm beside the PCC tip of the estimate: the measured-tip law pushes
    # toward the reference from where the tip is, the model-tip law does not see the offset.
    measured, model, plant = pair
    q, dq = np.array([0.3, 0.5, -0.4, 0.4]), np.zeros(4)
    tip = _exact_mocap_tip(plant, q, dq)
    ref = np.concatenate([tip[:3], np.zeros(6)])
    off = tip.copy()
    off[0] += 0.01
    measured.select("ac_task")
    model.select("ac_task")
    for c in (measured, model):
        c.reset_adaptation()
    tau_meas = measured.step(q, dq, ref, off).tau.copy()
    tau_model = model.step(q, dq, ref, off).tau.copy()
    assert np.abs(tau_meas - tau_model).max() > 1e-4
    # It sees the 1 cm error, and it pushes the tip back toward -x: the task-space force
    # J^+T tau has a negative x component (the tip is at +x of the reference).
    measured.reset_adaptation()
    res = measured.step(q, dq, ref, off)
    assert res.error_norm == pytest.approx(0.01, rel=1e-9)
    J = ArmModel(ArmParams.paper()).jacobian(q)
    force = np.linalg.pinv(J.T) @ (res.tau - tau_model)
    assert force[0] < 0
