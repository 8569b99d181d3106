"""A payload added mid-path (issue 11: 0 -> 25 g, AC back within 1.5x its steady error in
<= 5 s), run by the daemon's loop (`sim_loop.py`), and how a recovery is judged.

    python -m sim_bus.experiments.payload_step [--plant rod] [--after 15] [--load 25]
"""

from __future__ import annotations

import json

import numpy as np

from sim_bus.experiments.sim_loop import RunLog, Scenario, run
from sim_bus.plant import PLANT_KINDS
from softarmd.trajectory import Trajectory, paper_trajectory

RECOVERY_FACTOR = 1.5
WINDOW_S = 0.5  # error averaged over this window when judging the recovery


def recovery(log: RunLog, t_change: float, steady_s: float | None = None,
             window_s: float = WINDOW_S, factor: float = RECOVERY_FACTOR) -> dict:
    """steady_cm: the mean error over the `steady_s` before the change (None: from the path's
    start); the error after the change in consecutive `window_s` means; recovered_s: the end
    of the last window above factor x steady (0: none was)."""
    err = np.linalg.norm(log.x - log.x_d, axis=1) * 100.0
    start = log.path_start_s if steady_s is None else t_change - steady_s
    steady = float(err[(log.t >= start) & (log.t < t_change)].mean())
    w = round(window_s / float(log.t[1] - log.t[0]))
    after = err[log.t >= t_change]
    means = np.array([after[i:i + w].mean() for i in range(0, after.size - w + 1, w)])
    bad = np.flatnonzero(means > factor * steady)
    return {"steady_cm": steady, "peak_cm": float(after.max()),
            "worst_window_cm": float(means.max()), "windows": int(means.size),
            "recovered_s": 0.0 if bad.size == 0 else float((bad[-1] + 1) * window_s)}


def truncated(traj: Trajectory, path_s: float) -> Trajectory:
    """`traj` up to `path_s` seconds of its path (after the approach)."""
    n = min(traj.x.shape[0], int((traj.path_start_s + path_s) / traj.dt) + 1)
    return Trajectory(traj.name, traj.dt, traj.x[:n], traj.v[:n], traj.a[:n], traj.path_start_s)


def payload_step(plant: str = "rod", change_after_s: float = 15.0, load_g: float = 25.0,
                 path_s: float | None = None, steady_s: float | None = 5.0,
                 controller: str = "AC", tip_source: str = "measured") -> dict:
    """`controller` on the slow circle from 0 g, `load_g` added `change_after_s` into the path;
    the path cut at `path_s` (None: the whole path)."""
    traj = paper_trajectory("circle", "low")
    if path_s is not None:
        traj = truncated(traj, path_s)
    t_change = traj.path_start_s + change_after_s
    log = run(Scenario(traj, controller=controller, plant=plant, tip_source=tip_source,
                       payload_change=(t_change, load_g / 1000)))
    return {"plant": plant, "controller": controller, "load_g": load_g,
            **recovery(log, t_change, steady_s), **log.tracking(),
            "end_state": log.end_state, "faults": log.faults}


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sim_bus.experiments.payload_step")
    ap.add_argument("--plant", choices=PLANT_KINDS, default="rod")
    ap.add_argument("--after", type=float, default=15.0, help="s into the path")
    ap.add_argument("--load", type=float, default=25.0, help="g added")
    ap.add_argument("--path", type=float, default=None, help="s of path to run (default all)")
    ap.add_argument("--tip", choices=("measured", "model"), default="measured")
    a = ap.parse_args(argv)
    print(json.dumps(payload_step(a.plant, a.after, a.load, a.path, tip_source=a.tip)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
