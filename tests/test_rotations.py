"""The quaternion helpers (softarmd.estimate.rotations) and the simulated mocap built on them."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bus.plant import ArmPlant, MocapConfig, MocapModel, true_params
from softarmd.estimate.rotations import (
    matrix_from_quat,
    quat_from_matrix,
    quat_from_rotvec,
    quat_multiply,
    quat_tuple_from_matrix,
    rotvec_to_matrix,
)

angle = st.floats(-2 * math.pi, 2 * math.pi)
rotvec = st.tuples(angle, angle, angle)
R_WB = np.diag([1.0, -1.0, -1.0])  # the arm hangs from its base


def _same_rotation(a, b, tol: float = 1e-12) -> bool:
    """q and -q are one rotation."""
    a, b = np.asarray(a), np.asarray(b)
    return min(np.abs(a - b).max(), np.abs(a + b).max()) < tol


@settings(max_examples=300, deadline=None)
@given(rotvec)
def test_quat_from_rotvec_is_the_matrix_of_rodrigues(r) -> None:
    q = quat_from_rotvec(r)
    assert math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(np.array(q)), rotvec_to_matrix(np.array(r)),
                               atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(rotvec, rotvec)
def test_quat_multiply_composes_as_the_matrices_do(a, b) -> None:
    Ra, Rb = rotvec_to_matrix(np.array(a)), rotvec_to_matrix(np.array(b))
    q = quat_multiply(quat_from_matrix(Ra), quat_from_matrix(Rb))
    assert _same_rotation(q, quat_from_matrix(Ra @ Rb))


@settings(max_examples=300, deadline=None)
@given(rotvec)
def test_quat_from_matrix_has_w_at_least_0_and_round_trips(r) -> None:
    R = rotvec_to_matrix(np.array(r))
    q = quat_from_matrix(R)
    assert q.shape == (4,) and q[0] >= 0.0
    assert quat_tuple_from_matrix(R) == tuple(q.tolist())
    np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)


def test_half_turns_take_each_of_shepperds_branches() -> None:
    for k, R in enumerate((np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                           np.diag([-1.0, -1, 1]))):
        np.testing.assert_array_equal(quat_from_matrix(R), np.eye(4)[k])
    assert quat_from_rotvec((0.0, 0.0, 1e-13)) == (1.0, 0.0, 0.0, 0.0)


def _world(frames: np.ndarray, p_wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = frames[:, :3, 3] @ R_WB.T + p_wb
    return pos, np.array([quat_from_matrix(R_WB @ F[:3, :3]) for F in frames])


def test_a_noise_free_capture_is_the_true_pose_in_the_world_frame() -> None:
    plant = ArmPlant(true_params(0.025))
    plant.set_pcc(np.array([0.4, 0.3, -1.0, 0.5]))
    p_wb = np.array([0.1, -0.2, 1.5])
    mocap = MocapModel(MocapConfig(position_noise_m=0.0, rotation_noise_rad=0.0,
                                   dropout_prob=0.0), R_WB, p_wb)
    frames = plant.frames_base()
    mocap.capture(0, frames)
    (frame,) = mocap.deliver(10**12)
    pos, quat = _world(frames, p_wb)
    np.testing.assert_allclose(frame.positions, pos, atol=1e-15)
    np.testing.assert_allclose(frame.quats_wxyz, quat, atol=1e-15)


def test_capture_noise_has_its_configured_size() -> None:
    plant = ArmPlant(true_params(0.025))
    p_wb = np.zeros(3)
    cfg = MocapConfig(position_noise_m=2e-4, rotation_noise_rad=1.5e-3, dropout_prob=0.0)
    mocap = MocapModel(cfg, R_WB, p_wb)
    frames = plant.frames_base()  # straight: the tip body's true w is 0 (a half turn)
    pos, quat = _world(frames, p_wb)
    dp, angles = [], []
    for k in range(2000):
        mocap.capture(k, frames)
    for f in mocap.deliver(10**15):
        assert np.all(f.quats_wxyz[:, 0] >= 0.0)
        dp.append(f.positions - pos)
        dots = np.abs(np.sum(f.quats_wxyz * quat, axis=1)).clip(max=1.0)
        angles.append(2 * np.arccos(dots))
    dp, angles = np.array(dp), np.array(angles)
    assert len(dp) == 2000
    np.testing.assert_allclose(dp.std(axis=0), cfg.position_noise_m, rtol=0.1)
    # The angle of a 3-D normal rotation vector: Maxwell, mean 2 sigma sqrt(2 / pi).
    np.testing.assert_allclose(angles.mean(axis=0),
                               2 * cfg.rotation_noise_rad * math.sqrt(2 / math.pi), rtol=0.1)
