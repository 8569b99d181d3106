"""Loop timing of softarmd against a bare absolute-deadline loop, in the same run.

    python benchmarks/bench_loop.py [--duration-s 60] [--rate-hz 500] [--load] [--fifo]

The daemon is measured as a lab runs it: its real-time core in its own process, the virtual
plant as a separate process (`python -m sim_bus.main`), CAN between them on python-can's
`udp_multicast` inside a private network namespace this benchmark makes for itself
(`unshare -n`, or `-rn` without root: loopback up, multicast on `lo` only; it re-executes
itself there), Zenoh on loopback. The plant's mocap has no modelled latency; it logs when it
hands each frame to its publisher (`--publication-log`; each capture is one sample on
mocap/frame unless `--mocap-wire bodies`), and the end-to-end latency is counted from
there to the CAN frame that answers it (joined on the frame's source stamp, which the core
keeps per answered frame). The time from the capture stamp is printed too: it adds the
plant's own wake-up and capture. The daemon
is armed and tracks the high-speed circle for the whole duration, re-run whenever it ends,
while the planner worker plans a new star trajectory every --plan-every-s (what a `run`
command costs the daemon; a plan due while the last is still planning is counted, not started,
and the run goes on). The daemon keeps the lab's 50 ms limits (mocap staleness, the
node's watchdog).

The bare loop is the same wait (loop.idle's) at the same rate doing nothing, in a process of its
own, measured right before the daemon. `--load` keeps one core busy with an unrelated process
(a Python busy loop) during both; `--fifo` runs both loops (and the plant, below the daemon's
processes: sim_bus.main.PLANT_FIFO_PRIORITY) as SCHED_FIFO where permitted. `--cpu N` gives
CPU N to the core (`loop.cpu`) and to the bare loop, and keeps the plant, the companion (the
daemon does, for `loop.cpu`) and the load off it: a lab host's isolated CPU (isolcpus), on a
host this small. `--idle poll` (with `--cpu`) sets `loop.idle = "poll"` and makes the bare
loop and the CAN I/O replay wait the same way.

Targets (issue 9): wake-up p99 <= 1.5x the bare loop's; overruns <= 2x the bare loop's missed
+ 10; cycle work median <= 50 us, p99 <= 200 us; mocap publication -> CAN frame p99 <= one
period + 1 ms; no fault.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GROUP = "239.74.163.2"
HOLD = ("ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"")
HOG = "while True: pass"
# A command's reply comes within milliseconds; 120 s only bounds a wedged daemon. Plans are
# not waited on: a star plans in about 3 s, but in a slow phase of a shared host it took 30 s.
REPLY_WAIT_S = 120.0
SENTINEL_ABOVE_CORE = 10  # --sentinels: their SCHED_FIFO priority above the core's


def _in_private_netns() -> bool:
    from drivers.netns import confinement_problem

    return confinement_problem() is None


def _reexec_in_netns() -> int:
    unshare = ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        sys.exit("bench_loop: needs unshare(1) and ip(8) to make its network namespace")
    argv = [*unshare, "sh", "-c", HOLD, sys.executable, *sys.argv]
    return subprocess.call(argv)


LOOP = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from softarmd.daemon.rt import apply_realtime, make_sleeper
dur, rate, fifo = float(sys.argv[2]), float(sys.argv[3]), sys.argv[4] == "1"
cpu, idle, out = int(sys.argv[5]), sys.argv[6], sys.argv[7]
drv = None
if len(sys.argv) > 8:  # the CAN I/O replay: the driver's poll and write are each cycle's work
    from drivers.protocol import gripper_every
    from drivers.valve_driver import ValveBusConfig, ValveDriver
    n = int(sys.argv[9])
    drv = ValveDriver(ValveBusConfig(interface="udp_multicast", channel=sys.argv[8],
                                     n_chambers=n, gripper_every=gripper_every(rate)))
    p = np.full(n, 0.3)
notes = apply_realtime(sched_fifo=fifo, priority=80, cpu=cpu, mlockall=fifo)
period = int(1e9 / rate)
n_cycles = int(dur * rate)
wake = np.zeros(n_cycles, dtype=np.int64)
work = np.zeros(n_cycles, dtype=np.int64)
missed = 0
s = make_sleeper(idle, period)
deadline = time.monotonic_ns() + period
for i in range(n_cycles):
    s.sleep_until(deadline)
    now = time.monotonic_ns()
    wake[i] = now - deadline
    if drv is not None:
        t0 = time.perf_counter_ns()
        drv.poll(now)
        drv.write(p)
        work[i] = time.perf_counter_ns() - t0
    deadline += period
    end = time.monotonic_ns()
    if end > deadline:
        lost = (end - deadline) // period + 1
        missed += lost
        deadline += (lost - 1) * period
np.savez(out, wake=wake, work=work)
info = {"missed": int(missed), "notes": notes}
if drv is not None:
    c = drv.counters
    info.update(tx=c["tx_ok"] / n_cycles, rx=c["rx_frames"] / n_cycles)
    drv.close()
print(json.dumps(info))
"""


def deadline_loop(duration_s: float, rate_hz: float, fifo: bool, cpu: int, idle: str,
                  tmp: Path, can: tuple[str, int] | None = None) -> tuple[dict, dict]:
    """The bare absolute-deadline loop in a process of its own (the daemon's wait, SCHED_FIFO
    80, CPU `cpu`); with `can` (group, chambers) each cycle's work is the ValveDriver's poll
    and write. Returns its arrays (wake, work: ns per cycle) and its info (missed, notes, and
    frames per cycle with `can`)."""
    out = tmp / "loop.npz"
    extra = [can[0], str(can[1])] if can is not None else []
    proc = subprocess.run([sys.executable, "-c", LOOP, str(ROOT), str(duration_s), str(rate_hz),
                           "1" if fifo else "0", str(cpu), idle, str(out), *extra],
                          capture_output=True, text=True, check=True)
    with np.load(out) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(proc.stdout.strip().splitlines()[-1])


def bare_loop(duration_s: float, rate_hz: float, fifo: bool, tmp: Path, cpu: int,
              idle: str) -> dict:
    arrays, info = deadline_loop(duration_s, rate_hz, fifo, cpu, idle, tmp)
    return {"wake_ns": arrays["wake"], "missed": info["missed"], "notes": info["notes"]}


# The plant's clock against the host's [ppm]. On the host's own clock the plant's 1 ms steps
# keep a fixed phase to the core's period all run, so a 120 Hz mocap's frames land at two
# phases only and the run's e2e figure depends on which two it drew; 100 ppm (a crystal's
# tolerance) sweeps the whole 2 ms period every 20 s, as a lab's mocap on its own clock does.
PLANT_CLOCK_PPM = 100.0


def _sim_toml(mocap_wire: str) -> str:
    return (f"[node]\nwatchdog_s = 0.05\n\n[timing]\nstep_s = 0.001\n"
            f"clock_ppm = {PLANT_CLOCK_PPM}\n\n"
            f"[mocap]\nlatency_s = 0.0\nseed = 1\nwire = \"{mocap_wire}\"\n")


def steal_ms() -> list[float]:
    """Per CPU, the time the hypervisor ran something else on it (/proc/stat steal) [ms]: a
    virtual machine's stall that no scheduling inside it can prevent."""
    tick_ms = 1000.0 / os.sysconf("SC_CLK_TCK")
    out = []
    with open("/proc/stat") as f:
        for line in f:
            parts = line.split()
            if parts[0].startswith("cpu") and parts[0] != "cpu":
                out.append(int(parts[8]) * tick_ms if len(parts) > 8 else 0.0)
    return out


def steal_note(before: list[float], after: list[float]) -> str:
    stolen = [b - a for a, b in zip(before, after, strict=True)]
    if not any(stolen):
        return ""
    return "; steal " + ", ".join(f"CPU {i} {ms:.0f} ms" for i, ms in enumerate(stolen))


def _off_cpu(cpu: int):
    """preexec_fn keeping a child off the loop's CPU (what isolcpus does for a lab's host)."""
    if cpu < 0:
        return None
    others = set(range(os.cpu_count() or 1)) - {cpu}
    return lambda: os.sched_setaffinity(0, others)


def _sentinels():
    """The host's stall sentinels, above the core's (and the bare loop's) priority."""
    from sim_bus.experiments.host_stalls import HostSentinels
    from softarmd.daemon.config import DaemonConfig

    return HostSentinels(DaemonConfig.default().loop.priority + SENTINEL_ABOVE_CORE)


def daemon_run(duration_s: float, rate_hz: float, port: int, fifo: bool, plan_every_s: float,
               tmp: Path, flood_hz: float = 0.0, cpu: int = -1, idle: str = "sleep",
               mocap_wire: str = "frame", sentinels: bool = False) -> dict:
    from sim_bus.main import PLANT_FIFO_PRIORITY
    from softarmd.daemon.config import DaemonConfig
    from softarmd.daemon.daemon import Daemon
    from softarmd.daemon.faults import fault_names
    from softarmd.daemon.planner import PlanRequest
    from softarmd.recording import read_cycles
    from softarmd.wire import commands as wc

    rec = tmp / "recording"
    cfg = DaemonConfig.default()
    cfg = replace(cfg, loop=replace(cfg.loop, rate_hz=rate_hz, sched_fifo=fifo, mlockall=fifo,
                                    cpu=cpu, idle=idle),
                  can=replace(cfg.can, interface="udp_multicast", channel=GROUP),
                  zenoh=replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
                  recording=replace(cfg.recording, directory=rec))
    cfg_path, sim_path = tmp / "softarm.toml", tmp / "sim.toml"
    cfg_path.write_text(cfg.to_toml())
    sim_path.write_text(_sim_toml(mocap_wire))
    pub_log = tmp / "publications.npy"
    plant_argv = [sys.executable, "-m", "sim_bus.main", "--config", str(cfg_path),
                  "--sim-config", str(sim_path), "--can", f"udp_multicast:{GROUP}",
                  "--connect", f"tcp/127.0.0.1:{port}", "--payload-g", "25",
                  "--publication-log", str(pub_log)]
    if fifo and shutil.which("chrt") and os.geteuid() == 0:
        plant_argv = ["chrt", "-f", str(PLANT_FIFO_PRIORITY), *plant_argv]
    daemon = Daemon(cfg)
    plant = subprocess.Popen(plant_argv, cwd=ROOT, stdin=subprocess.DEVNULL,
                             preexec_fn=_off_cpu(cpu),
                             stdout=(tmp / "plant.out").open("w"),
                             stderr=(tmp / "plant.err").open("w"))
    h = daemon.handler

    def call(cmd):
        r = h(cmd)
        return r.result(timeout=REPLY_WAIT_S) if hasattr(r, "result") else r

    plans = late = 0  # plans finished; plans due while the last was still planning
    planning = None
    flood = host = None
    try:
        if sentinels:  # inside the try: a sentinel that fails to start stops the plant too
            host = _sentinels()
        daemon.start()
        t_end = time.monotonic() + 60
        while not call(wc.Arm()).ok and time.monotonic() < t_end:
            time.sleep(0.2)
        if flood_hz > 0:  # status queries from a client process, as bench_command_path's
            from bench_command_path import FLOOD  # this script's directory is on sys.path
            flood = subprocess.Popen([sys.executable, "-c", FLOOD, f"tcp/127.0.0.1:{port}",
                                      cfg.zenoh.prefix, str(flood_hz), str(duration_s)],
                                     cwd=ROOT, stdout=subprocess.PIPE, text=True,
                                     preexec_fn=_off_cpu(cpu))
        t_stop = time.monotonic() + duration_s
        next_plan = time.monotonic() + plan_every_s
        while time.monotonic() < t_stop:
            state = daemon.state.name
            if state == "ARMED":
                call(wc.RunCircle("high"))
            elif state in ("FAULT", "ESTOP"):  # count it, then carry on measuring
                call(wc.Reset())
                call(wc.Arm())
            if planning is not None and planning.done():
                planning.result()  # a planner error ends the run: it is a daemon bug
                planning, plans = None, plans + 1
            if plan_every_s > 0 and time.monotonic() >= next_plan:
                next_plan = time.monotonic() + plan_every_s
                if planning is not None:  # the next starts when this one ends: measure on
                    late += 1
                elif state == "RUNNING":  # not in the way of the circle's own re-run
                    planning = daemon.planner.submit(PlanRequest(
                        "star", "high", base_rotation=tuple(map(
                            tuple, daemon.loop.R_wb.tolist())),
                        base_position=tuple(daemon.loop.p_wb.tolist())))
            time.sleep(0.2)
        flood_counts = json.loads(flood.communicate(timeout=60)[0].splitlines()[-1]) \
            if flood is not None else None
    finally:
        if flood is not None and flood.poll() is None:
            flood.kill()
        daemon.stop()
        plant.terminate()
        plant.wait(10)
        if host is not None:
            host.stop()
    cyc = read_cycles(rec)
    mask = cyc["fault_mask"].astype(np.int64)
    new = np.flatnonzero(mask[1:] & ~mask[:-1])
    faults = [", ".join(fault_names(int(mask[i + 1] & ~mask[i]))) for i in new]
    publications = np.load(pub_log)
    lp = daemon.loop
    counters = lp.interface_counters()["valve_counters"]
    k = min(lp.e2e_count, len(lp.e2e_ns))
    e2e, rx_to_can = lp.e2e_ns[:k].copy(), lp.rx_to_can_ns[:k].copy()
    src = lp.e2e_src_ns[:k].copy()
    found, delay = publication_delay(src, publications)
    attribution: dict | str | None = None  # a str: why no sentinel ran
    if host is not None:
        attribution = attribute(cyc, new + 1, faults, host, publications, round(1e9 / rate_hz),
                                round(cfg.limits.mocap_stale_s * 1e9),
                                src[found] + delay, src[found] + e2e[found]) \
            if host.running else host.why_not
    return {"wake_ns": cyc["wake_latency_ns"], "work_ns": cyc["work_ns"],
            "overruns": int(lp.overruns), "e2e_ns": e2e, "rx_to_can_ns": rx_to_can,
            "e2e_pub_ns": e2e[found] - delay,
            "transit_pub_ns": e2e[found] - delay - rx_to_can[found],
            "cpu_share": lp.cpu_share, "cycles": len(cyc["cycle"]), "faults": faults,
            "fast_cycles": getattr(lp, "fast_cycles", 0),
            "plans": plans, "late_plans": late, "notes": daemon.rt_notes, "flood": flood_counts,
            "tx_frames": counters["tx_ok"], "rx_frames": counters["rx_frames"],
            "plant": _plant_exit_stats(tmp / "plant.out"), "host": attribution}


def attribute(cyc: dict, fault_rows: np.ndarray, faults: list[str], host, publications:
              np.ndarray, period_ns: int, stale_ns: int, pub_wall_ns: np.ndarray,
              can_wall_ns: np.ndarray) -> dict:
    """Whose each fault and overrun was: the host's where a stall of a CPU (the sentinels')
    overlaps it. For a fault, also how old the freshest frame the plant had published by then
    was: beyond the staleness limit, the plant (this host's stand-in for a mocap system) had
    sent nothing fresh, and no daemon could have kept its limit. For each answered frame
    (published at `pub_wall_ns`, answered on CAN at `can_wall_ns`), whether a stall overlaps
    its way."""
    t = cyc["t_mono_ns"].astype(np.int64)
    wall = time.time_ns() - time.monotonic_ns()  # the plant's log is on the wall clock
    order = np.argsort(publications[:, 1], kind="stable")
    published, stamps = publications[order, 1], publications[order, 0]
    freshest = np.maximum.accumulate(stamps) if stamps.size else stamps
    per_fault = []
    for row, name in zip(fault_rows, faults, strict=True):
        t_f = int(t[row])
        k = int(np.searchsorted(published, t_f + wall, side="right")) - 1
        age_ms = (t_f + wall - int(freshest[k])) / 1e6 if k >= 0 else float("inf")
        stall_ms = host.longest_within(t_f - stale_ns - 10 * period_ns, t_f) / 1e6
        per_fault.append({"fault": name, "stall_ms": stall_ms, "plant_freshest_age_ms": age_ms})
    steps = np.diff(cyc["overrun_count"].astype(np.int64))
    rows = np.flatnonzero(steps > 0) + 1
    host_overruns = sum(int(steps[i - 1]) for i in rows if host.overlaps(
        int(t[i]) - (int(steps[i - 1]) + 1) * period_ns, int(t[i]) + int(cyc["work_ns"][i])))
    touched = host.overlapping(pub_wall_ns - wall, can_wall_ns - wall)
    return {**stall_summary(host), "faults": per_fault, "overruns": int(steps.sum()),
            "host_overruns": host_overruns, "e2e_clear_ns": (can_wall_ns - pub_wall_ns)[~touched],
            "e2e_touched": int(touched.sum())}


def stall_summary(host) -> dict:
    """How often and how long the sentinels saw the host stall, per CPU and in all."""
    lengths = host.lengths_ns
    return {"stalls": len(host.stalls), "wakes": host.wakes,
            "longest_ms": float(lengths.max()) / 1e6 if lengths.size else 0.0,
            "stalled_ms": float(lengths.sum()) / 1e6,
            "per_cpu": {int(c): f"{int((host.cpus == c).sum())}, the longest "
                        f"{lengths[host.cpus == c].max() / 1e6:.1f} ms"
                        for c in np.unique(host.cpus)}}


def stall_line(h: dict) -> str:
    return (f"{h['stalls']} seen by the sentinels (per CPU {h['per_cpu']}), the longest "
            f"{h['longest_ms']:.1f} ms beyond the period, {h['stalled_ms']:.0f} ms in all")


def _plant_exit_stats(path: Path) -> dict | None:
    """The plant's own figures (`sim_bus.main`'s exit line: its loop's CPU share, its late
    steps): the plant shares the companion's CPU here, as no lab's hardware does."""
    for line in reversed(path.read_text().splitlines()):
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if isinstance(event, dict) and event.get("event") == "exit":
            return event
    return None


def publication_delay(src_ns: np.ndarray, log: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per answered frame, whether the plant's log (source stamp, publication instant) has it,
    and how long after its capture stamp it was published (ns, for the frames it has)."""
    if log.size == 0:
        return np.zeros(src_ns.shape, bool), np.zeros(0, np.int64)
    order = np.argsort(log[:, 0], kind="stable")
    stamps, published = log[order, 0], log[order, 1]
    i = np.minimum(np.searchsorted(stamps, src_ns), len(stamps) - 1)
    found = stamps[i] == src_ns
    return found, published[i[found]] - src_ns[found]


NODE = r"""
import sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from drivers.valve_driver import open_bus
from sim_bus.valve_node import ValveNode
bus = open_bus("udp_multicast", sys.argv[2])  # refused outside a private namespace
node = ValveNode(bus, n_chambers=int(sys.argv[3]))
p = np.full(node.n_chambers, 0.3)
t_end = time.monotonic() + float(sys.argv[4])
print("ready", flush=True)
while time.monotonic() < t_end:  # the plant's node without its arm: 1 kHz steps
    now = time.monotonic_ns()
    node.step(now)
    node.send_feedback(p, now)
    time.sleep(0.001)
bus.shutdown()
"""

def transport_cost(rate_hz: float, cpu: int, fifo: bool, idle: str, tmp: Path,
                   n_chambers: int = 6, cycles: int = 5000) -> tuple[np.ndarray, dict]:
    """What the core's CAN I/O alone costs per cycle: the ValveDriver's poll and write over
    python-can's udp_multicast in this namespace, at the loop's rate, CPU and scheduling, with
    a valve node (no arm) in a process of its own. ns per cycle, and frames per cycle."""
    node = subprocess.Popen([sys.executable, "-c", NODE, str(ROOT), GROUP, str(n_chambers),
                             str(cycles / rate_hz + 30)], stdout=subprocess.PIPE, text=True,
                            preexec_fn=_off_cpu(cpu))
    try:
        node.stdout.readline()  # "ready": its bus is open
        arrays, info = deadline_loop(cycles / rate_hz, rate_hz, fifo, cpu, idle, tmp,
                                     can=(GROUP, n_chambers))
    finally:
        node.kill()
        node.wait()
    return arrays["work"], info


def stats_us(ns: np.ndarray) -> str:
    v = np.asarray(ns, float) / 1e3
    p50, p99, p999 = np.percentile(v, [50, 99, 99.9])
    return f"median {p50:8.1f}  p99 {p99:8.1f}  p99.9 {p999:8.1f}  max {v.max():9.1f} us"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=30.0)
    ap.add_argument("--bare-duration-s", type=float, default=None,
                    help="the bare loop's duration (default: --duration-s)")
    ap.add_argument("--rate-hz", type=float, default=500.0)
    ap.add_argument("--port", type=int, default=7491)
    ap.add_argument("--load", action="store_true",
                    help="keep one core busy with an unrelated process during both loops")
    ap.add_argument("--fifo", action="store_true",
                    help="SCHED_FIFO (and mlockall) for both loops where permitted")
    ap.add_argument("--status-flood-hz", type=float, default=0.0,
                    help="a client floods status queries at this rate during the daemon's run")
    ap.add_argument("--plan-every-s", type=float, default=3.0,
                    help="plan a star in the daemon's planner worker this often (0: never)")
    ap.add_argument("--cpu", type=int, default=-1,
                    help="the core's CPU (loop.cpu; the bare loop's too), with the plant, the "
                         "companion and the --load process kept off it, as isolcpus keeps a "
                         "lab host's other work off the loop's CPU (-1: no pinning)")
    ap.add_argument("--idle", choices=("sleep", "poll"), default="sleep",
                    help="loop.idle for the core, and the bare loop's wait (poll needs --cpu)")
    ap.add_argument("--keep", action="store_true",
                    help="keep the run's directory (its MCAP log, the plant's publication log; "
                         "tens of MB for a long run): removed after a run that completes")
    ap.add_argument("--mocap-wire", choices=("frame", "bodies"), default="frame",
                    help="the plant publishes each capture as one sample (mocap/frame) or one "
                         "sample per body (mocap/{body})")
    ap.add_argument("--sentinels", action="store_true",
                    help="record the host's stalls during the daemon's run (a deadline loop on "
                         "each CPU above the core's priority; needs SCHED_FIFO) and tell the "
                         "faults and overruns that coincide with one")
    a = ap.parse_args()
    if a.idle == "poll" and a.cpu < 0:
        ap.error("--idle poll needs --cpu (the core polls up to 3/4 of its CPU)")
    if not _in_private_netns():
        return _reexec_in_netns()
    period_us = 1e6 / a.rate_hz
    tmp = Path(tempfile.mkdtemp(prefix="softarm-bench-"))
    hog = subprocess.Popen([sys.executable, "-c", HOG], preexec_fn=_off_cpu(a.cpu)) \
        if a.load else None
    try:
        load = "one core kept busy" if a.load else "no added load"
        print(f"loop timing at {a.rate_hz:.0f} Hz, daemon {a.duration_s:.0f} s, bare loop "
              f"{a.bare_duration_s or a.duration_s:.0f} s, {load}, "
              f"{'SCHED_FIFO' if a.fifo else 'SCHED_OTHER'}; load average "
              f"{os.getloadavg()[0]:.2f}")
        if a.cpu >= 0:
            print(f"  the core and the bare loop on CPU {a.cpu}; the plant, the companion and "
                  "the load kept off it")
        wire = "one sample per capture (mocap/frame)" if a.mocap_wire == "frame" \
            else "one sample per body (mocap/{body})"
        print(f"  mocap on the wire: {wire}")
        steal0 = steal_ms()
        # The same sentinels watch the bare loop: how often the host stalls with the rig idle.
        host = _sentinels() if a.sentinels else None
        bare = bare_loop(a.bare_duration_s or a.duration_s, a.rate_hz, a.fifo, tmp, a.cpu,
                         a.idle)
        if host is not None:
            host.stop()
        steal1 = steal_ms()
        print(f"  bare loop    wake-up {stats_us(bare['wake_ns'])}, missed {bare['missed']}"
              f"{steal_note(steal0, steal1)}")
        if host is not None and host.running:
            print(f"  host stalls  during the bare loop: {stall_line(stall_summary(host))}")
        d = daemon_run(a.duration_s, a.rate_hz, a.port, a.fifo, a.plan_every_s, tmp,
                       a.status_flood_hz, a.cpu, a.idle, a.mocap_wire, a.sentinels)
        d["steal"] = steal_note(steal1, steal_ms())
        transport, frames = transport_cost(a.rate_hz, a.cpu, a.fifo, a.idle, tmp)  # same load
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    for note in d["notes"]:
        print(f"  core: {note}")
    print(f"  softarmd     wake-up {stats_us(d['wake_ns'])}, overruns {d['overruns']}"
          f"{d['steal']}")
    work = d["work_ns"]
    print(f"  softarmd     work    {stats_us(work)} "
          f"({100 * np.median(work) / 1e3 / period_us:.1f} % of the period median, "
          f"{100 * np.percentile(work, 99) / 1e3 / period_us:.1f} % p99)")
    tx, rx = d["tx_frames"] / d["cycles"], d["rx_frames"] / d["cycles"]
    print(f"  CAN I/O      the daemon's {tx:.1f} sends + {rx:.1f} receives per cycle; "
          f"ValveDriver poll + write alone ({frames['tx']:.1f} + {frames['rx']:.1f}, "
          f"udp_multicast, same rate and CPU): {stats_us(transport)}")
    print(f"  (the daemon's work less the CAN I/O's median: "
          f"{(np.median(work) - np.median(transport)) / 1e3:.1f} us)")
    if d["e2e_ns"].size:
        pub = d["e2e_pub_ns"]
        print(f"  end-to-end   mocap publication -> CAN frame: {stats_us(pub)} "
              f"({pub.size} of {d['e2e_ns'].size} frames in the plant's log)")
        print(f"    of it      publication -> the companion (Zenoh):  "
              f"{stats_us(d['transit_pub_ns'])}")
        print(f"    of it      companion receipt -> CAN frame:        "
              f"{stats_us(d['rx_to_can_ns'])}")
        print(f"    (from the capture stamp, adding the plant's wake-up and capture: "
              f"{stats_us(d['e2e_ns'])})")
    fast = d["fast_cycles"]
    print(f"  core CPU share {100 * d['cpu_share']:.1f} % of one core; {d['cycles']} cycles "
          f"recorded, {fast} ({100 * fast / max(1, d['cycles']):.0f} %) made in C "
          f"(fast_cycle.c); {d['plans']} plans meanwhile ({d['late_plans']} due while one still "
          f"planned); faults: {d['faults'] or 'none'}")
    if (ps := d["plant"]) is not None:
        print(f"  plant        its loop {100 * ps['loop_cpu_share']:.1f} % of one core (process "
              f"{100 * ps['process_cpu_share']:.1f} %), {ps['overruns']} late steps, the latest "
              f"{ps['max_late_ms']:.1f} ms, {ps['resyncs']} resyncs")
    if isinstance(h := d["host"], str):
        print(f"  host stalls  not recorded: no SCHED_FIFO for the sentinels here ({h})")
    elif h is not None:
        print(f"  host stalls  {stall_line(h)}; overruns during one: {h['host_overruns']} of "
              f"{h['overruns']}")
        if (clear := h["e2e_clear_ns"]).size:
            print(f"    e2e of the frames no stall touched ({clear.size}; {h['e2e_touched']} "
                  f"touched): {stats_us(clear)}")
        for f in h["faults"]:
            print(f"    fault {f['fault']}: longest host stall in the limit before it "
                  f"{f['stall_ms']:.1f} ms, the plant's freshest published frame then "
                  f"{f['plant_freshest_age_ms']:.1f} ms old")
    if d["flood"] is not None:
        print(f"  status flood {a.status_flood_hz:.0f}/s for the daemon's run: {d['flood']}")
    bare_s = a.bare_duration_s or a.duration_s
    if bare_s != a.duration_s:
        print(f"  (bare loop {bare_s:.0f} s: its missed count scaled to the daemon's duration "
              f"is {bare['missed'] * a.duration_s / bare_s:.0f})")
    p99_ratio = np.percentile(d["wake_ns"], 99) / max(1.0, np.percentile(bare["wake_ns"], 99))
    e2e_p99 = np.percentile(d["e2e_pub_ns"], 99) / 1e3 if d["e2e_pub_ns"].size \
        else float("nan")
    print(f"  p99 ratio daemon/bare {p99_ratio:.2f} (target <= 1.5); overruns "
          f"{d['overruns']} vs bare missed {bare['missed']} (target <= 2x + 10); work median "
          f"{np.median(work) / 1e3:.1f} / p99 {np.percentile(work, 99) / 1e3:.1f} us (targets "
          f"50 / 200); e2e p99 {e2e_p99:.0f} us (target {period_us + 1000:.0f})")
    if a.keep:
        print(f"  the run's files: {tmp}")
    else:  # a run that failed keeps them, for a look at what went wrong
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
