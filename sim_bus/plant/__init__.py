"""The simulated arm: true dynamics, valves and mocap, standing in for the hardware."""

from sim_bus.plant.arm import ArmPlant
from sim_bus.plant.mocap import MocapConfig, MocapFrame, MocapModel
from sim_bus.plant.truth import true_params
from sim_bus.plant.valves import ValveBank

__all__ = ["ArmPlant", "MocapConfig", "MocapFrame", "MocapModel", "ValveBank", "true_params"]
