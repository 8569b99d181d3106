"""Loop timing of softarmd against a bare absolute-deadline loop, end-to-end latency, CPU share.

This machine is a VM with multi-millisecond wake-up tails of its own, so the daemon's figures
are given next to a bare loop measured in the same run: the same DeadlineSleeper, rate and
thread setup, doing no work. Then the daemon runs with the virtual plant (in this process,
python-can virtual bus, loopback Zenoh), armed and tracking the circle for the duration.

    python benchmarks/bench_loop.py [--duration-s 600] [--rate-hz 500]

Targets (issue): daemon p99 wake-up latency <= 1.5 x the bare loop's p99; overruns <= 2 x the
bare loop's missed wake-ups; the cycle's own work <= 10 % of the period; end-to-end p99
(mocap publication -> the CAN frame that answers it) <= one period + 1 ms.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def bare_loop(duration_s: float, rate_hz: float) -> dict:
    from softarmd.daemon.rt import DeadlineSleeper

    period = int(1e9 / rate_hz)
    n = int(duration_s * rate_hz)
    wake = np.zeros(n, dtype=np.int64)
    missed = 0
    out = {}

    def run() -> None:
        nonlocal missed
        s = DeadlineSleeper()
        deadline = time.monotonic_ns() + period
        for i in range(n):
            s.sleep_until(deadline)
            now = time.monotonic_ns()
            wake[i] = now - deadline
            deadline += period
            if now > deadline:
                lost = (now - deadline) // period + 1
                missed += lost
                deadline += (lost - 1) * period
        out["missed"] = missed

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return {"wake_ns": wake, "missed": out["missed"]}


def daemon_run(duration_s: float, rate_hz: float, port: int) -> dict:
    from sim_bus.config import SimConfig
    from sim_bus.plant import MocapConfig
    from sim_bus.virtual_plant import VirtualPlant
    from softarmd.daemon.config import DaemonConfig
    from softarmd.daemon.daemon import Daemon
    from softarmd.recording import read_cycles
    from softarmd.wire.keys import WireKeys
    from softarmd.wire.rpc import CommandClient
    from softarmd.wire.session import open_session

    tmp = Path(tempfile.mkdtemp(prefix="softarm-bench-"))
    cfg = DaemonConfig.default()
    cfg = replace(cfg, loop=replace(cfg.loop, rate_hz=rate_hz),
                  can=replace(cfg.can, interface="virtual", channel="softarm-bench"),
                  zenoh=replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
                  recording=replace(cfg.recording, directory=tmp))
    endpoint = f"tcp/127.0.0.1:{port}"
    daemon = Daemon(cfg)
    # Mocap latency 0: publication = capture, so write time - source time is end-to-end.
    plant = VirtualPlant(SimConfig.from_daemon(cfg, payload_kg=0.025,
                                               mocap=MocapConfig(latency_s=0.0)))
    daemon.start()
    plant.start()
    sess = open_session(connect=[endpoint], mode="client")
    client = CommandClient(sess, WireKeys(cfg.zenoh.prefix, 2))
    try:
        t_end = time.monotonic() + 20
        while not client.call("arm").ok and time.monotonic() < t_end:
            time.sleep(0.2)
        t_stop = time.monotonic() + duration_s
        faults = 0
        while time.monotonic() < t_stop:
            state = client.call("status").data["state"]
            if state == "ARMED":
                client.call("run", trajectory="circle", speed="high", timeout_s=5.0)
            elif state in ("FAULT", "ESTOP"):  # count it, then carry on measuring
                faults += 1
                client.call("reset")
                client.call("arm")
            time.sleep(0.5)
    finally:
        sess.close()
        daemon.stop()
        plant.close()
    cyc = read_cycles(tmp)
    lp = daemon.loop
    k = min(lp.e2e_count, len(lp.e2e_ns))
    return {"wake_ns": cyc["wake_latency_ns"], "work_ns": cyc["work_ns"],
            "overruns": int(lp.overruns), "e2e_ns": lp.e2e_ns[:k].copy(),
            "cpu_share": lp.cpu_share, "cycles": len(cyc["cycle"]), "faults": faults}


def stats_us(ns: np.ndarray) -> str:
    v = np.asarray(ns, float) / 1e3
    p50, p99, p999 = np.percentile(v, [50, 99, 99.9])
    return f"median {p50:8.1f}  p99 {p99:8.1f}  p99.9 {p999:8.1f}  max {v.max():9.1f} us"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=30.0)
    ap.add_argument("--rate-hz", type=float, default=500.0)
    ap.add_argument("--port", type=int, default=7491)
    a = ap.parse_args()
    period_us = 1e6 / a.rate_hz
    print(f"loop timing at {a.rate_hz:.0f} Hz, {a.duration_s:.0f} s each")
    bare = bare_loop(a.duration_s, a.rate_hz)
    print(f"  bare loop    wake-up {stats_us(bare['wake_ns'])}, missed {bare['missed']}")
    d = daemon_run(a.duration_s, a.rate_hz, a.port)
    print(f"  softarmd     wake-up {stats_us(d['wake_ns'])}, overruns {d['overruns']}")
    print(f"  softarmd     work    {stats_us(d['work_ns'])} "
          f"({100 * np.median(d['work_ns']) / 1e3 / period_us:.1f} % of the period median, "
          f"{100 * np.percentile(d['work_ns'], 99) / 1e3 / period_us:.1f} % p99)")
    if d["e2e_ns"].size:
        print(f"  end-to-end   mocap publication -> CAN frame: {stats_us(d['e2e_ns'])}")
    print(f"  loop thread CPU share {100 * d['cpu_share']:.1f} % of one core; "
          f"{d['cycles']} cycles recorded; {d['faults']} faults (reset and re-armed)")
    p99_ratio = np.percentile(d["wake_ns"], 99) / max(1.0, np.percentile(bare["wake_ns"], 99))
    print(f"  p99 ratio daemon/bare {p99_ratio:.2f} (target <= 1.5); overruns "
          f"{d['overruns']} vs bare missed {bare['missed']} (target <= 2x)")


if __name__ == "__main__":
    main()
