"""Piecewise-constant-curvature kinematics, exact at the straight pose.

Segment transform (the project's one convention):
    T(phi, theta) = [Rz(phi) Ry(theta) Rz(-phi), p],
    p = (L / theta) (cos phi (1 - cos theta), sin phi (1 - cos theta), sin theta).

Everything is written in the bending vector (u, v) = theta (cos phi, sin phi) and w = theta^2,
through the even functions sinc(w) = sin(theta)/theta, cz(w) = (1 - cos theta)/theta^2 and
ex(w) = (theta - sin theta)/theta^3. Those are analytic in w, so the same expressions serve the
paper's (phi, theta) coordinates (u = theta cos phi, w = theta^2) and the singularity-free
(u, v) coordinates used by the simulated plant. Near w = 0 they switch to Taylor series; the
exact branch is evaluated at a safe substitute argument there, so that neither it nor its
derivatives (which CasADi evaluates on both branches) can produce 0/0. No clamping of theta.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca

Sym = ca.SX

# Below this w = theta^2 the series are used. Truncation after w^4 leaves a relative error
# below (1e-3)^5 / 10! ~ 3e-22 there; above it the exact forms lose at most ~1e-10 to
# cancellation (and their second derivatives stay accurate to ~1e-7).
SERIES_W = 1e-3


def _even(series: Callable[[Sym], Sym], exact: Callable[[Sym], Sym]) -> Callable[[Sym], Sym]:
    def f(w: Sym) -> Sym:
        small = w < SERIES_W
        w_safe = ca.if_else(small, 1.0, w)  # exact branch never sees w -> 0
        return ca.if_else(small, series(w), exact(w_safe))

    return f


def _poly(coeffs: tuple[float, ...]) -> Callable[[Sym], Sym]:
    def p(w: Sym) -> Sym:
        acc = coeffs[-1]
        for c in reversed(coeffs[:-1]):
            acc = c + w * acc
        return acc

    return p


_F = [1.0, 1.0, 2.0, 6.0, 24.0, 120.0, 720.0, 5040.0, 40320.0, 362880.0, 3628800.0, 39916800.0]

# sin(t)/t = sum (-w)^k / (2k+1)!
sinc = _even(_poly(tuple((-1) ** k / _F[2 * k + 1] for k in range(5))),
             lambda w: ca.sin(ca.sqrt(w)) / ca.sqrt(w))
# (1 - cos t)/t^2 = sum (-w)^k / (2k+2)!
cz = _even(_poly(tuple((-1) ** k / _F[2 * k + 2] for k in range(5))),
           lambda w: (1.0 - ca.cos(ca.sqrt(w))) / w)
# (t - sin t)/t^3 = sum (-w)^k / (2k+3)!
ex = _even(_poly(tuple((-1) ** k / _F[2 * k + 3] for k in range(5))),
           lambda w: (ca.sqrt(w) - ca.sin(ca.sqrt(w))) / (w * ca.sqrt(w)))


def rotation(u: Sym, v: Sym, w: Sym) -> Sym:
    """Rz(phi) Ry(theta) Rz(-phi) in bending-vector form."""
    c, s = cz(w), sinc(w)
    return ca.vertcat(
        ca.horzcat(1 - u * u * c, -u * v * c, u * s),
        ca.horzcat(-u * v * c, 1 - v * v * c, v * s),
        ca.horzcat(-u * s, -v * s, 1 - w * c),
    )


def tip_offset(u: Sym, v: Sym, w: Sym) -> Sym:
    """Segment tip position in the segment base frame, divided by L."""
    c = cz(w)
    return ca.vertcat(u * c, v * c, sinc(w))


def centroid_offset(u: Sym, v: Sym, w: Sym) -> Sym:
    """Arc centroid in the segment *base* frame, divided by L.

    Paper eq. 2 gives this point; eq. 1 as printed then multiplies it by T_i as well, which would
    place the centroid beyond the tip. The physically right point is T_{0,i-1} applied to eq. 2,
    i.e. the centroid (L (theta - sin theta)/theta^2, 0, L (1 - cos theta)/theta^2) of the arc,
    rotated by phi, expressed in the frame at the segment's base. That is what we use.
    """
    e = ex(w)
    return ca.vertcat(u * e, v * e, cz(w))


def bend_pcc(phi: Sym, theta: Sym) -> tuple[Sym, Sym, Sym]:
    """(u, v, w) from the paper's (phi, theta)."""
    return theta * ca.cos(phi), theta * ca.sin(phi), theta * theta


def bend_uv(u: Sym, v: Sym) -> tuple[Sym, Sym, Sym]:
    """(u, v, w) from the singularity-free bending vector."""
    return u, v, u * u + v * v


COORDINATES: dict[str, Callable[[Sym, Sym], tuple[Sym, Sym, Sym]]] = {
    "pcc": bend_pcc,  # q_i = (phi_i, theta_i), the paper's
    "uv": bend_uv,  # q_i = (theta_i cos phi_i, theta_i sin phi_i), smooth through theta = 0
}
