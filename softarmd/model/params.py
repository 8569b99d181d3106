"""Physical parameters of a PCC soft arm and the dynamic-coefficient vector `a` (paper eq. 11).

Frames and conventions (the single source of truth; every other module imports them):
- Base frame {S0}: z runs along the straight arm. The arm hangs from its base, so in {S0}
  gravity is (0, 0, +9.81) m/s^2. Trajectories and mocap live in a world frame with z up;
  the base-to-world transform is configuration (`softarmd.daemon.config`).
- Segment i has configuration (phi_i, theta_i): phi is the bending-plane angle measured from the
  segment base x axis, theta the total bending angle.
- Chamber j of a segment sits at psi_j = 2 pi j / c from the segment base x axis; pressurizing
  it alone bends the segment toward phi = psi_j + pi. Pressures are gauge, in bar.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

# The hard ceiling on any chamber [bar gauge]; its one definition is in the protocol layer, which
# enforces it on the bus.
from drivers.protocol import PRESSURE_LIMIT_BAR as PRESSURE_LIMIT_BAR

GRAVITY_BASE = (0.0, 0.0, 9.81)  # m/s^2 in {S0}: the arm hangs, z points down the straight arm
# Default pose of {S0} in the world frame ([arm.base_to_world]'s default): at the world origin,
# mounted level. {S0}'s z points down the hanging arm and world z up: the 180-degree rotation
# about x, [w, x, y, z] = [0, 1, 0, 0].
BASE_POSITION_M = (0.0, 0.0, 0.0)
BASE_QUATERNION_WXYZ = (0.0, 1.0, 0.0, 0.0)


def chamber_angles(chambers: int) -> np.ndarray:
    """psi_j = 2 pi j / chambers [rad], j = 0..chambers-1."""
    return 2.0 * math.pi * np.arange(chambers) / chambers


@dataclass(frozen=True)
class SegmentParams:
    """One constant-curvature segment. SI units; actuator gain in N m per bar."""

    mass: float
    length: float
    stiffness: float  # k_s [N m / rad]: elastic energy 1/2 k_s theta^2
    damping: float  # k_d [N m s / rad]: Rayleigh 1/2 k_d (theta'^2 + theta^2 phi'^2)
    actuator_gain: float  # G [N m / bar]: A_theta,j = -G cos(phi - psi_j)
    chambers: int = 3

    def __post_init__(self) -> None:
        for name in ("mass", "length", "stiffness", "damping", "actuator_gain"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"SegmentParams.{name}: must be a finite number > 0, got {v!r}")
        if not (isinstance(self.chambers, int) and self.chambers >= 3):
            raise ValueError(f"SegmentParams.chambers: must be an int >= 3, got {self.chambers!r}")


# Actuator gains of the paper's arm [N m / bar]. The paper gives none. The authors' published
# chamber geometry (chamber area times centroid distance from the neutral axis) amounts to
# about 0.39 N m/bar for the thicker base segment and 0.14 N m/bar for the tip segment. We take
# 0.30 and 0.15: with them the 12 cm circle and the 14 cm star need at most ~0.8 bar in statics
# with a 25 g payload, inside the paper's 1.2 bar ceiling and in line with its 0.4-1.1 bar steps
# (measured with the model: scipy SLSQP over the tip-position constraint, min sum p^4).
PAPER_ACTUATOR_GAINS = (0.30, 0.15)


@dataclass(frozen=True)
class ArmParams:
    """n segments plus an optional point payload at the tip of the last one."""

    segments: list[SegmentParams] | tuple[SegmentParams, ...]
    payload_mass: float = 0.0
    gravity: tuple[float, float, float] = GRAVITY_BASE

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        if not segs:
            raise ValueError("ArmParams.segments: needs at least one segment")
        object.__setattr__(self, "segments", segs)
        if not (math.isfinite(self.payload_mass) and self.payload_mass >= 0):
            raise ValueError(f"ArmParams.payload_mass: must be >= 0, got {self.payload_mass!r}")
        g = tuple(float(x) for x in self.gravity)
        if len(g) != 3 or not all(math.isfinite(x) for x in g):
            raise ValueError(f"ArmParams.gravity: must be 3 finite numbers, got {self.gravity!r}")
        object.__setattr__(self, "gravity", g)

    @classmethod
    def paper(cls, payload_mass: float = 0.0) -> ArmParams:
        """Table I of the paper: two 13.5 cm segments, 154 g and 122 g."""
        g1, g2 = PAPER_ACTUATOR_GAINS
        return cls(
            segments=[
                SegmentParams(0.154, 0.135, 0.124, 0.011, g1),
                SegmentParams(0.122, 0.135, 0.083, 0.009, g2),
            ],
            payload_mass=payload_mass,
        )

    @property
    def n(self) -> int:
        return len(self.segments)

    @property
    def n_chambers(self) -> int:
        return sum(s.chambers for s in self.segments)

    def with_payload(self, payload_mass: float) -> ArmParams:
        return replace(self, payload_mass=payload_mass)

    def scaled(self, **factors: float) -> ArmParams:
        """Copy with every segment's named fields multiplied, e.g. scaled(stiffness=1.1)."""
        segs = [replace(s, **{k: getattr(s, k) * f for k, f in factors.items()})
                for s in self.segments]
        return replace(self, segments=segs)

    def key(self) -> str:
        """Stable text identifying the parameters (part of the compiled-code cache key)."""
        segs = ";".join(
            f"{s.mass!r},{s.length!r},{s.stiffness!r},{s.damping!r},{s.actuator_gain!r},{s.chambers}"
            for s in self.segments
        )
        return f"{segs}|{self.payload_mass!r}|{self.gravity!r}"


@dataclass(frozen=True)
class CoefficientLayout:
    """Names and meaning of the dynamic coefficients `a` (paper eq. 11, generalized to n).

    Rule for n segments (mass point of segment i at position sum_{j<=i} L_j v_ij(q)):
      1. inertial: for i = 1..n: m_i L_j^2 for j = 1..i, then m_i L_j L_k for j < k <= i;
      2. gravitational: for i = 1..n: m_i L_j for j = 1..i;
      3. k_s,1..n, then k_d,1..n;
      4. with payload columns: m_p L_j^2 (j = 1..n), m_p L_j L_k (j < k), m_p L_j (j = 1..n).
    For n = 2 without payload this is the paper's 11-vector in the paper's order:
    (m1 L1^2, m2 L1^2, m2 L2^2, m2 L1 L2, m1 L1, m2 L1, m2 L2, ks1, ks2, kd1, kd2).
    """

    n: int
    payload_columns: bool = False
    # (body, j, k); body n is the payload
    inertial: list[tuple[int, int, int]] = field(default_factory=list)
    gravitational: list[tuple[int, int]] = field(default_factory=list)  # (body, j)
    names: list[str] = field(default_factory=list)

    @classmethod
    def build(cls, n: int, payload_columns: bool = False) -> CoefficientLayout:
        inertial: list[tuple[int, int, int]] = []
        gravitational: list[tuple[int, int]] = []

        def pairs(count: int) -> list[tuple[int, int]]:
            sq = [(j, j) for j in range(count)]
            cross = [(j, k) for j in range(count) for k in range(j + 1, count)]
            return sq + cross

        for i in range(n):
            inertial.extend((i, j, k) for j, k in pairs(i + 1))
        for i in range(n):
            gravitational.extend((i, j) for j in range(i + 1))
        if payload_columns:
            pay_inertial = [(n, j, k) for j, k in pairs(n)]
            pay_grav = [(n, j) for j in range(n)]
        else:
            pay_inertial, pay_grav = [], []

        def mname(b: int) -> str:
            return "mp" if b == n else f"m{b + 1}"

        names = []
        for b, j, k in inertial:
            names.append(f"{mname(b)}*L{j + 1}^2" if j == k else f"{mname(b)}*L{j + 1}*L{k + 1}")
        names += [f"{mname(b)}*L{j + 1}" for b, j in gravitational]
        names += [f"ks{i + 1}" for i in range(n)] + [f"kd{i + 1}" for i in range(n)]
        for _, j, k in pay_inertial:
            names.append(f"mp*L{j + 1}^2" if j == k else f"mp*L{j + 1}*L{k + 1}")
        names += [f"mp*L{j + 1}" for _, j in pay_grav]
        return cls(n, payload_columns, inertial + pay_inertial, gravitational + pay_grav, names)

    @property
    def size(self) -> int:
        return len(self.names)

    def values(self, params: ArmParams) -> np.ndarray:
        """The true coefficient vector for `params`, in `names` order."""
        if params.n != self.n:
            raise ValueError(f"layout is for n={self.n} segments, params have {params.n}")
        n = self.n
        m = [s.mass for s in params.segments] + [params.payload_mass]
        L = [s.length for s in params.segments]
        base_inertial = [(b, j, k) for b, j, k in self.inertial if b < n]
        base_grav = [(b, j) for b, j in self.gravitational if b < n]
        out = [m[b] * L[j] * L[k] for b, j, k in base_inertial]
        out += [m[b] * L[j] for b, j in base_grav]
        out += [s.stiffness for s in params.segments] + [s.damping for s in params.segments]
        out += [m[b] * L[j] * L[k] for b, j, k in self.inertial if b == n]
        out += [m[b] * L[j] for b, j in self.gravitational if b == n]
        return np.asarray(out, dtype=float)

    def index(self, name: str) -> int:
        return self.names.index(name)
