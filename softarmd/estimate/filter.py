"""Rates from irregular, delayed mocap samples: a constant-velocity Kalman filter per coordinate.

Why this filter: mocap samples arrive at ~120 Hz with jitter, latency and occasional dropouts,
while the loop runs at 500 Hz. A constant-velocity Kalman filter uses each sample's own source
timestamp (so jitter and gaps are handled exactly), gives q' without differentiating noise, and
predicts to the control instant, compensating the mocap latency. Its steady state is an
alpha-beta filter whose bandwidth follows from the noise figures below, so it is cheap: a
handful of scalar operations per coordinate and sample, compiled with the pose conversion into
the estimator's one call.

Tuning (the estimator's defaults): meas_std = 2e-3 rad is the noise of a relative rotation of two
bodies with 1.5 mrad each. accel_std = 30 rad/s^2 trades rate noise against lag: 0.14 rad/s of
rate noise and -9 deg at 3 Hz (15: 0.09 rad/s, -14 deg; 60: 0.24 rad/s, -6 deg).
In closed loop (Table II cases, docs/control.md) the AC's mean error is nearly flat over 15-60,
but the lag sets how much velocity feedback K_D the loop takes: with 60 a K_D of 0.021 is still
stable, with 30 it oscillates.
"""

from __future__ import annotations

import casadi as ca

# What a sample does to the filter (the `mode` input).
KEEP, FUSE, RESTART = 0.0, 1.0, 2.0
# A gap longer than this makes the velocity estimate stale: the filter restarts at the sample.
MAX_GAP_S = 0.5
STATE_ROWS = 5  # x, x', P00, P01, P11 per coordinate


def cv_step(state: ca.SX, z: ca.SX, dt: ca.SX, mode: ca.SX, r: ca.SX, qa: ca.SX) -> ca.SX:
    """The filter state (STATE_ROWS * m: x, x', P00, P01, P11 blocks) after sample z taken dt
    after the last fused one, per `mode` (KEEP, FUSE, RESTART); r = meas_std^2, qa = accel_std^2."""
    x, v, p00, p01, p11 = ca.vertsplit(state, state.numel() // STATE_ROWS)
    # predict
    xp = x + v * dt
    q00 = p00 + dt * (2 * p01 + dt * p11) + qa * dt**4 / 4
    q01 = p01 + dt * p11 + qa * dt**3 / 2
    q11 = p11 + qa * dt**2
    # correct
    s = q00 + r
    k0, k1 = q00 / s, q01 / s
    innov = z - xp
    fused = ca.vertcat(xp + k0 * innov, v + k1 * innov, (1 - k0) * q00, (1 - k0) * q01,
                       q11 - k1 * q01)
    zero = ca.SX.zeros(z.numel())
    restart = ca.vertcat(z, zero, zero + r, zero, zero + 1.0)
    return ca.if_else(mode == RESTART, restart, ca.if_else(mode == FUSE, fused, state))


def cv_predict(state: ca.SX, dt: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(x, x') extrapolated dt past the last fused sample, without changing the filter."""
    m = state.numel() // STATE_ROWS
    x, v = state[:m], state[m:2 * m]
    return x + v * dt, v
