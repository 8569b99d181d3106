"""Real-time factor of the simulated arms (PCC and rod) at the 2 ms control step, one core.

Run from the repository root:  python benchmarks/bench_plant.py [--sim-s 10] [--sweep]
Each control step is what `softarm-sim` and the experiments do per cycle: the valves' output
of the paper's step input, `step(p, 0.002)`, then `frames_base()`, `q` and `dq`. Real-time
factor = simulated time / elapsed time (also given on the process CPU clock, which a busy
machine disturbs less). The process is pinned to one CPU. Target: rod >= 2x real time.

--sweep: the rod's links per segment and internal step against a fine reference (32 links,
0.1 ms): the largest tip deviation over the hanging arm's step response with 25 g, and the
real-time factor of each choice (docs/sim_bus.md gives the measured trade-off).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

STEP_S = 0.002
TARGET_RTF = 2.0


def drive(plant, steps: int, with_outputs: bool = True):
    """Run the step response; returns (wall s, cpu s, (steps, 3) tip positions)."""
    import numpy as np

    from sim_bus.experiments.model_compare import STEP_BAR
    from sim_bus.plant import ValveBank

    valves = ValveBank(len(STEP_BAR), dt=STEP_S)
    p_step = np.array(STEP_BAR)
    tips = np.zeros((steps, 3))
    w0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        plant.step(valves.step(p_step), STEP_S)
        if with_outputs:
            plant.frames_base()
            plant.q, plant.dq  # noqa: B018 - what the virtual plant reads every tick
        tips[k] = plant.tip_base()
    return time.perf_counter() - w0, time.process_time() - c0, tips


def rtf_rows(sim_s: float) -> list[tuple[str, float, float]]:
    from sim_bus.plant import make_plant, true_params

    steps = round(sim_s / STEP_S)
    rows = []
    for kind in ("pcc", "rod"):
        plant = make_plant(kind, true_params(0.025))
        drive(plant, min(200, steps))  # warm-up (and the compiled library's first load)
        plant.set_pcc([0.0, 0.0, 0.0, 0.0])
        wall, cpu, _ = drive(plant, steps)
        rows.append((kind, sim_s / wall, sim_s / cpu))
    return rows


def sweep_rows(sim_s: float) -> list[tuple[int, float, float, float]]:
    import numpy as np

    from sim_bus.plant import true_params
    from sim_bus.plant.rod import RodPlant
    from sim_bus.plant.rod_model import RodSettings

    steps = round(sim_s / STEP_S)
    params = true_params(0.025)
    _, _, ref = drive(RodPlant(params, settings=RodSettings(links=32, timestep_s=1e-4)), steps,
                      with_outputs=False)
    rows = []
    for links in (4, 6, 8, 10, 12, 16):
        for dt in (2e-3, 1e-3, 5e-4):
            _, cpu, tips = drive(RodPlant(params, settings=RodSettings(links, dt)), steps)
            dev = float(np.linalg.norm(tips - ref, axis=1).max())
            rows.append((links, dt, dev, sim_s / cpu))
    return rows


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=10.0, help="simulated seconds per plant")
    ap.add_argument("--sweep", action="store_true", help="also sweep the rod's links and step")
    args = ap.parse_args(argv)
    sim_s = max(0.5, min(args.sim_s, 600.0))
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    print(f"{platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.2f}, {sim_s:g} s simulated per plant, "
          f"step {STEP_S * 1e3:g} ms")
    print(f"{'plant':8s} {'RT factor (elapsed)':>20s} {'RT factor (CPU)':>16s}")
    ok = True
    for kind, rtf_wall, rtf_cpu in rtf_rows(sim_s):
        print(f"{kind:8s} {rtf_wall:20.1f} {rtf_cpu:16.1f}")
        if kind == "rod" and rtf_cpu < TARGET_RTF:
            ok = False
    print(f"target: rod >= {TARGET_RTF:g}x real time on the CPU clock: "
          f"{'met' if ok else 'NOT met'}")
    if args.sweep:
        print(f"\nrod links and internal step vs 32 links at 0.1 ms ({min(sim_s, 4.0):g} s "
              "step response, 25 g)")
        print(f"{'links':>5s} {'dt [ms]':>8s} {'max tip dev [mm]':>17s} {'RT factor (CPU)':>16s}")
        for links, dt, dev, rtf in sweep_rows(min(sim_s, 4.0)):
            print(f"{links:5d} {dt * 1e3:8.2f} {dev * 1e3:17.3f} {rtf:16.1f}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
