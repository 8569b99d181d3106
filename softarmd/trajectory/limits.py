"""What a reference may ask of the arm: tip speed and acceleration, duration, waypoint count.

The limits are the daemon's `[limits]` configuration (docs/config.md says why each default);
they are checked twice: up front on the request, where that is exact and cheap (waypoint
count, total duration, the analytic peak speed and acceleration of each minimum-jerk
waypoint segment), and on every tabulated sample of the finished reference, which covers
every kind of path the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softarmd.trajectory.paths import Trajectory

# Peaks of the minimum-jerk blend 10 tau^3 - 15 tau^4 + 6 tau^5 over a distance d in time T:
# speed 1.875 d / T, acceleration (10 / sqrt(3)) d / T^2.
MIN_JERK_PEAK_SPEED = 1.875
MIN_JERK_PEAK_ACCEL = 10.0 / np.sqrt(3.0)
# Tabulated derivatives are finite differences: allow them this much above the analytic peak.
_NUMERIC_SLACK = 1.02


class ReferenceLimitError(ValueError):
    """The reference asks for more than the configured limits allow."""


@dataclass(frozen=True)
class ReferenceLimits:
    """Limits of a tip reference (defaults: the daemon configuration's)."""

    speed_max_m_s: float = 0.2
    accel_max_m_s2: float = 0.5
    duration_max_s: float = 120.0
    waypoints_max: int = 1000


def check_waypoint_request(points: np.ndarray, times: np.ndarray, approach_s: float,
                           limits: ReferenceLimits) -> None:
    """Refuse, before any tabulation, waypoints the limits exclude.

    `approach_s` is the time the path needs to reach the first point from the measured tip.
    """
    pts = np.asarray(points, float)
    ts = np.asarray(times, float)
    if len(pts) > limits.waypoints_max:
        raise ReferenceLimitError(
            f"waypoints: {len(pts)} points, the limit is {limits.waypoints_max} "
            "(limits.waypoints_max)")
    total = approach_s + float(ts[-1])
    if total > limits.duration_max_s:
        raise ReferenceLimitError(
            f"waypoints: the motion would last {total:.1f} s ({approach_s:.1f} s approach + "
            f"{float(ts[-1]):.1f} s), the limit is {limits.duration_max_s:g} s "
            "(limits.trajectory_duration_max_s)")
    if len(pts) < 2:
        return
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    dt = np.diff(ts)
    speed = MIN_JERK_PEAK_SPEED * d / dt
    accel = MIN_JERK_PEAK_ACCEL * d / dt**2
    i = int(np.argmax(speed))
    if speed[i] > limits.speed_max_m_s:
        raise ReferenceLimitError(
            f"waypoints: {d[i] * 100:.1f} cm from point {i} to {i + 1} in {dt[i]:g} s needs a "
            f"tip speed of {speed[i]:.3g} m/s, the limit is {limits.speed_max_m_s:g} m/s "
            f"(limits.reference_speed_max_m_s); allow at least "
            f"{MIN_JERK_PEAK_SPEED * d[i] / limits.speed_max_m_s:.3g} s")
    i = int(np.argmax(accel))
    if accel[i] > limits.accel_max_m_s2:
        need = np.sqrt(MIN_JERK_PEAK_ACCEL * d[i] / limits.accel_max_m_s2)
        raise ReferenceLimitError(
            f"waypoints: {d[i] * 100:.1f} cm from point {i} to {i + 1} in {dt[i]:g} s needs a "
            f"tip acceleration of {accel[i]:.3g} m/s^2, the limit is "
            f"{limits.accel_max_m_s2:g} m/s^2 (limits.reference_accel_max_m_s2); allow at "
            f"least {need:.3g} s")


def check_reference(traj: Trajectory, limits: ReferenceLimits) -> None:
    """Refuse a tabulated reference whose duration, speed or acceleration exceeds the limits,
    naming the first offending sample."""
    if traj.duration_s > limits.duration_max_s:
        raise ReferenceLimitError(
            f"{traj.name}: lasts {traj.duration_s:.1f} s, the limit is "
            f"{limits.duration_max_s:g} s (limits.trajectory_duration_max_s)")
    for label, rows, limit, unit, field in (
            ("speed", traj.v, limits.speed_max_m_s, "m/s", "reference_speed_max_m_s"),
            ("acceleration", traj.a, limits.accel_max_m_s2, "m/s^2",
             "reference_accel_max_m_s2")):
        norms = np.linalg.norm(rows, axis=1)
        over = np.flatnonzero(~(norms <= limit * _NUMERIC_SLACK))  # NaN counts as over
        if over.size:
            i = int(over[0])
            raise ReferenceLimitError(
                f"{traj.name}: tip {label} {norms[i]:.3g} {unit} at t = {i * traj.dt:.3f} s, "
                f"the limit is {limit:g} {unit} (limits.{field})")
