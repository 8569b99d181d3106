"""Retired: the daemon's loop (`sim_loop`) runs every simulation; kept for an existing import."""

from sim_bus.experiments.sim_loop import Scenario, run  # noqa: F401
