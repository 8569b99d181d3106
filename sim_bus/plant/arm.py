"""The simulated arm: true dynamics integrated through the straight pose.

The plant integrates in the singularity-free bending-vector coordinates q_i = (u_i, v_i) =
theta_i (cos phi_i, sin phi_i): the mass matrix is positive definite there even at theta = 0,
where the paper's (phi, theta) mass matrix is singular (phi is undefined). Same Lagrangian as the
model (`softarmd.model.dynamics`), different coordinates and different ("true") parameters.
The payload mass is an input of the compiled step, so it can change mid-run without a rebuild.
One compiled call advances the state by one RK4 step of 1 ms.

Unlike the controller's model (the paper's), the plant gives each segment rotational inertia
about its centroid (a cylinder of the segment's mass, length and radius). Without it the lumped
point masses leave a relative mode of segment 2 with almost no inertia (eigenvalue about
-5100 1/s at the straight pose), which no real arm has and which no 500 Hz loop could damp.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from softarmd.model import pcc
from softarmd.model.codegen import CompiledLibrary, FastCall
from softarmd.model.dynamics import ArmExpressions
from softarmd.model.native import InPlaceCall
from softarmd.model.params import ArmParams


def _angular_jacobian(R: ca.SX, q: ca.SX) -> ca.SX:
    """J_w with omega (world) = J_w q': column k is vee(dR/dq_k R^T)."""
    dR = ca.jacobian(ca.vec(R), q)
    cols = []
    for k in range(q.shape[0]):
        W = ca.reshape(dR[:, k], 3, 3) @ R.T
        cols.append(ca.vertcat(W[2, 1], W[0, 2], W[1, 0]))
    return ca.horzcat(*cols)


def _build(params: ArmParams, mass_at: str, inertia: list[tuple[float, float]]
           ) -> list[ca.Function]:
    bare = ArmParams(list(params.segments), 0.0, params.gravity)
    ex = ArmExpressions.build(bare, "uv", mass_at)
    mp = ca.SX.sym("m_payload")
    p = ca.SX.sym("p", params.n_chambers)
    h = ca.SX.sym("h")
    q, dq = ex.q, ex.dq
    dyn = ex.dynamics()
    J = ex.tip_jacobian()
    g0 = ca.DM(params.gravity)
    M = dyn["M"] + mp * (J.T @ J)
    # Rotational inertia of each segment about its centroid, with the body frame at mid-arc
    # (half the bending). The paper and the controller neglect it; a real segment has it.
    for i, (i_t, i_a) in enumerate(inertia):
        u, v, w = ex.bending[i]
        R_mid = ex.rotations[i] @ pcc.rotation(u / 2, v / 2, w / 4)
        z = R_mid[:, 2]
        I_w = i_t * ca.SX.eye(3) + (i_a - i_t) * (z @ z.T)
        Jw = _angular_jacobian(R_mid, q)
        M += Jw.T @ I_w @ Jw
    # Coriolis and centrifugal forces from the Lagrangian of the whole M(q):
    # h = M' q' - d/dq (1/2 q'^T M q').
    h_cor = ca.jtimes(M @ dq, q, dq) - ca.gradient(0.5 * ca.dot(dq, M @ dq), q)
    rhs = dyn["A"] @ p - h_cor - dyn["D"] @ dq - dyn["g"] + mp * (J.T @ g0) - dyn["k"]
    ddq = ca.solve(M, rhs)
    f = ca.Function("f", [ex.q, ex.dq, p, mp], [ddq])
    q, dq = ex.q, ex.dq
    k1q, k1v = dq, f(q, dq, p, mp)
    k2q, k2v = dq + h / 2 * k1v, f(q + h / 2 * k1q, dq + h / 2 * k1v, p, mp)
    k3q, k3v = dq + h / 2 * k2v, f(q + h / 2 * k2q, dq + h / 2 * k2v, p, mp)
    k4q, k4v = dq + h * k3v, f(q + h * k3q, dq + h * k3v, p, mp)
    q_next = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
    dq_next = dq + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    frames = ca.densify(ex.frames())
    return [ca.Function("rk4", [q, dq, p, mp, h], [q_next, dq_next],
                        ["q", "dq", "p", "m_payload", "h"], ["q_next", "dq_next"]),
            ca.Function("frames", [q], [frames], ["q"], ["frames"])]


# Segment radii [m] of the paper's arm (outer radius of the silicone body), for the inertia.
SEGMENT_RADII_M = (0.016, 0.0125)


def rotational_inertia(params: ArmParams) -> list[tuple[float, float]]:
    """(transverse, axial) inertia [kg m^2] of each segment as a solid cylinder."""
    out = []
    for i, s in enumerate(params.segments):
        r = SEGMENT_RADII_M[min(i, len(SEGMENT_RADII_M) - 1)]
        out.append((s.mass * (r * r / 4 + s.length**2 / 12), s.mass * r * r / 2))
    return out


class ArmPlant:
    """True arm state in (u, v) coordinates; step() applies chamber pressures [bar]."""

    def __init__(self, params: ArmParams, *, mass_at: str = "centroid", dt: float = 1e-3,
                 inertia: list[tuple[float, float]] | None = None) -> None:
        self.params = params
        inertia = rotational_inertia(params) if inertia is None else inertia
        self.n, self.nq = params.n, 2 * params.n
        self.dt = dt
        bare = ArmParams(list(params.segments), 0.0, params.gravity)
        desc = f"plant|{bare.key()}|{mass_at}|{inertia!r}"
        self.library = CompiledLibrary(f"plant{self.n}{mass_at[0]}", desc,
                                       lambda: _build(params, mass_at, inertia))
        self.q = np.zeros(self.nq)
        self.dq = np.zeros(self.nq)
        # The next state in one buffer, so one finiteness test covers q and dq.
        self._next = np.zeros(2 * self.nq)
        self._q_next, self._dq_next = self._next[:self.nq], self._next[self.nq:]
        self.p = np.zeros(params.n_chambers)
        self._mp = np.array([params.payload_mass])
        self._h = np.array([dt])
        # One foreign call per step: the RK4 step, its finiteness test and the commit.
        self._step = InPlaceCall(self.library, "rk4",
                                 [self.q, self.dq, self.p, self._mp, self._h],
                                 [self._q_next, self._dq_next],
                                 commit=[(self._q_next, self.q), (self._dq_next, self.dq)],
                                 finite=self._next)
        self._frames = np.zeros((4, 4 * (self.n + 1)), order="F")
        self._frames_call = FastCall(self.library["frames"], [self.q], [self._frames])
        self.t = 0.0

    @property
    def payload_kg(self) -> float:
        return float(self._mp[0])

    def set_payload(self, kg: float) -> None:
        if not (math.isfinite(kg) and 0 <= kg <= 1.0):
            raise ValueError(f"payload: must be in [0, 1] kg, got {kg!r}")
        self._mp[0] = kg

    def set_pcc(self, q_pcc: np.ndarray, dq_pcc: np.ndarray | None = None) -> None:
        """Set the state from the paper's (phi, theta) coordinates."""
        self.q[:], self.dq[:] = uv_from_pcc(q_pcc, dq_pcc)

    def pcc(self) -> tuple[np.ndarray, np.ndarray]:
        """The state in (phi, theta) coordinates (phi = 0 at the straight pose)."""
        return pcc_from_uv(self.q, self.dq)

    def step(self, pressures_bar: np.ndarray, duration_s: float) -> None:
        """Hold the chamber pressures for `duration_s` (a whole number of dt)."""
        np.copyto(self.p, pressures_bar)
        for _ in range(max(1, round(duration_s / self.dt))):
            if self._step() != 1:  # the state stays the last finite one
                raise FloatingPointError("plant state became non-finite")
        self.t += duration_s

    def frames_base(self) -> np.ndarray:
        """(n+1, 4, 4) true transforms of base and segment tips in the base frame."""
        self._frames_call()
        return self._frames.reshape(4, self.n + 1, 4).transpose(1, 0, 2).copy()

    def tip_base(self) -> np.ndarray:
        self._frames_call()
        return self._frames[:3, 4 * self.n + 3].copy()


def uv_from_pcc(q_pcc: np.ndarray, dq_pcc: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Bending vectors (u_i, v_i) = theta_i (cos phi_i, sin phi_i) and their rates from the
    paper's (phi, theta) coordinates and rates (zero rates when `dq_pcc` is None)."""
    q_pcc = np.asarray(q_pcc, float)
    dq_pcc = np.zeros(q_pcc.size) if dq_pcc is None else np.asarray(dq_pcc, float)
    phi, th, dphi, dth = q_pcc[0::2], q_pcc[1::2], dq_pcc[0::2], dq_pcc[1::2]
    c, s = np.cos(phi), np.sin(phi)
    q, dq = np.empty(q_pcc.size), np.empty(q_pcc.size)
    q[0::2], q[1::2] = th * c, th * s
    dq[0::2], dq[1::2] = dth * c - th * s * dphi, dth * s + th * c * dphi
    return q, dq


def pcc_from_uv(q_uv: np.ndarray, dq_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(phi, theta) and their rates from bending vectors; phi = 0 at the straight pose, phi'
    = 0 within 1e-9 rad of it (undefined there)."""
    q, dq = np.zeros(len(q_uv)), np.zeros(len(q_uv))
    for i in range(len(q_uv) // 2):
        u, v = q_uv[2 * i], q_uv[2 * i + 1]
        du, dv = dq_uv[2 * i], dq_uv[2 * i + 1]
        th = math.hypot(u, v)
        q[2 * i], q[2 * i + 1] = (math.atan2(v, u) if th > 0 else 0.0), th
        if th > 1e-9:
            dq[2 * i], dq[2 * i + 1] = (u * dv - v * du) / th**2, (u * du + v * dv) / th
    return q, dq
