"""Rates from irregular, delayed mocap samples: a constant-velocity Kalman filter per coordinate.

Why this filter: mocap samples arrive at ~120 Hz with jitter, latency and occasional dropouts,
while the loop runs at 500 Hz. A constant-velocity Kalman filter uses each sample's own source
timestamp (so jitter and gaps are handled exactly), gives q' without differentiating noise, and
predicts to the control instant, compensating the mocap latency. Its steady state is an
alpha-beta filter whose bandwidth follows from the noise figures below, so it is cheap: a
handful of scalar operations per coordinate and sample.

Tuning (the estimator's defaults): meas_std = 2e-3 rad is the noise of a relative rotation of two
bodies with 1.5 mrad each. accel_std = 30 rad/s^2 trades rate noise against lag: 0.14 rad/s of
rate noise and -9 deg at 3 Hz (15: 0.09 rad/s, -14 deg; 60: 0.24 rad/s, -6 deg).
In closed loop (Table II cases, docs/control.md) the AC's mean error is nearly flat over 15-60,
but the lag sets how much velocity feedback K_D the loop takes: with 60 a K_D of 0.021 is still
stable, with 30 it oscillates.
"""

from __future__ import annotations

import numpy as np


class ConstantVelocityFilter:
    """Independent CV Kalman filters on m coordinates; state (x, x'), covariance 2x2 each."""

    def __init__(self, m: int, *, meas_std: float = 2e-3, accel_std: float = 30.0) -> None:
        self.m = m
        self.r = meas_std**2
        self.qa = accel_std**2
        self.x = np.zeros(m)
        self.v = np.zeros(m)
        self.P = np.zeros((m, 3))  # P00, P01, P11
        self.t_ns: int | None = None

    def reset(self, x0: np.ndarray, t_ns: int) -> None:
        self.x[:] = x0
        self.v[:] = 0.0
        self.P[:, 0] = self.r
        self.P[:, 1] = 0.0
        self.P[:, 2] = 1.0
        self.t_ns = t_ns

    def update(self, z: np.ndarray, t_ns: int) -> None:
        """Fuse a measurement taken at source time t_ns (older samples are ignored)."""
        if self.t_ns is None:
            self.reset(z, t_ns)
            return
        dt = (t_ns - self.t_ns) * 1e-9
        if dt <= 0:
            return
        if dt > 0.5:  # a long gap: the velocity estimate is stale, start over
            self.reset(z, t_ns)
            return
        x, v, P = self.x, self.v, self.P
        # predict
        x += v * dt
        p00 = P[:, 0] + dt * (2 * P[:, 1] + dt * P[:, 2]) + self.qa * dt**4 / 4
        p01 = P[:, 1] + dt * P[:, 2] + self.qa * dt**3 / 2
        p11 = P[:, 2] + self.qa * dt**2
        # correct
        s = p00 + self.r
        k0, k1 = p00 / s, p01 / s
        innov = z - x
        x += k0 * innov
        v += k1 * innov
        P[:, 0] = (1 - k0) * p00
        P[:, 1] = (1 - k0) * p01
        P[:, 2] = p11 - k1 * p01
        self.t_ns = t_ns

    def predict_into(self, t_ns: int, x_out: np.ndarray, v_out: np.ndarray) -> None:
        """State extrapolated to t_ns (the control instant), without changing the filter."""
        dt = 0.0 if self.t_ns is None else max(0.0, (t_ns - self.t_ns) * 1e-9)
        np.multiply(self.v, dt, out=x_out)
        x_out += self.x
        v_out[:] = self.v
