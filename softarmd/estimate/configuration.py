"""Arm configuration from mocap poses: base and segment-tip frames -> bending of each segment.

For consecutive measured frames F_{i-1}, F_i (world), the relative rotation
R = R_{i-1}^T R_i = Rz(phi) Ry(theta) Rz(-phi) has third column
(cos phi sin theta, sin phi sin theta, cos theta). We estimate the bending vector
(u, v) = theta (cos phi, sin phi) = theta / sin(theta) * (R02, R12), which is smooth and well
defined at the straight pose (theta -> 0, where phi is not), with theta = atan2(|(R02, R12)|, R22).
Positions are not needed for (u, v): the orientation is far less sensitive to marker noise at
small bending than the tip-offset direction.

The expressions are CasADi SX: the estimator compiles them with its filter into one call
(softarmd/estimate/estimator.py).
"""

from __future__ import annotations

import casadi as ca

# Below this bending angle phi is not observable: it is held, and phi' is taken as 0.
THETA_MIN = 1e-3
# phi' = (u v' - v u') / theta^2 is regularized with theta^2 + THETA_SOFT^2 so that noise at
# near-straight poses does not turn into huge phi rates. The controller maps (phi, theta) back to
# bending vectors, where this costs a little tangential rate below theta ~0.05 only (Table II
# with (phi, theta) inputs equals the one with `estimate_bending_into` to 0.001 cm).
THETA_SOFT = 0.02
_S_SMALL = 1e-9  # below this |(R02, R12)|, theta / sin(theta) is its series


def rotation(q: ca.SX) -> ca.SX:
    w, x, y, z = ca.vertsplit(q / ca.norm_2(q))
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def bending(q_prev: ca.SX, q_next: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(u, v) of the segment between two measured orientations."""
    col = rotation(q_prev).T @ rotation(q_next)[:, 2]  # third column of R_prev^T R_next
    sx, sy, c = col[0], col[1], col[2]
    s = ca.sqrt(sx * sx + sy * sy)
    theta = ca.atan2(s, c)
    k = ca.if_else(s > _S_SMALL, theta / ca.fmax(s, _S_SMALL), 1 + theta * theta / 6)
    return k * sx, k * sy


def pcc(u: ca.SX, v: ca.SX, du: ca.SX, dv: ca.SX, phi_hold: ca.SX
        ) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """(phi, theta, phi', theta') from a bending vector and its rate; phi is `phi_hold`
    while theta < THETA_MIN."""
    theta = ca.sqrt(u * u + v * v)
    seen = theta >= THETA_MIN
    phi = ca.if_else(seen, ca.atan2(v, u), phi_hold)
    dtheta = ca.if_else(seen, (u * du + v * dv) / ca.fmax(theta, THETA_MIN),
                        ca.sqrt(du * du + dv * dv))
    dphi = (u * dv - v * du) / (theta * theta + THETA_SOFT * THETA_SOFT)
    return phi, theta, dphi, dtheta
