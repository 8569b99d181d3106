"""The command path under load: estop while a maximal run is planned, and a status flood.

Run from the repository root:  python benchmarks/bench_command_path.py [--flood-s 5]
A live daemon (virtual CAN, in-process virtual plant, loopback Zenoh on a free port) is armed;
then
1. a maximal admissible `run` (1000 waypoints, the duration limit) is sent from one session
   and, 0.3 s later while it is being planned, `estop` from a second session: the estop reply
   latency and the time until the valves were told 0 bar (the loop's ESTOP transition);
   repeated for `stop` and `disarm`. Target: <= 100 ms.
2. a `circle` run, then `status` queries at 1000/s from one session for --flood-s seconds:
   how many were answered, how many were rate-limited, and whether the daemon faulted.
Plant-side limits widened (1 s staleness and heartbeat, 2 s pressure tracking): the plant
shares the daemon's interpreter; the loop's own overrun limit keeps its default.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bus.config import NodeSettings, SimConfig
from sim_bus.virtual_plant import VirtualPlant
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.daemon import Daemon
from softarmd.daemon.states import State
from softarmd.wire.keys import WireKeys
from softarmd.wire.rpc import CommandClient, NoReplyError
from softarmd.wire.session import open_session

# The plant shares the daemon's interpreter on a shared host: the widest plant-side bounds
# (live_config; tests/test_daemon_command_path.py starts the same), so a fault means the
# daemon, not the simulator.
STALE_S = 1.0
TRACKING_S = 2.0
# A client sending status queries at a fixed rate without waiting for replies.
FLOOD = """
import json, sys, threading, time
from softarmd.wire.session import open_session
ep, prefix, hz, dur = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
s = open_session(connect=[ep], mode="client")
lock = threading.Lock()
c = {"sent": 0, "answered": 0, "limited": 0, "other": 0}
def on_reply(r):
    ok = r.ok
    body = json.loads(ok.payload.to_bytes()) if ok is not None else None
    k = "other" if body is None else ("answered" if body["ok"] else (
        "limited" if body["data"].get("rate_limited") else "other"))
    with lock:
        c[k] += 1
att = str(s.zid())
key = prefix + "/cmd/status"
t0 = time.monotonic(); nxt = t0
while time.monotonic() < t0 + dur:
    s.get(key, on_reply, payload=b'{"v": 1}', attachment=att, timeout=2.0)
    c["sent"] += 1
    nxt += 1.0 / hz
    time.sleep(max(0.0, nxt - time.monotonic()))
time.sleep(2.0)
s.close()
print(json.dumps(c))
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def maximal_waypoints(cfg: DaemonConfig) -> dict:
    """waypoints_max points on a reachable circle, as long as the duration limit allows."""
    lim = cfg.limits
    n = lim.waypoints_max
    ang = np.linspace(0.0, 2 * np.pi, n)
    pts = np.column_stack([0.06 * np.cos(ang), 0.06 * np.sin(ang), np.full(n, -0.255)])
    t_end = lim.trajectory_duration_max_s - 10.0  # the approach from the tip takes ~6 s
    return {"trajectory": "waypoints", "points_m": pts.round(5).tolist(),
            "times_s": np.linspace(0.0, t_end, n).round(4).tolist()}


def live_config(port: int, channel: str) -> DaemonConfig:
    """The default configuration on loopback Zenoh `port` and virtual CAN `channel`, recording
    off. The in-process plant is what lags on a loaded host (stale mocap, late pressures): the
    plant-side limits are widened; the loop's own overrun limit keeps its default."""
    cfg = DaemonConfig.default()
    return replace(cfg, limits=replace(cfg.limits, mocap_stale_s=STALE_S,
                                       valve_heartbeat_timeout_s=STALE_S,
                                       pressure_tracking_time_s=TRACKING_S),
                   can=replace(cfg.can, interface="virtual", channel=channel),
                   zenoh=replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{port}",), connect=()),
                   recording=replace(cfg.recording, enabled=False))


def start_live(cfg: DaemonConfig) -> tuple[Daemon, VirtualPlant]:
    """The daemon of `cfg` and its in-process virtual plant, both started."""
    daemon = Daemon(cfg)
    plant = VirtualPlant(SimConfig.from_daemon(cfg, node=NodeSettings(watchdog_s=STALE_S)))
    daemon.start()
    plant.start()
    return daemon, plant


def wait_state(daemon: Daemon, state: State, timeout_s: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if daemon.state == state:
            return True
        time.sleep(0.005)
    return daemon.state == state


def arm(client: CommandClient, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    reason = "no reply"
    while time.monotonic() < t_end:
        try:
            r = client.call("arm")
        except NoReplyError:
            r = None
        if r is not None and r.ok:
            return
        reason = r.reason if r is not None else reason
        time.sleep(0.2)
    raise RuntimeError(f"could not arm: {reason}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flood-s", type=float, default=5.0)
    ap.add_argument("--flood-hz", type=float, default=1000.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--flood-prefix", default="",
                    help="flood another prefix (no queryable: the cost of the traffic alone)")
    ap.add_argument("--skip-stops", action="store_true", help="only the flood and the plan")
    args = ap.parse_args(argv)
    port = _port()
    cfg = live_config(port, f"bench-cmd-{port}")
    daemon, plant = start_live(cfg)
    ep = [f"tcp/127.0.0.1:{port}"]
    keys = WireKeys(cfg.zenoh.prefix, cfg.arm.params().n)
    s1, s2 = open_session(connect=ep, mode="client"), open_session(connect=ep, mode="client")
    c1, c2 = CommandClient(s1, keys), CommandClient(s2, keys)
    rc = 0
    print(f"load average at start {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    try:
        fields = maximal_waypoints(cfg)
        print(f"maximal run: {len(fields['points_m'])} waypoints, last at "
              f"{fields['times_s'][-1]:.0f} s")
        for verb in () if args.skip_stops else ("estop", "stop", "disarm"):
            lat, vent = [], []
            for _ in range(args.repeats):
                if daemon.state in (State.ESTOP, State.FAULT):
                    c2.call("reset")
                if daemon.state != State.ARMED:
                    arm(c2)
                box: list = []
                th = threading.Thread(target=lambda b=box: b.append(
                    c1.call("run", timeout_s=30.0, **fields)))
                th.start()
                time.sleep(0.3)
                t0 = time.monotonic()
                r = c2.call(verb)
                t_reply = time.monotonic() - t0
                target = State.ESTOP if verb == "estop" else (
                    State.IDLE if verb == "disarm" else State.ARMED)
                wait_state(daemon, target, 5.0)
                t_state = time.monotonic() - t0
                th.join(30.0)
                run_reply = box[0] if box else None
                lat.append(t_reply * 1e3)
                vent.append(t_state * 1e3)
                ok = r.ok and daemon.state == target and run_reply is not None \
                    and not run_reply.ok
                if not ok:
                    rc = 1
                    print(f"  {verb}: UNEXPECTED reply {r} state {daemon.state.name} "
                          f"run {run_reply}")
            print(f"{verb} while a maximal run plans: reply {statistics.median(lat):.1f} ms "
                  f"median, {max(lat):.1f} ms max; in {target.name} (vented) after "
                  f"{max(vent):.1f} ms max ({args.repeats} runs); the run reply: "
                  f"{run_reply.reason if run_reply else None!r}")
        # -- status flood while RUNNING ----------------------------------------------------
        if daemon.state in (State.ESTOP, State.FAULT):
            c2.call("reset")
        if daemon.state != State.ARMED:
            arm(c2)
        r = c2.call("run", timeout_s=30.0, trajectory="circle", speed="high")
        print(f"circle-high run: {r.ok} {r.reason} plan {r.data.get('plan_s')} s")
        overruns0 = daemon.loop.overruns
        time.sleep(args.flood_s)
        print(f"overruns in {args.flood_s:g} s RUNNING without a flood: "
              f"{daemon.loop.overruns - overruns0}; state after {daemon.state.name}")
        if daemon.state != State.RUNNING:  # the host starved the plant: start over
            c2.call("reset")
            arm(c2)
            r = c2.call("run", timeout_s=30.0, trajectory="circle", speed="high")
            print(f"circle-high run again: {r.ok} {r.reason}")
        overruns0 = daemon.loop.overruns
        # The flood comes from another process, as an outside client's would.
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        proc = subprocess.run([sys.executable, "-c", FLOOD, ep[0], args.flood_prefix
                               or cfg.zenoh.prefix, str(args.flood_hz), str(args.flood_s)],
                              capture_output=True, text=True, timeout=args.flood_s + 60)
        counts = json.loads(proc.stdout.strip().splitlines()[-1])
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu_s = ru1.ru_utime - ru0.ru_utime + ru1.ru_stime - ru0.ru_stime
        print(f"this process (daemon, plant, Zenoh threads) used {cpu_s:.2f} s CPU during the "
              f"flood and its tail ({args.flood_s + 2:g} s)")
        print(f"status flood {counts['sent'] / args.flood_s:.0f}/s for {args.flood_s:g} s "
              f"from one session while RUNNING: {counts['answered']} answered, "
              f"{counts['limited']} rate-limited, {counts['other']} other; state after "
              f"{daemon.state.name}; faults {daemon.loop.faults.name or 'none'}; overruns "
              f"during the flood {daemon.loop.overruns - overruns0}")
        if daemon.state != State.RUNNING:
            rc = 1
        c2.call("stop")
        # -- the maximal run, planned to the end -----------------------------------------
        wait_state(daemon, State.ARMED, 5.0)
        overruns0, cycle0 = daemon.loop.overruns, daemon.loop.cycle
        r = c1.call("run", timeout_s=30.0, **fields)
        print(f"maximal run planned to the end: ok={r.ok} plan {r.data.get('plan_s')} s, "
              f"duration {r.data.get('duration_s')} s {r.reason}; loop overruns while it "
              f"planned {daemon.loop.overruns - overruns0} in {daemon.loop.cycle - cycle0} "
              f"cycles, state {daemon.state.name}")
        c2.call("stop")
    finally:
        s1.close()
        s2.close()
        plant.stop()
        daemon.stop()
        plant.close()
    return rc


if __name__ == "__main__":
    sys.exit(main())
