"""Speed of the offline harness (sim_bus/experiments/sim_loop.py): the daemon's loop on a simulated
clock around each plant, as `softarm table2` runs it. Figures in CPU time of this process, so a
busy shared machine changes the wall time but not them.

    python benchmarks/bench_sim_loop.py [--seconds 20] [--plants pcc,rod]

Target: a full `softarm table2` (3 controllers x 24 cells, 1770 s simulated per plant) within
~3 min on 2 cores, i.e. at least 1770 / 360 = 4.9 simulated seconds per CPU second.
"""

from __future__ import annotations

import argparse
import time

TABLE_SIM_S = 1770.0  # 3 controllers x 3 loads x (49.0 + 38.6 + 69.3 + 39.9) s
TARGET_SIM_PER_CPU = TABLE_SIM_S / (2 * 180.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per plant")
    ap.add_argument("--plants", default="pcc,rod")
    args = ap.parse_args()
    from sim_bus.experiments.sim_loop import Scenario, run
    from softarmd.trajectory import Trajectory, circle

    full = circle("low")

    def head(seconds: float) -> Trajectory:
        n = int(seconds / full.dt) + 1
        return Trajectory(full.name, full.dt, full.x[:n], full.v[:n], full.a[:n],
                          full.path_start_s)

    traj = head(args.seconds)
    run(Scenario(head(0.2)))  # compiled libraries loaded (or built) before timing
    for plant in args.plants.split(","):
        cpu0, wall0 = time.process_time(), time.monotonic()
        log = run(Scenario(traj, controller="AC", plant=plant))
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        sim_s = float(log.t[-1])
        rate = sim_s / cpu
        print(f"{plant}: {sim_s:.1f} s simulated in {cpu:.1f} s CPU ({wall:.1f} s wall): "
              f"{rate:.2f} sim s per CPU s, {1e6 * cpu / (sim_s * 500):.0f} us per 2 ms cycle; "
              f"full table2 ~{TABLE_SIM_S / rate / 2:.0f} s on 2 idle cores "
              f"(target {TARGET_SIM_PER_CPU:.1f} sim s per CPU s: "
              f"{'met' if rate >= TARGET_SIM_PER_CPU else 'missed'})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
