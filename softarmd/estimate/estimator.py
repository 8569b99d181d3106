"""Mocap poses -> the controller's (phi_i, theta_i) and rates, at the control instant."""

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


class ConfigurationEstimator:
    """Filtered bending vectors (u_i, v_i) of every segment, converted to (phi_i, theta_i)."""

    def __init__(self, n_segments: int, *, meas_std: float = 2e-3, accel_std: float = 30.0
                 ) -> None:
        self.n = n_segments
        self._poses = PoseToBending(n_segments)
        self.filter = ConstantVelocityFilter(2 * n_segments, meas_std=meas_std,
                                             accel_std=accel_std)
        self._uv = np.zeros(2 * n_segments)
        self._duv = np.zeros(2 * n_segments)
        self._phi_hold = np.zeros(n_segments)
        self.samples = 0
        self.last_source_ns: int | None = None

    def add_sample(self, quats_wxyz: np.ndarray, t_source_ns: int) -> None:
        """A complete mocap frame: (n+1, 4) orientations of base and segment tips."""
        uv = self._poses.update(quats_wxyz)
        self.filter.update(uv, t_source_ns)
        self.samples += 1
        self.last_source_ns = t_source_ns

    def reset(self) -> None:
        self.filter.t_ns = None
        self.samples = 0
        self.last_source_ns = None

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
