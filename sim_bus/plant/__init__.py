"""The simulated arm: true dynamics, valves and mocap, standing in for the hardware.

Two arm models behind one interface (`Plant`), chosen by name with `make_plant`:
- "pcc": `ArmPlant`, the controller's own PCC Lagrangian with the true parameters;
- "rod": `RodPlant`, each segment an elastic rod of rigid links (MuJoCo): curvature free to vary
  along a segment, distributed mass, torsion (docs/sim_bus.md, "The rod plant").
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from sim_bus.plant.arm import ArmPlant
from sim_bus.plant.mocap import MocapConfig, MocapFrame, MocapModel
from sim_bus.plant.truth import true_params
from sim_bus.plant.valves import ValveBank
from softarmd.model.params import ArmParams

PLANT_KINDS = ("pcc", "rod")


class Plant(Protocol):
    """What every simulated arm offers (`ArmPlant`, `RodPlant`).

    q, dq are bending vectors (u_i, v_i) = theta_i (cos phi_i, sin phi_i) [rad] and their
    rates: the state itself for the PCC plant, for the rod the PCC-equivalent fitted to each
    segment's end frames. Frames are in the base frame {S0} (`softarmd.model.params`).
    """

    n: int  # segments
    nq: int  # 2 n
    t: float  # simulated time [s]

    @property
    def q(self) -> np.ndarray: ...

    @property
    def dq(self) -> np.ndarray: ...

    @property
    def payload_kg(self) -> float: ...

    def set_payload(self, kg: float) -> None:
        """True tip payload [kg], in [0, 1]; may change mid-run."""

    def set_pcc(self, q_pcc: np.ndarray, dq_pcc: np.ndarray | None = None) -> None:
        """Start on the arcs of the paper's (phi, theta) configuration (and its rates)."""

    def pcc(self) -> tuple[np.ndarray, np.ndarray]:
        """The state in (phi, theta) coordinates."""

    def step(self, pressures_bar: np.ndarray, duration_s: float) -> None:
        """Hold the chamber pressures [bar] for duration_s."""

    def frames_base(self) -> np.ndarray:
        """(n+1, 4, 4): base and each segment's tip, in the base frame."""

    def tip_base(self) -> np.ndarray:
        """(3,) tip position in the base frame [m]."""


def make_plant(kind: str, params: ArmParams, *, dt: float | None = None) -> Plant:
    """The arm model `kind` ("pcc" or "rod") with `params` (already the true parameters).

    dt: the PCC plant's RK4 step, the rod's largest internal step; None = each one's default.
    """
    if kind == "pcc":
        return ArmPlant(params) if dt is None else ArmPlant(params, dt=dt)
    if kind == "rod":
        from sim_bus.plant.rod import RodPlant  # MuJoCo loads only when a rod is asked for

        return RodPlant(params, dt=dt)
    raise ValueError(f"plant: must be one of {', '.join(PLANT_KINDS)}, got {kind!r}")


__all__ = ["PLANT_KINDS", "ArmPlant", "MocapConfig", "MocapFrame", "MocapModel", "Plant",
           "ValveBank", "make_plant", "true_params"]
