"""The practitioners' baseline's gain search (law `static_pid`, docs/control.md): every
combination of a grid of `[controller.pid]` gains on one tuning cell (by default the rod plant's
slow circle without payload), each a run of the daemon's loop (`sim_loop.py`) with the daemon's
configuration carrying those gains; rows sorted by mean error. A run the daemon's checks
stopped says so in `end_state` and `faults` (its error then covers the cycles up to the fault).

    python -m sim_bus.experiments.gain_search --plant rod --grid 'Kp=10:14:20;Ki=2:5;Kd=0.4'
"""

from __future__ import annotations

import itertools
import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

from sim_bus.plant import PLANT_KINDS
from softarmd.daemon.config import DaemonConfig

TUNING_CELL = ("circle", "low", 0)  # trajectory, speed, payload g


def pid_config(gains: dict[str, float], cfg: DaemonConfig | None = None) -> DaemonConfig:
    """The daemon's configuration with these `[controller.pid]` fields (Kp, Ki, Kd, i_max)."""
    cfg = cfg or DaemonConfig.default()
    return replace(cfg, controller=replace(cfg.controller,
                                           pid=replace(cfg.controller.pid, **gains)))


def tuning_run(args: tuple[str, dict[str, float], tuple[str, str, int]]) -> dict:
    """One baseline run on one cell with these gains: the gains plus `RunLog.tracking()`."""
    from sim_bus.experiments.sim_loop import Scenario, run
    from softarmd.trajectory import paper_trajectory

    plant, gains, (traj, speed, load_g) = args
    log = run(Scenario(paper_trajectory(traj, speed), controller="PID",
                       payload_kg=load_g / 1000, plant=plant), cfg=pid_config(gains))
    row = {**gains, "plant": plant, "end_state": log.end_state, "faults": log.faults}
    if not (log.t >= log.path_start_s).any():  # stopped during the approach: no path error
        stopped = float(log.t[-1]) if log.t.size else 0.0
        return {**row, "mean_error_cm": math.inf, "stopped_at_s": round(stopped, 3)}
    return {**row, **{k: round(v, 4) for k, v in log.tracking().items()}}


def grid_points(grid: dict[str, tuple[float, ...]],
                base: dict[str, float] | None = None) -> list[dict[str, float]]:
    """Every combination of `grid`, each on top of `base` (fields not in the grid)."""
    return [{**(base or {}), **dict(zip(grid, vals, strict=True))}
            for vals in itertools.product(*grid.values())]


def tune_baseline(grid: dict[str, tuple[float, ...]], plant: str = "rod", workers: int = 2,
                  base: dict[str, float] | None = None,
                  cell: tuple[str, str, int] = TUNING_CELL) -> list[dict]:
    if plant not in PLANT_KINDS:
        raise ValueError(f"plant: must be one of {PLANT_KINDS}, got {plant!r}")
    jobs = [(plant, gains, cell) for gains in grid_points(grid, base)]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = list(pool.map(tuning_run, jobs))
    return sorted(rows, key=lambda r: r["mean_error_cm"])


def parse_grid(text: str) -> dict[str, tuple[float, ...]]:
    """'Kp=2:5:10;Ki=10' -> {"Kp": (2.0, 5.0, 10.0), "Ki": (10.0,)}."""
    out = {}
    for item in filter(None, (s.strip() for s in text.split(";"))):
        name, _, values = item.partition("=")
        out[name.strip()] = tuple(float(v) for v in values.split(":"))
    return out


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sim_bus.experiments.gain_search")
    ap.add_argument("--plant", choices=PLANT_KINDS, default="rod")
    ap.add_argument("--grid", required=True, help="e.g. 'Kp=10:14:20;Ki=2:5;Kd=0.4'")
    ap.add_argument("--base", default="", help="fixed gains, e.g. 'i_max=0.05'")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    base = {k: v[0] for k, v in parse_grid(a.base).items()}
    for row in tune_baseline(parse_grid(a.grid), a.plant, a.workers, base):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
