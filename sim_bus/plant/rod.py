"""RodPlant: the arm as elastic rods (MuJoCo), a drop-in for `ArmPlant` (`Plant` protocol).

Why MuJoCo: a compiled, well-kept rigid-body engine with implicit joint damping steps this
20-link, 60-dof chain in tens of microseconds, inside the real-time budget of `softarm-sim`.
The short links are heavily overdamped, so explicitly integrated dampers (a hand-written rod
integrator, or PyElastica's explicit Cosserat rods) would need steps below ~15-30 us
(damping / inertia up to 1.4e5 1/s).
The model itself is in `rod_model.py`.

State seen through the protocol: `q`, `dq` are PCC-equivalent bending vectors (u_i, v_i) fitted
to each segment's end frames: the tangent (z axis) at the segment's end relative to the frame
at its start gives theta_i (angle between them) and phi_i (direction), as an estimator that
only sees the segment tips' orientations would. Twist and uneven curvature are not in q.
A segment's end frame: position = the end of its last link; orientation = the last link's,
turned on by half the last joint's relative rotation (the half link of rod beyond the last
link's chord, the segment's local curvature extrapolated): exact on a PCC arc. Its angular
velocity is extrapolated the same way (the last link's plus half the last joint's rate).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim_bus.plant.arm import pcc_from_uv, uv_from_pcc
from sim_bus.plant.rod_model import PAYLOAD_FLOOR_KG, RodLayout, RodSettings, build
from softarmd.model.params import ArmParams


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (angles below pi)."""
    c = max(-1.0, min(1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2))
    a = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = math.sin(a)
    return w * (0.5 if a < 1e-6 else a / (2 * s))


def _expm(r: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    a = math.sqrt(float(r @ r))
    K = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    if a < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + math.sin(a) / a * K + (1 - math.cos(a)) / (a * a) * K @ K


def _quat_mat(w: float, x: float, y: float, z: float) -> tuple[tuple[float, ...], ...]:
    """Rotation matrix (rows) of a unit quaternion."""
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _pcc_rotation(u: float, v: float) -> np.ndarray:
    """Relative rotation of a PCC segment with bending vector (u, v) (`softarmd.model.pcc`)."""
    return _expm(np.array([-v, u, 0.0]))


class RodPlant:
    """The arm as n elastic rods; step() applies chamber pressures [bar]."""

    def __init__(self, params: ArmParams, *, dt: float | None = None,
                 settings: RodSettings | None = None) -> None:
        self.params = params
        s = settings or RodSettings()
        self.settings = s
        self.layout: RodLayout = build(params, s)
        self.model = mujoco.MjModel.from_xml_string(self.layout.xml)
        self.data = mujoco.MjData(self.model)
        self.n, self.nq = params.n, 2 * params.n
        self.dt = s.timestep_s if dt is None else float(dt)  # largest internal step [s]
        self._h = self.dt
        self._payload_id = self.model.body("payload").id
        N = s.links
        self._last = np.array([1 + i * N + N - 1 for i in range(self.n)])  # last link bodies
        self.p = np.zeros(params.n_chambers)
        chain = (self.model.body_parentid[1:] == np.arange(self.model.nbody - 1)).all()
        if self.model.nu != self.n * N or self.model.nv != 3 * self.n * N or not chain:
            raise RuntimeError("rod model: unexpected body, joint or actuator layout")
        self._k_extra = self.layout.bend_stiffness - self.layout.twist_stiffness
        self._q, self._dq = np.zeros(self.nq), np.zeros(self.nq)
        self._frames = np.zeros((self.n + 1, 4, 4))
        self._frames[:, :3, :3] = np.eye(3)
        self._frames[:, 3, 3] = 1.0
        d = self.data
        self._views = (d.qpos, d.qvel, d.xquat, d.xpos, d.cvel)  # fixed buffers of MjData
        self._l_list = [float(x) for x in self.layout.link_length_m]
        # qpos (quaternion) and qvel (rate) of each segment's last joint, for fancy indexing
        self._last_qpos = np.array([[4 * (i * N + N - 1) + c for c in range(4)]
                                    for i in range(self.n)])
        self._last_qvel = np.array([[3 * (i * N + N - 1) + c for c in range(3)]
                                    for i in range(self.n)])
        self._flat = self._frames.reshape(-1).tolist()  # base stays the identity
        self._q_list, self._dq_list = [0.0] * self.nq, [0.0] * self.nq
        self._fresh = False
        self.t = 0.0
        self.set_payload(params.payload_mass)
        mujoco.mj_forward(self.model, self.data)

    # ---- payload ------------------------------------------------------------------------

    @property
    def payload_kg(self) -> float:
        m = float(self.model.body_mass[self._payload_id])
        return 0.0 if m <= PAYLOAD_FLOOR_KG else m

    def set_payload(self, kg: float) -> None:
        if not (math.isfinite(kg) and 0 <= kg <= 1.0):
            raise ValueError(f"payload: must be in [0, 1] kg, got {kg!r}")
        m = self.model
        new = max(kg, PAYLOAD_FLOOR_KG)
        # Every body is an ancestor of the payload in this chain: keep MuJoCo's subtree masses
        # (normally set at compile time) consistent with the new mass.
        m.body_subtreemass[:] += new - m.body_mass[self._payload_id]
        m.body_mass[self._payload_id] = new

    # ---- state ----------------------------------------------------------------------------

    def _joint_rotations(self, q_uv: np.ndarray) -> list[np.ndarray]:
        """Relative rotation of every joint that lays each segment on its PCC arc (q_uv)."""
        N = self.settings.links
        out = []
        for i in range(self.n):
            u, v = q_uv[2 * i], q_uv[2 * i + 1]
            sub = _pcc_rotation(u / N, v / N)
            half = _pcc_rotation(u / (2 * N), v / (2 * N))
            if i == 0:
                out.append(half)
            else:
                up, vp = q_uv[2 * i - 2], q_uv[2 * i - 1]
                out.append(_pcc_rotation(up / (2 * N), vp / (2 * N)) @ half)
            out.extend([sub] * (N - 1))
        return out

    def set_pcc(self, q_pcc: np.ndarray, dq_pcc: np.ndarray | None = None) -> None:
        """Lay each segment on the arc of the paper's (phi, theta) configuration, untwisted."""
        uv, duv = uv_from_pcc(q_pcc, dq_pcc)
        d = self.data
        mujoco.mj_resetData(self.model, d)
        eps = 1e-6
        R0 = self._joint_rotations(uv)
        Rm, Rp = self._joint_rotations(uv - eps * duv), self._joint_rotations(uv + eps * duv)
        for k, R in enumerate(R0):
            mujoco.mju_mat2Quat(d.qpos[4 * k:4 * k + 4], R.reshape(-1))
            # ball-joint velocity: angular velocity of the child in its own frame
            d.qvel[3 * k:3 * k + 3] = _rotvec(Rm[k].T @ Rp[k]) / (2 * eps)
        mujoco.mj_forward(self.model, d)
        self._fresh = False

    def _refresh(self) -> None:
        """Frames, q and dq from MuJoCo's state (after a step, positions are a step behind).

        Plain floats rather than numpy: on 3-vectors numpy's per-call cost dominates, and
        this runs once per control step.
        """
        if self._fresh:
            return
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        qpos, qvel, xquat, xpos, cvel = self._views
        last = self._last
        quats, poss, omegas = xquat[last].tolist(), xpos[last].tolist(), cvel[last, :3].tolist()
        halves = qpos[self._last_qpos].tolist()
        rates = qvel[self._last_qvel].tolist()
        R0 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        w0 = (0.0, 0.0, 0.0)
        flat = self._flat
        q, dq = self._q_list, self._dq_list
        for i in range(self.n):
            # half the last joint's rotation: the unit quaternion's square root (q + 1) / |q + 1|
            hw, hx, hy, hz = halves[i]
            if hw < 0:
                hw, hx, hy, hz = -hw, -hx, -hy, -hz
            hw += 1.0
            f = 1.0 / math.sqrt(hw * hw + hx * hx + hy * hy + hz * hz)
            hw, hx, hy, hz = hw * f, hx * f, hy * f, hz * f
            aw, ax, ay, az = quats[i]
            R1 = _quat_mat(aw * hw - ax * hx - ay * hy - az * hz,
                           aw * hx + ax * hw + ay * hz - az * hy,
                           aw * hy - ax * hz + ay * hw + az * hx,
                           aw * hz + ax * hy - ay * hx + az * hw)
            Rb = _quat_mat(aw, ax, ay, az)
            px, py, pz = poss[i]
            li = self._l_list[i]
            k = 16 * (i + 1)
            flat[k:k + 12] = (R1[0][0], R1[0][1], R1[0][2], px + li * Rb[0][2],
                              R1[1][0], R1[1][1], R1[1][2], py + li * Rb[1][2],
                              R1[2][0], R1[2][1], R1[2][2], pz + li * Rb[2][2])
            # and its rate: the last link's, plus half the last joint's relative rate
            gx, gy, gz = rates[i]
            ox, oy, oz = omegas[i]
            w1 = (ox + 0.5 * (Rb[0][0] * gx + Rb[0][1] * gy + Rb[0][2] * gz),
                  oy + 0.5 * (Rb[1][0] * gx + Rb[1][1] * gy + Rb[1][2] * gz),
                  oz + 0.5 * (Rb[2][0] * gx + Rb[2][1] * gy + Rb[2][2] * gz))
            # the end tangent z1 in the segment's start frame (z), and its rate (zd)
            z1x, z1y, z1z = R1[0][2], R1[1][2], R1[2][2]
            ax_, ay_, az_ = w1[0] - w0[0], w1[1] - w0[1], w1[2] - w0[2]
            cx, cy, cz = ay_ * z1z - az_ * z1y, az_ * z1x - ax_ * z1z, ax_ * z1y - ay_ * z1x
            zx = R0[0][0] * z1x + R0[1][0] * z1y + R0[2][0] * z1z
            zy = R0[0][1] * z1x + R0[1][1] * z1y + R0[2][1] * z1z
            zz = R0[0][2] * z1x + R0[1][2] * z1y + R0[2][2] * z1z
            dzx = R0[0][0] * cx + R0[1][0] * cy + R0[2][0] * cz
            dzy = R0[0][1] * cx + R0[1][1] * cy + R0[2][1] * cz
            dzz = R0[0][2] * cx + R0[1][2] * cy + R0[2][2] * cz
            # (u, v) = (theta / s) (zx, zy), s = |(zx, zy)|, theta = atan2(s, zz)
            s = math.hypot(zx, zy)
            if s > 1e-9:
                th = math.atan2(s, zz)
                ds = (zx * dzx + zy * dzy) / s
                dth = (zz * ds - s * dzz) / (s * s + zz * zz)
                g = th / s
                dg = (dth * s - th * ds) / (s * s)
            else:  # straight: theta / s -> 1 / zz
                g, dg = 1.0 / zz, 0.0
            q[2 * i], q[2 * i + 1] = g * zx, g * zy
            dq[2 * i], dq[2 * i + 1] = dg * zx + g * dzx, dg * zy + g * dzy
            R0, w0 = R1, w1
        self._frames.reshape(-1)[:] = flat
        self._q[:] = q
        self._dq[:] = dq
        self._fresh = True

    @property
    def q(self) -> np.ndarray:
        """PCC-equivalent bending vectors (u_i, v_i) fitted to the segment end frames."""
        self._refresh()
        return self._q

    @property
    def dq(self) -> np.ndarray:
        self._refresh()
        return self._dq

    def pcc(self) -> tuple[np.ndarray, np.ndarray]:
        """The fitted state in (phi, theta) coordinates (phi = 0 at the straight pose)."""
        self._refresh()
        return pcc_from_uv(self._q, self._dq)

    # ---- stepping -------------------------------------------------------------------------

    def step(self, pressures_bar: np.ndarray, duration_s: float) -> None:
        """Hold the chamber pressures for `duration_s`, in equal steps of at most `dt`."""
        np.copyto(self.p, pressures_bar)
        m, d = self.model, self.data
        # Chamber moments are joint torques in the child links' frames: constant over the step.
        np.matmul(self.layout.moment_map, self.p, out=d.qfrc_applied)
        steps = max(1, math.ceil(duration_s / self.dt - 1e-9))
        h = duration_s / steps
        if h != self._h:
            m.opt.timestep = h
            self._h = h
        mujoco.mj_step(m, d, steps)
        self.t += duration_s
        self._fresh = False
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            raise FloatingPointError("plant state became non-finite")

    # ---- outputs --------------------------------------------------------------------------

    def frames_base(self) -> np.ndarray:
        """(n+1, 4, 4) transforms of base and segment ends in the base frame."""
        self._refresh()
        return self._frames.copy()

    def tip_base(self) -> np.ndarray:
        self._refresh()
        return self._frames[self.n, :3, 3].copy()

    def energy(self) -> tuple[float, float]:
        """(potential: gravity + elastic, kinetic) energy [J] of the current state."""
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)  # kinematics, mass matrix, actuator lengths of this state
        mujoco.mj_energyPos(m, d)  # gravity + the joints' isotropic springs
        mujoco.mj_energyVel(m, d)
        rho_z = d.actuator_length  # the twist springs' remainder, 1/2 (k_t - k_b) rho_z^2
        twist = -0.5 * float(self._k_extra @ (rho_z * rho_z))
        return float(d.energy[0]) + twist, float(d.energy[1])

    def dissipation_w(self) -> float:
        """Power [W] the joint dampers take from the current state."""
        lay, v = self.layout, self.data.qvel.reshape(-1, 3)
        return float(lay.damping @ np.einsum("ki,ki->k", v, v))
