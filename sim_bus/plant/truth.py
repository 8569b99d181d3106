"""The simulated arm's "true" parameters: deliberately not the controller's nominal model.

Mismatch against `ArmParams.paper()` (documented here, used by every simulation):
- stiffness:      +15 % (segment 1), -10 % (segment 2): the identified k_s are uncertain;
- damping:        +30 % and +20 %: silicone damping is rate dependent and poorly identified;
- actuator gain:  -8 % and +6 %: chamber geometry, fibre reinforcement and valve calibration;
- masses:         +5 % and -4 % (glue, tubing, markers);
- an unknown tip payload (0, 12 or 25 g in the paper's experiments), absent from the nominal model;
- valve dynamics (first-order lag and dead time) and mocap sampling, noise and latency, which the
  nominal model does not contain at all (see `valves.py`, `mocap.py`).
"""

from __future__ import annotations

from dataclasses import replace

from softarmd.model import ArmParams

STIFFNESS = (1.15, 0.90)
DAMPING = (1.30, 1.20)
ACTUATOR_GAIN = (0.92, 1.06)
MASS = (1.05, 0.96)


def true_params(payload_kg: float = 0.0, nominal: ArmParams | None = None) -> ArmParams:
    """The plant's parameters for `nominal` (default: the paper's arm) and a tip payload."""
    base = nominal or ArmParams.paper()
    segs = []
    for i, s in enumerate(base.segments):
        k = min(i, 1)  # segments beyond the second reuse the second's factors
        segs.append(replace(s, stiffness=s.stiffness * STIFFNESS[k],
                            damping=s.damping * DAMPING[k],
                            actuator_gain=s.actuator_gain * ACTUATOR_GAIN[k],
                            mass=s.mass * MASS[k]))
    return replace(base, segments=segs, payload_mass=payload_kg)
