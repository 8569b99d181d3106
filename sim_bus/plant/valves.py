"""Proportional valves: dead time, then a first-order lag toward the setpoint."""

from __future__ import annotations

import numpy as np

from softarmd.model import PRESSURE_LIMIT_BAR


class ValveBank:
    """Chamber pressures following setpoints with `dead_time_s` and time constant `tau_s`."""

    def __init__(self, n: int, *, tau_s: float = 0.03, dead_time_s: float = 0.01,
                 dt: float = 0.002, supply_bar: float = 2.0) -> None:
        if tau_s <= 0 or dead_time_s < 0 or dt <= 0:
            raise ValueError("ValveBank: need tau_s > 0, dead_time_s >= 0, dt > 0")
        self.n, self.dt = n, dt
        self.delay = max(1, round(dead_time_s / dt) + 1)
        self._queue = np.zeros((self.delay, n))
        self._head = 0
        self.pressure_bar = np.zeros(n)
        self._k = float(1.0 - np.exp(-dt / tau_s))
        self.supply_bar = supply_bar  # a valve can never exceed its supply, whatever it is told
        self.peak_bar = 0.0

    def step(self, setpoint_bar: np.ndarray) -> np.ndarray:
        """Advance one dt with the latest setpoint; returns the chamber pressures."""
        self._queue[self._head] = setpoint_bar
        self._head = head = (self._head + 1) % self.delay
        # The setpoint from `delay - 1` steps ago, clipped to what the supply can give (NaN
        # passes, as through np.clip). Scalar arithmetic on six channels: a third of the cost
        # of the same few numpy calls, every plant step.
        k, hi, p, peak = self._k, self.supply_bar, self.pressure_bar.tolist(), self.peak_bar
        for i, s in enumerate(self._queue[head].tolist()):
            s = 0.0 if s < 0.0 else (hi if s > hi else s)
            v = p[i] = p[i] + k * (s - p[i])
            if v > peak:
                peak = v
        self.peak_bar = peak
        self.pressure_bar[:] = p
        return self.pressure_bar

    def vent(self) -> None:
        self._queue[:] = 0.0

    @property
    def over_limit(self) -> bool:
        return self.peak_bar > PRESSURE_LIMIT_BAR + 1e-9
