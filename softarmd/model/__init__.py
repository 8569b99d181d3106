"""PCC kinematics and Lagrangian dynamics of soft continuum arms (compiled with CasADi)."""

from softarmd.model.arm_model import ArmModel
from softarmd.model.params import (
    GRAVITY_BASE,
    PRESSURE_LIMIT_BAR,
    ArmParams,
    CoefficientLayout,
    SegmentParams,
    chamber_angles,
)

__all__ = [
    "GRAVITY_BASE",
    "PRESSURE_LIMIT_BAR",
    "ArmModel",
    "ArmParams",
    "CoefficientLayout",
    "SegmentParams",
    "chamber_angles",
]
