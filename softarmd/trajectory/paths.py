"""The paper's reference trajectories, tabulated on a fixed time grid in the world frame.

World frame: z up, origin at the arm's base; the arm hangs along -z (the straight tip is at
(0, 0, -0.27) for the paper's arm at the default base pose). A trajectory starts at rest where
the tip is (`rest`: the daemon passes the measured tip; default `straight_tip()`), holds 1 s,
approaches the path's
first point along a minimum-jerk line, holds 1 s there, and then follows the path with the
trapezoidal velocity timing law of the paper (per edge, from rest to rest, for polylines).

Sampling is a table look-up (`sample_into`), allocation-free for the control loop.

Geometry (the paper gives radii only; heights are ours, chosen for the paper's 27 cm arm):
- circle: radius 12 cm, horizontal, 23 cm below the base (2 laps, as in the authors' code);
- star: the five vertices of a pentagram on a 14 cm circle, at angles 90 + 144 k degrees; the
  edges run on the bowl z(r) = -(0.262 - 2.3 r^2) m (r the distance from the axis), which keeps
  the path ~8 mm inside the reachable boundary of the 27 cm arm, so the path is 3D.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from softarmd.estimate.rotations import matrix_from_quat
from softarmd.model.params import BASE_POSITION_M, BASE_QUATERNION_WXYZ, ArmParams
from softarmd.trajectory.timing import min_jerk, trapezoid

TABLE_DT_S = 1e-3

# (v_max [m/s], a_max [m/s^2]) per trajectory and speed, from the paper's Fig. 5 and 6.
SPEEDS: dict[str, dict[str, tuple[float, float]]] = {
    "circle": {"low": (0.05, 0.01), "high": (0.11, 0.01)},
    "star": {"low": (0.05, 0.01), "high": (0.11, 0.05)},
}
CIRCLE_RADIUS_M = 0.12
CIRCLE_HEIGHT_M = -0.23
CIRCLE_LAPS = 2
STAR_RADIUS_M = 0.14
BOWL = (0.262, 2.3)  # z(r) = -(BOWL[0] - BOWL[1] r^2)
APPROACH_SPEED_M_S = 0.02
APPROACH_HOLD_S = 1.0  # at rest before and after the approach line


def bowl_z(r: np.ndarray | float) -> np.ndarray | float:
    return -(BOWL[0] - BOWL[1] * np.asarray(r) ** 2)


@dataclass
class Trajectory:
    """Position, velocity and acceleration on a uniform time grid (world or base frame)."""

    name: str
    dt: float
    x: np.ndarray  # (N, 3)
    v: np.ndarray
    a: np.ndarray
    path_start_s: float  # end of the approach: tracking figures are computed after it
    frame: str = "world"

    def __post_init__(self) -> None:
        self.table = np.ascontiguousarray(np.hstack([self.x, self.v, self.a]))

    @classmethod
    def from_table(cls, name: str, dt: float, table: np.ndarray, path_start_s: float,
                   frame: str = "world") -> Trajectory:
        """A trajectory whose x, v, a are views of `table` (N, 9): nothing is copied."""
        traj = cls.__new__(cls)
        traj.name, traj.dt, traj.path_start_s, traj.frame = name, dt, path_start_s, frame
        traj.table = table
        traj.x, traj.v, traj.a = table[:, 0:3], table[:, 3:6], table[:, 6:9]
        return traj

    def __reduce__(self):
        # Only the table crosses a process boundary (x, v, a are rebuilt as its views): half
        # the bytes of pickling the fields, and one copy on the receiving side.
        return (Trajectory.from_table,
                (self.name, self.dt, self.table, self.path_start_s, self.frame))

    @property
    def duration_s(self) -> float:
        return (len(self.x) - 1) * self.dt

    def index(self, t: float) -> int:
        i = int(t / self.dt + 0.5)
        return 0 if i < 0 else (len(self.table) - 1 if i >= len(self.table) else i)

    def sample_into(self, t: float, out: np.ndarray) -> None:
        """out[0:9] = (x, x', x'') at time t (held at the ends); no allocation."""
        out[:] = self.table[self.index(t)]

    def sample(self, t: float) -> np.ndarray:
        return self.table[self.index(t)].copy()

    def transformed(self, R: np.ndarray, p: np.ndarray, frame: str) -> Trajectory:
        """Coordinates y = R x + p (R applied to velocities and accelerations too)."""
        R = np.asarray(R, float)
        return Trajectory(self.name, self.dt, self.x @ R.T + p, self.v @ R.T, self.a @ R.T,
                          self.path_start_s, frame)

    def to_base(self, base_rotation: np.ndarray, base_position: np.ndarray) -> Trajectory:
        """World -> base frame, given the base pose in the world (x_w = R x_b + p)."""
        R = np.asarray(base_rotation, float)
        return self.transformed(R.T, -R.T @ np.asarray(base_position, float), "base")


def _arc_table(curve: Callable[[np.ndarray], np.ndarray], samples: int = 20001
               ) -> tuple[np.ndarray, np.ndarray]:
    sig = np.linspace(0.0, 1.0, samples)
    pts = curve(sig)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return s, pts


def _follow(curve: Callable[[np.ndarray], np.ndarray], v_max: float, a_max: float,
            dt: float) -> np.ndarray:
    """Positions along `curve` (sigma in [0, 1]) timed by a rest-to-rest trapezoid."""
    s_tab, pts = _arc_table(curve)
    s_t = trapezoid(s_tab[-1], v_max, a_max, dt)
    return np.column_stack([np.interp(s_t, s_tab, pts[:, k]) for k in range(3)])


def _assemble(name: str, pieces: list[np.ndarray], dt: float, path_start_s: float) -> Trajectory:
    x = np.vstack(pieces)
    # Derivatives by central differences of the densely tabulated positions: exact for the
    # piecewise-polynomial timing up to O(dt^2) and one sample of smoothing at its switches.
    v = np.gradient(x, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    v[0] = v[-1] = 0.0
    a[0] = a[-1] = 0.0
    return Trajectory(name, dt, x, v, a, path_start_s)


def _approach_move_s(start: np.ndarray, target: np.ndarray) -> float:
    dist = float(np.linalg.norm(np.asarray(target, float) - np.asarray(start, float)))
    return max(2.0, 1.875 * dist / APPROACH_SPEED_M_S)  # min-jerk peak speed = 1.875 d / T


def approach_duration_s(start: np.ndarray, target: np.ndarray) -> float:
    """Time from the start of a path to its first point: hold, min-jerk line, hold."""
    return 2 * APPROACH_HOLD_S + _approach_move_s(start, target)


def _approach(start: np.ndarray, target: np.ndarray, dt: float,
              hold_s: float = APPROACH_HOLD_S) -> np.ndarray:
    T = _approach_move_s(start, target)
    tau = min_jerk(T, dt)
    line = start + np.outer(tau, target - start)
    hold = np.repeat(target[None, :], round(hold_s / dt), axis=0)
    return np.vstack([np.repeat(start[None, :], round(hold_s / dt), axis=0), line, hold])


def circle(speed: str = "low", *, radius: float = CIRCLE_RADIUS_M,
           height: float = CIRCLE_HEIGHT_M, laps: int = CIRCLE_LAPS,
           v_max: float | None = None, a_max: float | None = None,
           rest: np.ndarray | None = None, dt: float = TABLE_DT_S) -> Trajectory:
    """The paper's horizontal circle, starting at (radius, 0, height), counter-clockwise."""
    v_max, a_max = _speeds("circle", speed, v_max, a_max)
    rest = rest_tip(rest)

    def curve(sig: np.ndarray) -> np.ndarray:
        ang = 2 * np.pi * laps * sig
        return np.column_stack([radius * np.cos(ang), radius * np.sin(ang),
                                np.full_like(ang, height)])

    start = curve(np.zeros(1))[0]
    appr = _approach(rest, start, dt)
    path = _follow(curve, v_max, a_max, dt)
    return _assemble(f"circle-{speed}", [appr, path[1:]], dt, len(appr) * dt)


def star_vertices(radius: float = STAR_RADIUS_M) -> np.ndarray:
    ang = np.deg2rad(90.0 + 144.0 * np.arange(6))
    xy = radius * np.column_stack([np.cos(ang), np.sin(ang)])
    return np.column_stack([xy, bowl_z(radius) * np.ones(6)])


def star(speed: str = "low", *, radius: float = STAR_RADIUS_M, v_max: float | None = None,
         a_max: float | None = None, rest: np.ndarray | None = None,
         dt: float = TABLE_DT_S) -> Trajectory:
    """The paper's 3D star: pentagram edges on the bowl, each edge rest to rest."""
    v_max, a_max = _speeds("star", speed, v_max, a_max)
    rest = rest_tip(rest)
    verts = star_vertices(radius)
    appr = _approach(rest, verts[0], dt)
    pieces = [appr]
    for a, b in itertools.pairwise(verts):
        def edge(sig: np.ndarray, a: np.ndarray = a, b: np.ndarray = b) -> np.ndarray:
            xy = a[:2] + np.outer(sig, b[:2] - a[:2])
            return np.column_stack([xy, bowl_z(np.hypot(xy[:, 0], xy[:, 1]))])

        pieces.append(_follow(edge, v_max, a_max, dt)[1:])
    return _assemble(f"star-{speed}", pieces, dt, len(appr) * dt)


def waypoints(points: np.ndarray, times: np.ndarray, *, rest: np.ndarray | None = None,
              dt: float = TABLE_DT_S, name: str = "waypoints") -> Trajectory:
    """Minimum-jerk rest-to-rest motion through `points` (world, m) reached at `times` (s,
    strictly increasing, relative to the end of the approach)."""
    pts = np.asarray(points, float)
    ts = np.asarray(times, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
        raise ValueError(f"waypoints: points must be an (N, 3) array, got shape {pts.shape}")
    if ts.shape != (len(pts),):
        raise ValueError(f"waypoints: need one time per point ({len(pts)}), got {ts.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(ts).all()):
        raise ValueError("waypoints: points and times must be finite")
    if ts[0] < 0 or np.any(np.diff(ts) <= 0):
        raise ValueError("waypoints: times must be >= 0 and strictly increasing")
    rest = rest_tip(rest)
    appr = _approach(rest, pts[0], dt)
    pieces = [appr]
    prev_t = ts[0]
    if ts[0] > 0:
        pieces.append(np.repeat(pts[:1], round(ts[0] / dt), axis=0))
    for a, b, t in zip(pts[:-1], pts[1:], ts[1:], strict=True):
        tau = min_jerk(t - prev_t, dt)[1:]
        pieces.append(a + np.outer(tau, b - a))
        prev_t = t
    return _assemble(name, pieces, dt, len(appr) * dt)


def _speeds(kind: str, speed: str, v_max: float | None, a_max: float | None
            ) -> tuple[float, float]:
    if speed not in SPEEDS[kind]:
        raise ValueError(f"speed: must be one of {tuple(SPEEDS[kind])}, got {speed!r}")
    v0, a0 = SPEEDS[kind][speed]
    v, a = (v0 if v_max is None else v_max), (a0 if a_max is None else a_max)
    if not (np.isfinite(v) and np.isfinite(a) and 0 < v <= 1.0 and 0 < a <= 10.0):
        raise ValueError(f"v_max/a_max: need 0 < v_max <= 1 m/s, 0 < a_max <= 10 m/s^2, "
                         f"got {v}, {a}")
    return v, a


def straight_tip(params: ArmParams | None = None, base_rotation: np.ndarray | None = None,
                 base_position: np.ndarray | None = None) -> np.ndarray:
    """World-frame tip of the arm hanging straight, R_wb (0, 0, L) + p_wb, L the arm's length.
    Defaults: the paper's arm at the default base pose (softarmd.model.params)."""
    length = sum(s.length for s in (params or ArmParams.paper()).segments)
    R = (matrix_from_quat(np.asarray(BASE_QUATERNION_WXYZ, float)) if base_rotation is None
         else np.asarray(base_rotation, float))
    p = np.asarray(BASE_POSITION_M if base_position is None else base_position, float)
    return R @ np.array([0.0, 0.0, length]) + p


def rest_tip(rest: np.ndarray | None) -> np.ndarray:
    """Where a path starts from: `rest`, or the arm hanging straight (`straight_tip()`)."""
    return straight_tip() if rest is None else np.asarray(rest, float)


def paper_trajectory(name: str, speed: str, rest: np.ndarray | None = None) -> Trajectory:
    if name == "circle":
        return circle(speed, rest=rest)
    if name == "star":
        return star(speed, rest=rest)
    raise ValueError(f"trajectory: must be 'circle' or 'star', got {name!r}")
