"""Recording benchmark: a 500 Hz cycle stream into MCAP on this machine.

The producer is paced on CLOCK_MONOTONIC like the control loop (absolute deadlines) and times
its slot() + fill + commit() per cycle. A short run without a recorder first gives the
baseline wake-up latency, so the writer thread's effect on the loop (GIL) is visible.

    .venv/bin/python benchmarks/bench_recording.py [--duration-s 20] [--rate-hz 500]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    import softarmd  # noqa: F401
except ImportError:  # run as a script from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from softarmd.recording import CycleLayout, Recorder, read_cycles, record_dtype


class Inputs:
    """What one cycle of the loop would hand the recorder, recomputed outside the timed part."""

    def __init__(self, layout: CycleLayout) -> None:
        self.body_position = np.zeros((layout.n_bodies, 3))
        self.body_quat = np.tile([0.0, 0.0, 0.0, 1.0], (layout.n_bodies, 1))
        self.q = np.zeros(layout.n_q)
        self.qd = np.zeros(layout.n_q)
        self.x = np.zeros(3)
        self.x_d = np.zeros(3)
        self.p_cmd = np.zeros(layout.n_chambers)
        self.p_meas = np.zeros(layout.n_chambers)
        self.a_hat = np.linspace(0.1, 1.0, layout.n_coeffs)
        self.b_hat = np.full(layout.n_q, 0.05)
        self.s = np.zeros(layout.n_q)

    def update(self, t: float) -> None:
        w = 2 * math.pi / 8.0
        c, s = math.cos(w * t), math.sin(w * t)
        self.x_d[:] = (0.06 * c, 0.06 * s, -0.25)
        self.x[:] = self.x_d
        self.x[0] += 0.003 * math.sin(3 * t)
        self.body_position[-1] = self.x
        self.body_position[1] = 0.5 * self.x
        self.q[:] = (c, s, 0.5 * c, 0.5 * s)[: len(self.q)] if len(self.q) == 4 else c
        self.p_cmd[:] = 0.7 + 0.3 * s
        self.p_meas[:] = self.p_cmd - 0.02
        self.s[:] = 0.01 * c


def fill(rec: np.void, inp: Inputs, i: int, t_ns: int, wake_ns: int, work_ns: int) -> None:
    rec["t_mono_ns"] = t_ns
    rec["cycle"] = i
    rec["wake_latency_ns"] = wake_ns
    rec["work_ns"] = work_ns
    rec["body_position"] = inp.body_position
    rec["body_quat_xyzw"] = inp.body_quat
    rec["q"] = inp.q
    rec["qd"] = inp.qd
    rec["x"] = inp.x
    rec["x_d"] = inp.x_d
    rec["pressure_cmd_bar"] = inp.p_cmd
    rec["pressure_meas_bar"] = inp.p_meas
    rec["a_hat"] = inp.a_hat
    rec["b_hat"] = inp.b_hat
    rec["s"] = inp.s
    rec["controller"] = 1
    rec["state"] = 2


def paced_run(
    duration_s: float, rate_hz: float, layout: CycleLayout, rec: Recorder | None
) -> dict[str, np.ndarray]:
    n = int(duration_s * rate_hz)
    period_ns = int(1e9 / rate_hz)
    wake = np.zeros(n, dtype=np.int64)
    cost = np.zeros(n, dtype=np.int64)
    inp = Inputs(layout)
    scratch = np.zeros((), record_dtype(layout))[()]  # stands in for a slot without a recorder
    t0 = time.monotonic_ns() + period_ns
    deadline = t0
    for i in range(n):
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        woke = time.monotonic_ns()
        wake[i] = woke - deadline
        inp.update((deadline - t0) / 1e9)
        c0 = time.perf_counter_ns()
        slot = rec.slot() if rec is not None else scratch
        if slot is not None:
            fill(slot, inp, i, deadline, int(wake[i]), int(cost[i - 1]) if i else 0)
            if rec is not None:
                rec.commit()
        cost[i] = time.perf_counter_ns() - c0
        deadline += period_ns
        if time.monotonic_ns() > deadline:  # overran: skip missed periods like the loop does
            deadline += ((time.monotonic_ns() - deadline) // period_ns + 1) * period_ns
    return {"wake": wake, "cost": cost}


def pct_us(v: np.ndarray) -> str:
    p50, p99, p999 = np.percentile(v, [50, 99, 99.9]) / 1e3
    return f"median {p50:7.1f}  p99 {p99:7.1f}  p99.9 {p999:7.1f}  max {v.max() / 1e3:7.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=500.0)
    ap.add_argument("--baseline-s", type=float, default=5.0)
    ap.add_argument("--foxglove-every", type=int, default=1)
    ap.add_argument("--dir", type=Path, default=None, help="keep the files here")
    args = ap.parse_args(argv)
    layout = CycleLayout(n_bodies=3, n_q=4, n_chambers=6, n_coeffs=12)
    print(
        f"record: {record_dtype(layout).itemsize} bytes, layout {layout.n_bodies} bodies, "
        f"n_q {layout.n_q}, {layout.n_chambers} chambers, {layout.n_coeffs} coefficients"
    )

    base = paced_run(args.baseline_s, args.rate_hz, layout, None)
    print(f"\nbaseline, no recorder, {args.baseline_s:g} s at {args.rate_hz:g} Hz [us]")
    print(f"  wake-up latency   {pct_us(base['wake'])}")
    print(f"  fill only         {pct_us(base['cost'])}")

    with tempfile.TemporaryDirectory() as tmp:
        out = args.dir or Path(tmp)
        rec = Recorder(out, layout, foxglove_every=args.foxglove_every)
        rec.start()
        rec.event("state", "ARMED -> RUNNING", {"trajectory": "circle"})
        cpu0, w0 = rec.writer_cpu_s() or 0.0, time.monotonic()
        run = paced_run(args.duration_s, args.rate_hz, layout, rec)
        cpu1, w1 = rec.writer_cpu_s() or 0.0, time.monotonic()
        c0 = time.monotonic()
        rec.close()
        close_s = time.monotonic() - c0
        size = sum(f.stat().st_size for f in rec.files)
        r0 = time.monotonic()
        back = read_cycles(out)
        read_s = time.monotonic() - r0
        n = len(run["wake"])
        print(
            f"\nrecording, {args.duration_s:g} s at {args.rate_hz:g} Hz = {n} cycles, "
            f"foxglove views every {args.foxglove_every} cycle(s) [us]"
        )
        print(f"  wake-up latency   {pct_us(run['wake'])}")
        print(f"  slot+fill+commit  {pct_us(run['cost'])}")
        print(
            f"  dropped {rec.dropped}, written {rec.written}, lost {rec.lost}, "
            f"read back {len(back.get('cycle', []))}, error {rec.error}"
        )
        print(
            f"  writer CPU {cpu1 - cpu0:.2f} s over {w1 - w0:.1f} s = "
            f"{100 * (cpu1 - cpu0) / (w1 - w0):.1f} % of one core"
        )
        raw = n * (record_dtype(layout).itemsize + 4)
        rate_kbs = size / (w1 - w0) / 1e3
        print(
            f"  files {size / 1e6:.2f} MB in {len(rec.files)}: {rate_kbs:.0f} kB/s, "
            f"{size / n:.0f} B/cycle ({100 * size / raw:.0f} % of the raw cycle record alone)"
        )
        print(
            f"  close() {close_s * 1e3:.0f} ms, read_cycles {read_s:.2f} s "
            f"({n / read_s / 1e3:.0f} k cycles/s)"
        )
        ok = rec.dropped == 0 and len(back.get("cycle", [])) == n
    print("\nPASS: no drops, every cycle read back" if ok else "\nFAIL: drops or missing cycles")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
