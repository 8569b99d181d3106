"""The main job: the daemon and the virtual bus plant tracking one of the paper's trajectories.

As on a lab machine, the daemon (its real-time core in a process of its own) and the plant are
separate processes with the lab's 50 ms limits. With `--can socketcan:vcan0
--separate-processes` they share a real SocketCAN bus. By default the demo makes a private
network namespace for itself (`unshare -n`, or `-rn` without root: loopback up, multicast on
`lo` only), re-executes itself there and uses python-can's `udp_multicast` between the two,
which the daemon accepts only in such a namespace; the daemon also listens on a Unix socket,
which crosses the namespace, for `softarmctl` outside. Where namespaces are refused the demo
falls back to one process (python-can `virtual` bus, the core in a thread) with 0.5 s limits.
The demo drives the daemon exactly as an operator would, through Zenoh commands, then reads
the MCAP log back for the figures, so what it prints is what was recorded.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.protocol import PRESSURE_LIMIT_BAR
from softarmd.daemon.config import DaemonConfig


def _progress(frac: float, text: str) -> None:
    width = 30
    done = int(width * min(max(frac, 0.0), 1.0))
    line = f"\r  [{'#' * done}{'.' * (width - done)}] {100 * frac:5.1f} %  {text}"
    if sys.stdout.isatty():
        sys.stdout.write(line.ljust(96))
        sys.stdout.flush()
    elif int(frac * 100) % 10 == 0:
        print(line.strip(), flush=True)


# Only the one-process fallback (daemon and the whole simulated hardware in one interpreter,
# where namespaces are refused) relaxes the staleness, heartbeat and node-watchdog limits.
IN_PROCESS_STALE_S = 0.5
DEFAULT_CAN = "virtual:softarm-demo"
NETNS_GROUP = "239.74.163.2"  # python-can's default group; nothing outside the namespace
NETNS_SETUP = "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\""
# The plant's mocap publishes each capture as one sample (mocap/frame): one callback and one
# write to the core per frame instead of one per body (docs/zenoh.md).
SIM_TOML = '[mocap]\nwire = "frame"\n'


def _in_private_netns() -> bool:
    from drivers.netns import confinement_problem

    return confinement_problem() is None


def _netns_argv() -> list[str] | None:
    """This demo again, in a private network namespace on udp_multicast; None if refused."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    unshare = ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]
    if subprocess.call([*unshare, "true"], stderr=subprocess.DEVNULL) != 0:
        return None
    argv = [sys.executable, "-m", "softarmd.cli.softarm", *sys.argv[1:],
            "--can", f"udp_multicast:{NETNS_GROUP}", "--separate-processes"]
    return [*unshare, "sh", "-c", NETNS_SETUP, *argv]


def demo_config(args: argparse.Namespace, out: Path) -> DaemonConfig:
    iface, _, channel = args.can.partition(":")
    cfg = DaemonConfig.default()
    listen = [f"tcp/127.0.0.1:{args.port}"]
    limits, loop = cfg.limits, cfg.loop
    if args.separate_processes:
        listen.append(_unix_endpoint(out))  # reachable from outside a namespace too
        loop = replace(loop, sched_fifo=True)  # where permitted; else a note, and it runs
    else:
        limits = replace(limits, mocap_stale_s=IN_PROCESS_STALE_S,
                         valve_heartbeat_timeout_s=IN_PROCESS_STALE_S)
    return replace(
        cfg, limits=limits, loop=loop,
        can=replace(cfg.can, interface=iface, channel=channel or "softarm-demo"),
        zenoh=replace(cfg.zenoh, listen=tuple(listen), connect=()),
        recording=replace(cfg.recording, enabled=True, directory=out),
        controller=replace(cfg.controller, default=args.controller),
    )


def _unix_endpoint(out: Path) -> str:
    return f"unixsock-stream/{out / 'zenoh.sock'}"


def _path_phase(cycles: dict, path_start_s: float) -> np.ndarray:
    """Mask of the cycles on the path itself (RUNNING, after the approach from rest)."""
    names = [str(n) for n in cycles["state_names"]]
    running = cycles["state"] == names.index("RUNNING")
    if not running.any():
        return running
    t = cycles["t_mono_ns"] * 1e-9
    t_run = t[np.flatnonzero(running)[0]]
    return running & (t >= t_run + path_start_s)


def figures(cycles: dict, mask: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(cycles["x"][mask] - cycles["x_d"][mask], axis=1) * 100.0
    err = err[np.isfinite(err)]
    p = cycles["pressure_cmd_bar"][cycles["state"] == list(cycles["state_names"]).index(
        "RUNNING")]
    wake = cycles["wake_latency_ns"] * 1e-3
    work = cycles["work_ns"] * 1e-3
    return {
        "max_error_cm": float(err.max()) if err.size else math.nan,
        "mean_error_cm": float(err.mean()) if err.size else math.nan,
        "std_error_cm": float(err.std()) if err.size else math.nan,
        "max_commanded_bar": float(np.nanmax(p)) if p.size else 0.0,
        "cycles": len(cycles["cycle"]),
        "missing_cycles": int(np.count_nonzero(np.diff(cycles["cycle"].astype(np.int64)) != 1)),
        "wake_p50_us": float(np.percentile(wake, 50)),
        "wake_p99_us": float(np.percentile(wake, 99)),
        "work_p50_us": float(np.percentile(work, 50)),
        "work_p99_us": float(np.percentile(work, 99)),
        "overruns": int(cycles["overrun_count"][-1]),
    }


def run_demo(args: argparse.Namespace) -> int:
    from softarmd.daemon.daemon import Daemon
    from softarmd.recording import read_cycles
    from softarmd.recording.plot import plot_log
    from softarmd.wire.keys import WireKeys
    from softarmd.wire.rpc import CommandClient, NoReplyError
    from softarmd.wire.session import open_session

    if args.can == DEFAULT_CAN and not args.separate_processes and not _in_private_netns():
        argv = _netns_argv()
        if argv is not None:
            return subprocess.call(argv)
        print("softarm demo: network namespaces are refused here: daemon and plant share one "
              f"process, with {IN_PROCESS_STALE_S} s limits")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = (args.out / f"demo-{stamp}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    cfg = demo_config(args, out)
    endpoint = f"tcp/127.0.0.1:{args.port}"
    print(f"softarm demo: {args.controller} tracking the {args.speed}-speed {args.trajectory} "
          f"on the {args.plant} plant, {args.payload_g:g} g payload unknown to the controller")
    print(f"  CAN {cfg.can.interface}:{cfg.can.channel}, Zenoh {endpoint}, log {out}")
    print("  building/loading the compiled controller and plant ...", flush=True)
    daemon = Daemon(cfg)
    plant = proc = None
    if args.separate_processes:
        cfg_path, sim_path = out / "softarm.toml", out / "sim.toml"
        cfg_path.write_text(cfg.to_toml())
        sim_path.write_text(SIM_TOML)
        plant_argv = [sys.executable, "-m", "sim_bus.main", "--config", str(cfg_path),
                      "--sim-config", str(sim_path), "--connect", endpoint,
                      "--payload-g", str(args.payload_g), "--plant", args.plant]
        if os.geteuid() == 0 and shutil.which("chrt"):
            from sim_bus.main import PLANT_FIFO_PRIORITY

            plant_argv = ["chrt", "-f", str(PLANT_FIFO_PRIORITY), *plant_argv]
        proc = subprocess.Popen(plant_argv, stdin=subprocess.DEVNULL)
    else:
        from sim_bus.config import MocapSettings, NodeSettings, SimConfig
        from sim_bus.virtual_plant import VirtualPlant

        plant = VirtualPlant(SimConfig.from_daemon(cfg, payload_kg=args.payload_g / 1000.0,
                                                   plant=args.plant,
                                                   mocap=MocapSettings(wire="frame"),
                                                   node=NodeSettings(
                                                       watchdog_s=IN_PROCESS_STALE_S)))
    daemon.start()
    if plant is not None:
        plant.start()
    client_session = open_session(connect=[endpoint], mode="client")
    client = CommandClient(client_session, WireKeys(cfg.zenoh.prefix, cfg.arm.params().n))
    rc = 0
    try:
        reply = None
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end:  # wait for mocap and the valve node to come up
            try:
                reply = client.call("arm")
            except NoReplyError:
                reply = None
            if reply is not None and reply.ok:
                break
            time.sleep(0.2)
        if reply is None or not reply.ok:
            print(f"softarm demo: could not arm: {reply.reason if reply else 'no reply'}")
            return 1
        reply = client.call("run", trajectory=args.trajectory, speed=args.speed, timeout_s=5.0)
        if not reply.ok:
            print(f"softarm demo: run refused: {reply.reason}")
            return 1
        duration = float(reply.data["duration_s"])
        path_start = float(reply.data["path_start_s"])
        watch = _unix_endpoint(out) if args.separate_processes else endpoint
        print(f"  running: {duration:.1f} s (approach {path_start:.1f} s, then the path); "
              f"try `softarmctl --connect {watch} watch` meanwhile", flush=True)
        t0 = time.monotonic()
        while True:
            time.sleep(0.25)
            st = client.call("status").data
            t = time.monotonic() - t0
            err = st.get("tip_error_m")
            txt = f"t {t:5.1f} s  state {st['state']:8}" + (
                f"  tip error {100 * err:5.2f} cm" if isinstance(err, float) else "")
            _progress(t / duration, txt)
            if st["state"] != "RUNNING" and t > 1.0:
                break
            if t > duration + 30.0:
                print("\nsoftarm demo: the run did not finish in time")
                rc = 1
                break
        print()
        if st["state"] in ("FAULT", "ESTOP"):
            print(f"softarm demo: the daemon ended in {st['state']} ({', '.join(st['faults'])})")
            rc = 1
        client.call("disarm")
    finally:
        client_session.close()
        daemon.stop()
        if plant is not None:
            plant.close()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
    cycles = read_cycles(out)
    mask = _path_phase(cycles, path_start)
    f = figures(cycles, mask)
    print()
    print(f"  Tracking ({args.trajectory}, {args.speed} speed, {args.controller}, "
          f"{args.payload_g:g} g, {args.plant} plant), Euclidean tip error on the path:")
    print(f"    {'Me [cm]':>8} {'mu_e [cm]':>10} {'sigma_e [cm]':>13} {'p_max [bar]':>12}")
    print(f"    {f['max_error_cm']:8.2f} {f['mean_error_cm']:10.2f} {f['std_error_cm']:13.2f} "
          f"{f['max_commanded_bar']:12.2f}")
    print(f"  Loop: {f['cycles']} cycles recorded, {f['missing_cycles']} gaps, "
          f"{f['overruns']} overruns; wake-up latency p50 {f['wake_p50_us']:.0f} us, "
          f"p99 {f['wake_p99_us']:.0f} us; work p50 {f['work_p50_us']:.0f} us, "
          f"p99 {f['work_p99_us']:.0f} us")
    pngs = plot_log(out, out)
    mcaps = sorted(out.glob("*.mcap"))
    print(f"  MCAP: {', '.join(str(p) for p in mcaps)}")
    print(f"  PNG:  {', '.join(str(p) for p in pngs)}")
    if f["max_commanded_bar"] > PRESSURE_LIMIT_BAR + 1e-9 or not math.isfinite(f["mean_error_cm"]):
        rc = 1
    return rc
