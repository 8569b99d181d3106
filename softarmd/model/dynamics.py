"""Symbolic Lagrangian dynamics of an n-segment PCC arm with lumped masses (paper eq. 1-4).

    M(q) q'' + C(q, q') q' + D(q) q' + g(q) + k(q) = A(q) p          (eq. 3)
    Y(q, q', q'_r, q''_r) a = M q''_r + C q'_r + D q' + g + k          (eq. 4, 8)

Each segment's mass sits at its arc centroid (`mass_at="centroid"`, the paper) or at its tip
(`mass_at="tip"`, Falkenhahn's model); an optional payload point sits at the last tip.

Coriolis: C = sum_b m_b J_b^T J_b', J_b = d r_b / d q. Then M' - 2C = sum_b m_b (J_b'^T J_b -
J_b^T J_b') is skew, as the Slotine-Li argument needs, and C q' equals the Christoffel-symbol
product. It costs one forward-mode derivative per mass point instead of O(n^3) second
derivatives of M, which keeps the generated code small at n = 8.

Structure used for the regressor: every mass point is r_b = sum_j L_j v_bj(q), where the unit-
length direction vectors v_bj do not depend on any parameter (tip offsets of the segments below,
then the own segment's centroid or tip offset). Hence M, C, g are linear in m_b L_j L_k and
m_b L_j, and each regressor column is a product of the small Jacobians V_bj = d v_bj / d q.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from softarmd.model import pcc
from softarmd.model.params import ArmParams, CoefficientLayout, chamber_angles

MASS_AT = ("centroid", "tip")


@dataclass
class ArmExpressions:
    """All symbolic pieces for one arm; built once, then turned into compiled functions."""

    params: ArmParams
    coords: str
    mass_at: str
    q: ca.SX
    dq: ca.SX
    rotations: list[ca.SX]  # R_{0,i} for i = 0..n (base of segment i+1; last is the tip)
    origins: list[ca.SX]  # p_{0,i}
    tip_dirs: list[ca.SX]  # v = R_{0,i-1} * tip_offset_i  (unit length per L)
    mass_dirs: list[ca.SX]  # own-segment direction of each segment's mass point
    bending: list[tuple[ca.SX, ca.SX, ca.SX]]  # (u, v, w) per segment

    @classmethod
    def build(cls, params: ArmParams, coords: str = "pcc",
              mass_at: str = "centroid") -> ArmExpressions:
        if mass_at not in MASS_AT:
            raise ValueError(f"mass_at: must be one of {MASS_AT}, got {mass_at!r}")
        if coords not in pcc.COORDINATES:
            raise ValueError(f"coords: must be one of {tuple(pcc.COORDINATES)}, got {coords!r}")
        n = params.n
        q = ca.SX.sym("q", 2 * n)
        dq = ca.SX.sym("dq", 2 * n)
        to_bend = pcc.COORDINATES[coords]
        rot = [ca.SX.eye(3)]
        org = [ca.SX.zeros(3)]
        tip_dirs, mass_dirs, bending = [], [], []
        for i, seg in enumerate(params.segments):
            u, v, w = to_bend(q[2 * i], q[2 * i + 1])
            bending.append((u, v, w))
            t_dir = rot[-1] @ pcc.tip_offset(u, v, w)
            c_dir = rot[-1] @ pcc.centroid_offset(u, v, w) if mass_at == "centroid" else t_dir
            tip_dirs.append(t_dir)
            mass_dirs.append(c_dir)
            org.append(org[-1] + seg.length * t_dir)
            rot.append(rot[-1] @ pcc.rotation(u, v, w))
        return cls(params, coords, mass_at, q, dq, rot, org, tip_dirs, mass_dirs, bending)

    # -- kinematics ---------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.params.n

    def tip(self) -> ca.SX:
        return self.origins[-1]

    def tip_jacobian(self) -> ca.SX:
        return ca.jacobian(self.tip(), self.q)

    def frames(self) -> ca.SX:
        """(4, 4 (n+1)) horizontally stacked homogeneous transforms {S0}..{Sn}."""
        blocks = []
        for R, p in zip(self.rotations, self.origins, strict=True):
            top = ca.horzcat(R, p)
            blocks.append(ca.vertcat(top, ca.horzcat(0, 0, 0, 1)))
        return ca.horzcat(*blocks)

    def body_dirs(self, body: int) -> list[tuple[int, ca.SX]]:
        """(j, v_bj): mass point `body` (n = payload) at sum_j L_j v_bj."""
        if body == self.n:
            return list(enumerate(self.tip_dirs))
        return [(j, self.tip_dirs[j]) for j in range(body)] + [(body, self.mass_dirs[body])]

    def body_masses(self) -> list[float]:
        return [s.mass for s in self.params.segments] + [self.params.payload_mass]

    def body_position(self, body: int) -> ca.SX:
        L = [s.length for s in self.params.segments]
        return sum((L[j] * v for j, v in self.body_dirs(body)), ca.SX.zeros(3))

    # -- dynamics with the numeric parameters -------------------------------------------------
    def _jdot(self, J: ca.SX) -> ca.SX:
        rows, cols = J.shape
        return ca.reshape(ca.jtimes(ca.vec(J), self.q, self.dq), rows, cols)

    def dynamics(self) -> dict[str, ca.SX]:
        """M, C, D (2n x 2n), g, k (2n), A (2n x chambers) with the nominal parameters."""
        n2 = 2 * self.n
        g0 = ca.DM(self.params.gravity)
        M = ca.SX.zeros(n2, n2)
        C = ca.SX.zeros(n2, n2)
        g = ca.SX.zeros(n2)
        for body, m in enumerate(self.body_masses()):
            if m == 0.0:
                continue
            J = ca.jacobian(self.body_position(body), self.q)
            M += m * (J.T @ J)
            C += m * (J.T @ self._jdot(J))
            g -= m * (J.T @ g0)
        return {"M": M, "C": C, "D": self.damping(), "g": g, "k": self.elastic(),
                "A": self.actuation()}

    def elastic(self, stiffness: list[ca.SX] | None = None) -> ca.SX:
        ks = stiffness or [s.stiffness for s in self.params.segments]
        U = sum((k * w for k, (_, _, w) in zip(ks, self.bending, strict=True)), 0) * 0.5
        return ca.gradient(U, self.q)

    def damping(self) -> ca.SX:
        # Rayleigh 1/2 k_d (theta'^2 + theta^2 phi'^2) = 1/2 k_d |d(u, v)/dt|^2.
        D = ca.SX.zeros(2 * self.n, 2 * self.n)
        for seg, (u, v, _) in zip(self.params.segments, self.bending, strict=True):
            Jb = ca.jacobian(ca.vertcat(u, v), self.q)
            D += seg.damping * (Jb.T @ Jb)
        return D

    def actuation(self) -> ca.SX:
        # Chamber work -G p_j (u cos psi_j + v sin psi_j): A_theta,j = -G cos(phi - psi_j),
        # A_phi,j = G theta sin(phi - psi_j); constant in (u, v) coordinates.
        cols = []
        for seg, (u, v, _) in zip(self.params.segments, self.bending, strict=True):
            du, dv = ca.gradient(u, self.q), ca.gradient(v, self.q)
            for psi in chamber_angles(seg.chambers):
                c, s = float(np.cos(psi)), float(np.sin(psi))
                cols.append(-seg.actuator_gain * (c * du + s * dv))
        return ca.horzcat(*cols)

    # -- regressor ------------------------------------------------------------------------------
    def regressor(self, dq_r: ca.SX, ddq_r: ca.SX, layout: CoefficientLayout) -> ca.SX:
        """Y with Y a = M q''_r + C q'_r + D q' + g + k, columns in `layout` order."""
        g0 = ca.DM(self.params.gravity)
        cache: dict[int, tuple[ca.SX, ca.SX]] = {}

        def jac_and_w(vec: ca.SX) -> tuple[ca.SX, ca.SX]:
            key = id(vec)
            if key not in cache:
                V = ca.jacobian(vec, self.q)
                # V q''_r + V' q'_r, with V' q'_r = d(V q'_r)/dq . q'
                w = V @ ddq_r + ca.jtimes(V @ dq_r, self.q, self.dq)
                cache[key] = (V, w)
            return cache[key]

        def dirs(body: int) -> dict[int, ca.SX]:
            return dict(self.body_dirs(body))

        n = self.n
        inertial = {}
        for body, j, k in layout.inertial:
            d = dirs(body)
            Vj, wj = jac_and_w(d[j])
            if j == k:
                inertial[(body, j, k)] = Vj.T @ wj
            else:
                Vk, wk = jac_and_w(d[k])
                inertial[(body, j, k)] = Vj.T @ wk + Vk.T @ wj
        grav = {}
        for body, j in layout.gravitational:
            Vj, _ = jac_and_w(dirs(body)[j])
            grav[(body, j)] = -(Vj.T @ g0)
        ks_cols, kd_cols = [], []
        for u, v, w in self.bending:
            ks_cols.append(ca.gradient(0.5 * w, self.q))
            Jb = ca.jacobian(ca.vertcat(u, v), self.q)
            kd_cols.append(Jb.T @ (Jb @ self.dq))
        cols = [inertial[t] for t in layout.inertial if t[0] < n]
        cols += [grav[t] for t in layout.gravitational if t[0] < n]
        cols += ks_cols + kd_cols
        cols += [inertial[t] for t in layout.inertial if t[0] == n]
        cols += [grav[t] for t in layout.gravitational if t[0] == n]
        return ca.horzcat(*cols)
