"""The rod arm's MuJoCo model: each segment an elastic rod cut into rigid links.

Structure (deliberately not the controller's PCC Lagrangian):
- segment i is `links` rigid links of length l_i = L_i / links, each a solid cylinder of mass
  m_i / links (radius `radii_m[i]`) with its centre of mass at mid-link, so mass and rotational
  inertia are spread along the segment and curvature is free to vary within it;
- consecutive links are joined by a ball joint with the rod's elastic law on the rotation
  vector rho of the joint (child frame): moment -K rho, K = diag(k_b, k_b, k_t) (bending,
  bending, twist), and a damper; the first joint of the arm sits at the clamped base;
- the tip payload is a point mass at the end of the last link; gravity is `params.gravity` in
  the base frame {S0} (the arm hangs: +9.81 along the straight arm's z); no contacts.

Stiffness, from the PCC statics (`softarmd.model.dynamics`): a uniform moment m bends a PCC
segment to theta = m / k_s; a rod of bending stiffness EI to theta = m L / EI. Hence
EI_i = k_s,i L_i. A joint between two links of segment i spans one link length of rod
(k = EI / l); the base joint spans half a link of segment 1 (k = 2 EI / l), and the joint
between segments i and i+1 half a link of each (compliances in series:
1 / k = l_i / (2 EI_i) + l_i+1 / (2 EI_i+1)). Under a uniform moment the joint angles are then
exactly those of the chord polygon of the PCC arc (theta / links between links, half of it at
each segment end); only the chords are shorter than the arc by (theta / links)^2 / 24, and the
joint between two segments bent in different planes (rotation exp(a) exp(b), a twist part
|a x b| / 2 that its twist spring removes) turns the next segment about its axis by up to
theta_i theta_i+1 / (8 links^2). Both are discretization errors (docs/sim_bus.md).

In MuJoCo: the ball joint's own spring is isotropic (k_b); the twist difference k_t - k_b is a
bias-only actuator on the joint's z axis (a ball-joint actuator's length is rho . gear), so the
whole elastic law runs in MuJoCo's C code. (Three hinges with MuJoCo's hinge springs would put
the springs on Euler angles, whose third angle is not the twist: pure bending would twist the
rod by ~0.1 rad per segment at the paper's pressures.)

Damping: the PCC Rayleigh term 1/2 k_d |d(u, v)/dt|^2 is, for a rod with a uniform curvature
rate, 1/2 c theta'^2 / L with c = k_d L, so every joint's damping is its bending stiffness
times the segment's k_d / k_s (a boundary joint: the compliance-weighted mean of both
segments' ratios). MuJoCo's ball-joint damping is isotropic, so twist rates see the same
damper (a twist time constant k_b / k_t times the bending one); it is integrated implicitly,
which the short, heavily overdamped links need at millisecond steps.

Torsion stiffness GJ = G pi r^4 / 2 with the silicone shear modulus `shear_modulus_pa`
(0.15 MPa: platinum-cure silicones of the Ecoflex 00-50 / Dragon Skin 10 class have a Young's
modulus of ~0.3-0.5 MPa and are nearly incompressible, G = E / 3). The chambers are ignored in
J: the paper gives no section drawing, and the true bending stiffness (EI = k_s L) implies
E = 0.37 and 0.53 MPa for solid sections of the same radii, consistent with that G.

Chamber moments: chamber j of segment i (angle psi_j from `chamber_angles`) at pressure p_j
gives the moment m = G_i p_j (sin psi_j, -cos psi_j, 0) about the section's own axes (the axis
perpendicular to the chamber direction; G_i the PCC actuator gain). It is uniform along the
segment and carried by the sections: the torque of every joint of the segment, in the joint's
child frame, so it turns with the section (joint torques act equal and opposite on the two
links, so the moment is internal). Virtual work fixes its share of a boundary joint: the
compliance-weighted mean of both segments' moments, and the whole of segment 1's at the base.
On a PCC arc the child frame and the mid-joint section differ by a rotation about the joint's
axis, which leaves that moment unchanged: the limit is exact.
That reproduces the PCC generalized force A(q) p: with (u, v) = theta (cos phi, sin phi), the
relative rotation of a PCC segment is the rotation vector (-v, u, 0), whose work-conjugate
moment (m_x, m_y) = (-f_v, f_u) for f = -G p_j (cos psi_j, sin psi_j).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_bus.plant.arm import SEGMENT_RADII_M
from softarmd.model.params import ArmParams, chamber_angles

# Silicone shear modulus [Pa] for the torsion stiffness (see the module docstring).
SHEAR_MODULUS_PA = 0.15e6
PAYLOAD_FLOOR_KG = 1e-9  # MuJoCo wants a positive mass on every body; 1 ng is no payload


@dataclass(frozen=True)
class RodSettings:
    """Discretization and the rod's own material data (the PCC parameters carry the rest)."""

    links: int = 10  # rigid links per segment (docs/sim_bus.md: the accuracy-speed trade-off)
    timestep_s: float = 1e-3  # largest internal integration step
    shear_modulus_pa: float = SHEAR_MODULUS_PA
    radii_m: tuple[float, ...] = SEGMENT_RADII_M  # per segment; the last repeats beyond

    def __post_init__(self) -> None:
        if not (isinstance(self.links, int) and 2 <= self.links <= 64):
            raise ValueError(f"RodSettings.links: must be an int in [2, 64], got {self.links!r}")
        if not (math.isfinite(self.timestep_s) and 1e-5 <= self.timestep_s <= 1e-2):
            raise ValueError(f"RodSettings.timestep_s: must be in [1e-5, 1e-2], got "
                             f"{self.timestep_s!r}")
        if not (math.isfinite(self.shear_modulus_pa) and self.shear_modulus_pa > 0):
            raise ValueError(f"RodSettings.shear_modulus_pa: must be > 0, got "
                             f"{self.shear_modulus_pa!r}")
        if not self.radii_m or not all(math.isfinite(r) and r > 0 for r in self.radii_m):
            raise ValueError(f"RodSettings.radii_m: must be positive, got {self.radii_m!r}")

    def radius(self, i: int) -> float:
        return self.radii_m[min(i, len(self.radii_m) - 1)]


@dataclass(frozen=True)
class RodLayout:
    """What the plant needs to know about the compiled model besides MuJoCo's own arrays.

    Joints are numbered along the arm: joint k (k = 0 .. n * links - 1) sits at the base of
    link k (body k + 1), a ball joint with qpos 4k .. 4k + 3 (quaternion w, x, y, z) and dofs
    3k .. 3k + 2 (rotation about the child link's x, y, z).
    """

    n: int
    links: int
    link_length_m: np.ndarray  # (n,)
    bend_stiffness: np.ndarray  # (n * links,) N m / rad per joint
    twist_stiffness: np.ndarray
    damping: np.ndarray  # N m s / rad per joint (isotropic)
    moment_map: np.ndarray  # (3 n links, chambers): joint torques [N m] = moment_map @ p [bar]
    xml: str

    def link(self, seg: int, k: int) -> int:
        """Index of link k of segment seg (also its body id - 1 and its joint index)."""
        return seg * self.links + k


def build(params: ArmParams, settings: RodSettings | None = None) -> RodLayout:
    """The MJCF text and the joint data for `params` (payload set later, at run time)."""
    s = settings or RodSettings()
    n, N = params.n, s.links
    L = np.array([seg.length for seg in params.segments])
    l = L / N
    EI = np.array([seg.stiffness * seg.length for seg in params.segments])
    r = np.array([s.radius(i) for i in range(n)])
    GJ = s.shear_modulus_pa * math.pi * r**4 / 2
    tau = np.array([seg.damping / seg.stiffness for seg in params.segments])
    J = n * N
    # compliance shares c[k, i] of segment i in joint k (rod length of i the joint spans / EI_i)
    span = np.zeros((J, n))  # rod length [m] of segment i that joint k stands for
    for i in range(n):
        for k in range(N):
            if k == 0:
                span[i * N, i] += l[i] / 2
                if i > 0:
                    span[i * N, i - 1] += l[i - 1] / 2
            else:
                span[i * N + k, i] += l[i]
    c_bend = span / EI
    c_twist = span / GJ
    k_bend = 1.0 / c_bend.sum(axis=1)
    k_twist = 1.0 / c_twist.sum(axis=1)
    share = c_bend * k_bend[:, None]  # rows sum to 1
    d_bend = k_bend * (share @ tau)
    # section-frame moment at each joint per bar: the segment moments weighted by the shares
    chambers = params.n_chambers
    B = np.zeros((3 * J, chambers))
    col = 0
    for i, seg in enumerate(params.segments):
        for psi in chamber_angles(seg.chambers):
            B[0::3, col] = share[:, i] * seg.actuator_gain * math.sin(psi)
            B[1::3, col] = -share[:, i] * seg.actuator_gain * math.cos(psi)
            col += 1
    xml = _mjcf(params, s, l, r, k_bend, k_twist, d_bend)
    return RodLayout(n, N, l, k_bend, k_twist, d_bend, B, xml)


def _mjcf(params: ArmParams, s: RodSettings, l: np.ndarray, r: np.ndarray,
          k_bend: np.ndarray, k_twist: np.ndarray, damping: np.ndarray) -> str:
    n, N = params.n, s.links
    g = " ".join(f"{x!r}" for x in params.gravity)
    body, close, twist = [], [], []
    for i, seg in enumerate(params.segments):
        m = seg.mass / N
        it = m * (r[i] ** 2 / 4 + l[i] ** 2 / 12)
        ia = m * r[i] ** 2 / 2
        for k in range(N):
            j = i * N + k
            pos = 0.0 if j == 0 else (l[i - 1] if k == 0 else l[i])
            ind = "  " * (j + 2)
            body.append(f'{ind}<body name="link{j}" pos="0 0 {pos:.17g}">')
            body.append(f'{ind}  <joint name="j{j}" type="ball" stiffness="{k_bend[j]:.17g}" '
                        f'damping="{damping[j]:.17g}"/>')
            twist.append(f'    <general joint="j{j}" gear="0 0 1 0 0 0" gainprm="0" '
                         f'biastype="affine" biasprm="0 {k_bend[j] - k_twist[j]:.17g} 0"/>')
            body.append(f'{ind}  <inertial pos="0 0 {l[i] / 2:.17g}" mass="{m:.17g}" '
                        f'diaginertia="{it:.17g} {it:.17g} {ia:.17g}"/>')
            close.append(f"{ind}</body>")
    ind = "  " * (n * N + 2)
    body.append(f'{ind}<body name="payload" pos="0 0 {l[-1]:.17g}">')
    body.append(f'{ind}  <inertial pos="0 0 0" mass="{PAYLOAD_FLOOR_KG!r}" '
                f'diaginertia="1e-15 1e-15 1e-15"/>')
    body.append(f"{ind}</body>")
    return "\n".join([
        '<mujoco model="softarm-rod">',
        f'  <option timestep="{s.timestep_s!r}" gravity="{g}" integrator="implicitfast">',
        '    <flag contact="disable" constraint="disable"/>',
        "  </option>",
        "  <worldbody>",
        *body,
        *reversed(close),
        "  </worldbody>",
        "  <actuator>",
        *twist,
        "  </actuator>",
        "</mujoco>",
    ])
