"""Admissible range of every controller gain: the one table read by the config file
([controller.*], softarmd.daemon.config), the wire's set_gains (softarmd.wire.commands) and the
gain dataclasses' validate(), so that a value one of them admits the others admit too.

Bounds are sanity and well-posedness limits, not tuning advice. Keys are the field names of the
gain dataclasses (softarmd.control.controller); the config file and the wire use the paper's
names for a few of them (AC_NAMES). No imports beyond the stdlib: the wire's command parser
reads this table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any


def _finite(x: float) -> bool:
    try:
        return math.isfinite(x)
    except OverflowError:  # an int beyond float range
        return False


@dataclass(frozen=True)
class Bound:
    """A finite x with lo < x (lo_open) or lo <= x, and x < hi (hi_open) or x <= hi."""

    lo: float
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False

    def admits(self, x: float) -> bool:
        if not _finite(x):
            return False
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def limits(self) -> dict[str, float | None]:
        """The bound as gt/ge/lt/le keywords (None: no such side), the config's spec form."""
        hi = self.hi if math.isfinite(self.hi) else None
        return {"gt": self.lo if self.lo_open else None, "ge": None if self.lo_open else self.lo,
                "lt": hi if self.hi_open else None, "le": None if self.hi_open else hi}

    def interval(self, name: str) -> str:
        """e.g. ``0 < Lambda <= 1000``."""
        text = f"{self.lo:g} {'<' if self.lo_open else '<='} {name}"
        if math.isfinite(self.hi):
            text += f" {'<' if self.hi_open else '<='} {self.hi:g}"
        return text

    def problem(self, x: Any) -> str | None:
        """What is wrong with `x` (``must be > 0``), or None if it is admitted."""
        if isinstance(x, bool) or not isinstance(x, int | float) or not _finite(x):
            return "must be a finite number"
        lim = self.limits()
        for key, op, ok in (("gt", ">", x > self.lo), ("ge", ">=", x >= self.lo),
                            ("lt", "<", x < self.hi), ("le", "<=", x <= self.hi)):
            if lim[key] is not None and not ok:
                return f"must be {op} {lim[key]:g}"
        return None


_POSITIVE = Bound(0.0, lo_open=True)
_NON_NEGATIVE = Bound(0.0)

# softarmd.control.AdaptiveGains (the adaptive sliding-mode law).
AC_BOUNDS: dict[str, Bound] = {
    "Lambda": Bound(0.0, 1e3, lo_open=True),  # sliding surface s = e' + Lambda sig^alpha(e)
    "alpha": Bound(0.5, 1.0, lo_open=True, hi_open=True),  # terminal exponent of sig^alpha
    "K_D": Bound(0.0, 1e3),
    "boundary": Bound(0.0, 10.0, lo_open=True),  # Phi of sat(s / Phi) [rad/s]
    "Psi": Bound(0.0, 1e3),
    "b_max": _NON_NEGATIVE,
    "sig_eps": _POSITIVE,
    "gamma_inertial": _NON_NEGATIVE,
    "gamma_gravity": _NON_NEGATIVE,
    "gamma_stiffness": _NON_NEGATIVE,
    "gamma_damping": _NON_NEGATIVE,
    "gamma_payload": _NON_NEGATIVE,
    "leakage": _NON_NEGATIVE,
    "preview": _NON_NEGATIVE,
    # Projection bounds of a_hat as multiples of the nominal: the nominal must lie inside.
    "coeff_min": Bound(0.0, 1.0, lo_open=True),
    "coeff_max": Bound(1.0),
}
# One scale on every gamma_* rate: the config's [controller.ac] Gamma, the wire's Gamma_scale.
GAMMA_SCALE_BOUND = Bound(0.0, 1e3, lo_open=True)
# softarmd.control.InverseDynamicsGains: Kp = 0 would leave the ID benchmark without feedback.
ID_BOUNDS: dict[str, Bound] = {"Kp": Bound(0.0, 1e4, lo_open=True), "Kd": Bound(0.0, 1e3)}
# softarmd.control.StaticPidGains: 0 switches a term off (the baseline's statics-only test).
PID_BOUNDS: dict[str, Bound] = {
    "Kp": _NON_NEGATIVE, "Ki": _NON_NEGATIVE, "Kd": _NON_NEGATIVE, "i_max": _NON_NEGATIVE,
    "ik_null": Bound(0.0, 1.0, hi_open=True),  # a step toward least bending, less than a full one
}

# The paper's names the config file and the wire use -> AdaptiveGains fields.
AC_NAMES = {"Lambda": "Lambda", "alpha": "alpha", "K_D": "K_D", "Psi": "Psi",
            "boundary_layer": "boundary", "b_hat_max": "b_max", "sig_eps": "sig_eps"}


def check_gains(gains: Any, bounds: dict[str, Bound], prefix: str) -> None:
    """Raise ValueError (``prefix.field: must be ..., got x``) for the first field of the gain
    dataclass `gains` outside its bound; a field without a bound is a programming error."""
    for f in fields(gains):
        value = getattr(gains, f.name)
        problem = bounds[f.name].problem(value)
        if problem is not None:
            raise ValueError(f"{prefix}.{f.name}: {problem}, got {value!r}")
