"""Chamber-pressure allocation and the saturation that bounds every commanded pressure.

Per segment the generalized force tau_i = A_i(q) p_i (2 equations, 3 chambers) is inverted with
a damped pseudo-inverse (A_i loses rank at theta = 0, where the phi row vanishes), then shifted
along the null-space direction (1, 1, 1) just enough that every chamber is >= 0, then clipped to
[0, p_max]. The pseudo-inverse solution sums to zero, so the shift is exactly -min(p0): the least
total pressure that realizes tau_i.
"""

from __future__ import annotations

import casadi as ca

from softarmd.model.params import PRESSURE_LIMIT_BAR


def damped_pinv(A: ca.SX, lam: ca.SX) -> ca.SX:
    """A^T (A A^T + lam^2 I)^-1 for a wide A (rows <= 3, solved in closed form)."""
    rows = A.shape[0]
    G = A @ A.T + lam * lam * ca.SX.eye(rows)
    return A.T @ ca.inv(G)


def is_finite(x: ca.SX) -> ca.SX:
    """1 where x is finite: NaN and +-inf fail the comparison (no isfinite op in CasADi)."""
    return ca.fabs(x) < 1e300


def clip_pressure(p: ca.SX, p_max: ca.SX) -> ca.SX:
    """Clip to [0, p_max] with NaN -> 0; if_else drops the unselected NaN branch exactly."""
    return ca.if_else(is_finite(p), ca.fmin(ca.fmax(p, 0), p_max), 0)


def allocate(tau: ca.SX, A: ca.SX, chambers: list[int], lam: ca.SX, p_max: ca.SX,
             p_offset: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Pressures [bar] realizing tau, and a 0/1 flag set when any chamber hit p_max.

    The flag drives the adaptation's anti-windup. `p_max` is capped at the project's 1.2 bar.
    """
    p_max = ca.fmin(p_max, PRESSURE_LIMIT_BAR)
    out, col, saturated = [], 0, 0
    for i, c in enumerate(chambers):
        Ai = A[2 * i:2 * i + 2, col:col + c]
        p0 = damped_pinv(Ai, lam) @ tau[2 * i:2 * i + 2]
        pmin = p0[0]
        for j in range(1, c):
            pmin = ca.fmin(pmin, p0[j])
        p = p0 - pmin + p_offset
        saturated = ca.fmax(saturated, ca.mmax(p) > p_max)
        out.append(clip_pressure(p, p_max))
        col += c
    return ca.vertcat(*out), saturated

