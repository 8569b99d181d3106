"""Adaptive terminal sliding mode control (paper eq. 5-15), the ID benchmark, the
static-inverse + PID baseline, allocation."""

from __future__ import annotations

from typing import TYPE_CHECKING

from softarmd.lazy import lazy_exports

# Imported on first use: the wire's command parser reads gain_bounds (stdlib only) and must
# not load CasADi and the compiled laws with it (softarmctl's start-up would pay for them).
_EXPORTS = {
    "AdaptiveGains": "softarmd.control.controller",
    "Controller": "softarmd.control.controller",
    "ControllerState": "softarmd.control.controller",
    "InverseDynamicsGains": "softarmd.control.controller",
    "StaticPidGains": "softarmd.control.controller",
    "StepResult": "softarmd.control.controller",
    "LAWS": "softarmd.control.laws",
}
__all__ = [
    "LAWS",
    "AdaptiveGains",
    "Controller",
    "ControllerState",
    "InverseDynamicsGains",
    "StaticPidGains",
    "StepResult",
]

if TYPE_CHECKING:
    from softarmd.control.controller import (
        AdaptiveGains,
        Controller,
        ControllerState,
        InverseDynamicsGains,
        StaticPidGains,
        StepResult,
    )
    from softarmd.control.laws import LAWS


__getattr__ = lazy_exports(__name__, _EXPORTS)
