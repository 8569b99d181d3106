"""The loop's compiled calls through their C commit (softarmd/model/native.py,
softarmd/daemon/cycle_step.py) against the same steps at interpreter level, same run.

    python benchmarks/bench_hot_path.py [--n 3000] [--sleep-us 1800]

Each is timed back to back (hot) and after a sleep of --sleep-us before each call, as the loop
sleeps between cycles (colder caches): the control law with its commit (Controller.step on
the loop's bound buffers), the estimator's evaluation with its commit, and the cycle's whole
compiled part: as the loop makes it (one cycle step: estimator, trajectory row, law, commit,
tail) and as separate calls (the estimator, the row, Controller.step, the finite check, the
tail as a call of its own).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def timed(fn, n: int, sleep_s: float) -> tuple[float, float]:
    clock = time.perf_counter_ns
    out = []
    for _ in range(n):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = clock()
        fn()
        out.append(clock() - t0)
    out.sort()
    return statistics.median(out) / 1e3, out[int(0.99 * (len(out) - 1))] / 1e3


def build(python: bool):
    """A loop's controller, estimator and tail, compiled commits or Python ones."""
    from unittest import mock

    from sim_bus.experiments.sim_loop import Scenario, SimLoop, scenario_config
    from sim_bus.plant import make_plant, true_params
    from softarmd.daemon import cycle_step
    from softarmd.model import native
    from softarmd.trajectory import circle

    patches = [mock.patch.object(native, "_call_helper", lambda: None),
               mock.patch.object(cycle_step, "_compiled", lambda: None)] if python else []
    for p in patches:
        p.start()
    try:
        cfg = scenario_config(Scenario(circle("high")))
        sim = SimLoop(cfg, make_plant("pcc", true_params(0.0, cfg.arm.params())))
    finally:
        for p in patches:
            p.stop()
    sim.start()
    sim.arm()
    sim.run(circle("high"))
    sim.cycles(100)
    return sim.loop


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--sleep-us", type=float, default=1800.0)
    a = ap.parse_args()
    loops = {"C commit": build(False), "Python": build(True)}
    t = [time.time_ns()]

    def est(lp):
        def go():
            t[0] += 2_000_000  # a new instant: one evaluation each call
            lp.estimator.estimate_into(t[0], lp.q, lp.dq)
            lp.estimator.tip_into(t[0], lp.tip)
        return go

    from softarmd.daemon.cycle_step import ESTIMATE, LAW, RUNNING, TIP

    def one_step(lp):
        def go():
            t[0] += 2_000_000
            lp.estimator.prepare(t[0])
            lp._step(ESTIMATE | LAW | TIP | RUNNING, 1.0)
        return go

    def separate(lp):
        def go():
            t[0] += 2_000_000
            lp.estimator.estimate_into(t[0], lp.q, lp.dq)
            lp.trajectory.sample_into(1.0, lp.ref)
            res = lp.controller.step(lp.q, lp.dq, lp.ref, lp.tip)
            all(map(math.isfinite, res.p_bar.tolist()))
            lp._step(TIP | RUNNING)  # the tail, as a call of its own
        return go

    cases = {
        "control law + commit": lambda lp: lambda: lp.controller.step(lp.q, lp.dq, lp.ref,
                                                                      lp.tip),
        "estimator + commit": est,
        "cycle step, one call": one_step,
        "same, separate calls": separate,
    }
    print(f"hot-path pieces, {a.n} calls each (median / p99 us)")
    for sleep_s, label in ((0.0, "hot"), (a.sleep_us * 1e-6, f"after {a.sleep_us:.0f} us")):
        for case, make in cases.items():
            row = []
            for kind, lp in loops.items():
                med, p99 = timed(make(lp), a.n, sleep_s)
                row.append(f"{kind} {med:6.1f} / {p99:6.1f}")
            print(f"  {label:14s} {case:22s} " + "   ".join(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
