"""Adaptive terminal sliding mode control (paper eq. 5-15), the ID benchmark, the
static-inverse + PID baseline, allocation."""

from softarmd.control.allocation import saturate_pressures
from softarmd.control.controller import (
    AdaptiveGains,
    Controller,
    ControllerState,
    InverseDynamicsGains,
    StaticPidGains,
    StepResult,
)
from softarmd.control.laws import LAWS

__all__ = [
    "LAWS",
    "AdaptiveGains",
    "Controller",
    "ControllerState",
    "InverseDynamicsGains",
    "StaticPidGains",
    "StepResult",
    "saturate_pressures",
]
