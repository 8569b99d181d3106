"""How much mocap latency the controller tolerates: a hold with a payload added midway, run by
the daemon's loop (`sim_loop.py`) at each of a series of capture -> delivery latencies.

    python -m sim_bus.experiments.latency_margin [--plant rod] [--latency-ms 8,12,16,24]

The estimator predicts each sample to the control instant from its capture stamp, which
compensates a latency only as far as a constant-velocity prediction holds: beyond some latency
the loop (with the valves' own lag and dead time) oscillates. At the hold point below the hold
never saturates a chamber while it is stable, so `saturated_fraction` above OSCILLATING tells
an oscillation from a merely larger error. One JSON row per latency.
"""

from __future__ import annotations

import json

import numpy as np

from sim_bus.experiments.sim_loop import Scenario, run
from sim_bus.plant import PLANT_KINDS
from sim_bus.plant.mocap import MocapConfig
from softarmd.trajectory.paths import waypoints

HOLD_POINT_M = (0.10, 0.0, -0.23)  # the integration suites' hold point (tests/integration)
OSCILLATING = 0.01  # share of the path's cycles with a chamber at the ceiling


def _stats(err_cm: np.ndarray) -> dict[str, float]:
    return {"mean_cm": float(err_cm.mean()), "p95_cm": float(np.percentile(err_cm, 95)),
            "max_cm": float(err_cm.max())}


def hold_at_latency(latency_s: float, plant: str = "pcc", hold_s: float = 16.0,
                    change_after_s: float = 4.0, load_g: float = 25.0,
                    controller: str = "AC") -> dict:
    """One hold of `hold_s` at HOLD_POINT_M, `load_g` added `change_after_s` into it, with the
    mocap's latency at `latency_s`: the error before the change, in the `change_after_s` after
    it and in the hold's last `change_after_s`."""
    if not 0 <= latency_s <= 1.0:
        raise ValueError(f"latency_s: must be in [0, 1] s, got {latency_s!r}")
    if not 0 < 3 * change_after_s <= hold_s:
        raise ValueError(f"hold_s ({hold_s}) must hold three windows of change_after_s "
                         f"({change_after_s})")
    p = np.array(HOLD_POINT_M)
    traj = waypoints(np.array([p, p]), np.array([0.0, hold_s]))
    t_change = traj.path_start_s + change_after_s
    log = run(Scenario(traj, controller=controller, plant=plant,
                       mocap=MocapConfig(latency_s=latency_s),
                       payload_change=(t_change, load_g / 1000)))
    t = log.t - log.path_start_s
    err = np.linalg.norm(log.x - log.x_d, axis=1) * 100.0
    w = change_after_s
    sat = float(log.saturated[t >= 0].mean())
    return {"plant": plant, "controller": controller, "latency_ms": latency_s * 1e3,
            "load_g": load_g, "before": _stats(err[(t >= 0) & (t < w)]),
            "after_change": _stats(err[(t >= w) & (t < 2 * w)]),
            "last": _stats(err[t >= hold_s - w]), "saturated_fraction": sat,
            "oscillating": sat > OSCILLATING, "end_state": log.end_state, "faults": log.faults}


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sim_bus.experiments.latency_margin")
    ap.add_argument("--plant", choices=PLANT_KINDS, default="pcc")
    ap.add_argument("--latency-ms", default="8,12,14,16,20,24",
                    help="comma-separated capture -> delivery latencies [ms]")
    ap.add_argument("--load", type=float, default=25.0, help="g added")
    a = ap.parse_args(argv)
    try:
        latencies = [float(v) / 1e3 for v in a.latency_ms.split(",")]
    except ValueError:
        ap.error(f"--latency-ms: comma-separated numbers, got {a.latency_ms!r}")
    for lat in latencies:
        print(json.dumps(hold_at_latency(lat, a.plant, load_g=a.load)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
