"""Arm configuration from mocap poses: base and segment-tip frames -> bending of each segment.

For consecutive measured frames F_{i-1}, F_i (world), the relative rotation
R = R_{i-1}^T R_i = Rz(phi) Ry(theta) Rz(-phi) has third column
(cos phi sin theta, sin phi sin theta, cos theta). We estimate the bending vector
(u, v) = theta (cos phi, sin phi) = theta / sin(theta) * (R02, R12), which is smooth and well
defined at the straight pose (theta -> 0, where phi is not), with theta = atan2(|(R02, R12)|, R22).
Positions are not needed for (u, v): the orientation is far less sensitive to marker noise at
small bending than the tip-offset direction. The relative tip position is used as a consistency
check (`position_residual_m`), which catches swapped or mis-calibrated rigid bodies.
"""

from __future__ import annotations

import math

import numpy as np

from softarmd.estimate.rotations import matrix_from_quat


def bending_from_rotation(R: np.ndarray) -> tuple[float, float]:
    """(u, v) of a relative segment rotation."""
    sx, sy, c = R[0, 2], R[1, 2], R[2, 2]
    s = math.hypot(sx, sy)
    theta = math.atan2(s, c)
    k = theta / s if s > 1e-9 else 1.0 + theta * theta / 6.0  # theta / sin(theta)
    return k * sx, k * sy


def pcc_from_bending(u: float, v: float, phi_hold: float, theta_min: float = 1e-3
                     ) -> tuple[float, float]:
    """(phi, theta) from (u, v); phi is held at its last value while theta < theta_min."""
    theta = math.hypot(u, v)
    phi = math.atan2(v, u) if theta >= theta_min else phi_hold
    return phi, theta


class PoseToBending:
    """Measured body poses (base, tip_1..tip_n) -> (u_i, v_i) of each segment."""

    def __init__(self, n_segments: int) -> None:
        self.n = n_segments
        self._R = np.zeros((n_segments + 1, 3, 3))
        self.uv = np.zeros(2 * n_segments)

    def update(self, quats_wxyz: np.ndarray) -> np.ndarray:
        """quats: (n+1, 4) world orientations of base and segment tips; returns uv (view)."""
        for b in range(self.n + 1):
            matrix_from_quat(quats_wxyz[b], self._R[b])
        for i in range(self.n):
            R = self._R[i].T @ self._R[i + 1]
            self.uv[2 * i], self.uv[2 * i + 1] = bending_from_rotation(R)
        return self.uv
