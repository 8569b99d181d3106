"""Timing laws: the paper's trapezoidal velocity profile and a minimum-jerk blend."""

from __future__ import annotations

import math

import numpy as np


def trapezoid(length: float, v_max: float, a_max: float, dt: float) -> np.ndarray:
    """Arc length s(t) on t = 0, dt, ..., T for a rest-to-rest trapezoidal velocity profile.

    Accelerate at a_max to v_max, cruise, decelerate; when the path is too short to reach
    v_max the profile is triangular (peak speed sqrt(length a_max)).
    """
    if length <= 0:
        return np.zeros(1)
    v = min(v_max, math.sqrt(length * a_max))
    t_acc = v / a_max
    t_total = length / v + t_acc
    t = np.arange(0.0, t_total + dt, dt)
    t[-1] = min(t[-1], t_total)
    s = np.where(
        t < t_acc, 0.5 * a_max * t**2,
        np.where(t < t_total - t_acc, 0.5 * a_max * t_acc**2 + v * (t - t_acc),
                 length - 0.5 * a_max * np.maximum(t_total - t, 0.0) ** 2))
    s[-1] = length
    return s


def min_jerk(duration: float, dt: float) -> np.ndarray:
    """Fraction 0 -> 1 on t = 0, dt, ..., duration: 10 tau^3 - 15 tau^4 + 6 tau^5."""
    n = max(2, round(duration / dt) + 1)
    tau = np.linspace(0.0, 1.0, n)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)
