"""Mocap poses -> the controller's (phi_i, theta_i) and rates, and the measured tip, at the
control instant.

The tip body's position (world) goes to the arm's base frame with the configured base pose
(`set_base_pose`) and through its own constant-velocity Kalman filter, predicted to the control
instant like the configuration (which compensates the mocap latency). The task-space laws close
their loop on it (docs/control.md: on an arm that is not constant curvature the PCC tip of the
configuration estimate is off by about a centimetre).
"""

from __future__ import annotations

import math

import numpy as np

from softarmd.estimate.configuration import PoseToBending
from softarmd.estimate.filter import ConstantVelocityFilter

# Below this bending angle phi is not observable: it is held, and phi' is taken as 0.
THETA_MIN = 1e-3
# phi' = (u v' - v u') / theta^2 is regularized with theta^2 + THETA_SOFT^2 so that noise at
# near-straight poses does not turn into huge phi rates. The controller maps (phi, theta) back to
# bending vectors, where this costs a little tangential rate below theta ~0.05 only (Table II
# with (phi, theta) inputs equals the one with `estimate_bending_into` to 0.001 cm).
THETA_SOFT = 0.02
# Tip filter: meas_std is the mocap's marker-cluster noise (0.2 mm); accel_std 3 m/s^2 gives the
# filter the same bandwidth as the configuration's (30 rad/s^2 over 2 mrad).
TIP_MEAS_STD_M = 2e-4
TIP_ACCEL_STD = 3.0


class ConfigurationEstimator:
    """Filtered bending vectors (u_i, v_i) of every segment, converted to (phi_i, theta_i)."""

    def __init__(self, n_segments: int, *, meas_std: float = 2e-3, accel_std: float = 30.0,
                 tip_meas_std: float = TIP_MEAS_STD_M, tip_accel_std: float = TIP_ACCEL_STD
                 ) -> None:
        self.n = n_segments
        self._poses = PoseToBending(n_segments)
        self.filter = ConstantVelocityFilter(2 * n_segments, meas_std=meas_std,
                                             accel_std=accel_std)
        self._uv = np.zeros(2 * n_segments)
        self._duv = np.zeros(2 * n_segments)
        self._phi_hold = np.zeros(n_segments)
        self.tip_filter = ConstantVelocityFilter(3, meas_std=tip_meas_std,
                                                 accel_std=tip_accel_std)
        self.R_wb, self.p_wb = np.eye(3), np.zeros(3)
        self._tip_d, self._tip_b = np.zeros(3), np.zeros(3)
        self.tip_samples = 0
        self.samples = 0
        self.last_source_ns: int | None = None

    def set_base_pose(self, R_wb: np.ndarray, p_wb: np.ndarray) -> None:
        """The arm's base in the mocap (world) frame: x_w = R_wb x_b + p_wb."""
        self.R_wb[:] = R_wb
        self.p_wb[:] = p_wb

    def add_sample(self, quats_wxyz: np.ndarray, t_source_ns: int,
                   positions: np.ndarray | None = None) -> None:
        """A complete mocap frame: (n+1, 4) orientations of base and segment tips, and their
        (n+1, 3) world positions (the last body is the tip the task-space laws close on)."""
        uv = self._poses.update(quats_wxyz)
        self.filter.update(uv, t_source_ns)
        self.samples += 1
        self.last_source_ns = t_source_ns
        if positions is not None:
            np.subtract(positions[-1], self.p_wb, out=self._tip_d)
            np.matmul(self._tip_d, self.R_wb, out=self._tip_b)  # R_wb^T (x_w - p_wb)
            self.tip_filter.update(self._tip_b, t_source_ns)
            self.tip_samples += 1

    def reset(self) -> None:
        self.filter.t_ns = None
        self.tip_filter.t_ns = None
        self.samples = 0
        self.tip_samples = 0
        self.last_source_ns = None

    def tip_into(self, t_ns: int, tip_out: np.ndarray) -> bool:
        """Measured tip (x, x') in the base frame predicted to t_ns into tip_out (6); False
        until a frame with positions arrived."""
        if self.tip_samples == 0:
            return False
        self.tip_filter.predict_into(t_ns, tip_out[0:3], tip_out[3:6])
        return True

    def estimate_bending_into(self, t_ns: int, uv_out: np.ndarray, duv_out: np.ndarray) -> bool:
        """Bending vectors (u_i, v_i) and their rates predicted to t_ns; False until a sample.

        The filter's own coordinates: exact and smooth through the straight pose (no phi to
        hold, no rate regularization). This is what `Controller(coords="uv")` takes.
        """
        if self.samples == 0:
            return False
        self.filter.predict_into(t_ns, uv_out, duv_out)
        return True

    def estimate_into(self, t_ns: int, q_out: np.ndarray, dq_out: np.ndarray) -> bool:
        """(phi, theta, ...) and rates predicted to t_ns; False until a sample arrived."""
        if self.samples == 0:
            return False
        self.filter.predict_into(t_ns, self._uv, self._duv)
        uv, duv, hold = self._uv, self._duv, self._phi_hold
        for i in range(self.n):
            u, v = uv[2 * i], uv[2 * i + 1]
            du, dv = duv[2 * i], duv[2 * i + 1]
            theta = math.hypot(u, v)
            if theta >= THETA_MIN:
                hold[i] = math.atan2(v, u)
                dtheta = (u * du + v * dv) / theta
            else:
                dtheta = math.hypot(du, dv)
            q_out[2 * i] = hold[i]
            q_out[2 * i + 1] = theta
            dq_out[2 * i] = (u * dv - v * du) / (theta * theta + THETA_SOFT * THETA_SOFT)
            dq_out[2 * i + 1] = dtheta
        return True
