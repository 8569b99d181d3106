"""softarm-sim: the virtual plant as a process (valve node on CAN, arm, mocap on Zenoh).

    softarm-sim --config /etc/softarm/softarm.toml [--sim-config sim.toml]
                [--can socketcan:vcan0] [--connect tcp/127.0.0.1:7447] [--listen EP]
                [--payload-g 25] [--plant pcc|rod] [--mocap-rate-hz 120] [--duration S]
                [--status-every S] [--publication-log FILE]
    softarm-sim fault NAME ['{"on": true}'] [--config FILE] [--connect EP] [--prefix P]

The first form runs until SIGTERM/SIGINT (or --duration), then vents the valves, closes the
bus and the session and exits 0; it prints one JSON line when ready and one with the timing
figures at exit. The second sends one fault command to a running plant and prints the reply
(exit 0 accepted, 1 refused, 2 no reply or bad arguments). docs/sim_bus.md has the details.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can

from sim_bus.config import SimConfig, load_sim_config
from sim_bus.plant import PLANT_KINDS
from softarmd.daemon.config import ConfigError, DaemonConfig, load_config
from softarmd.wire.session import SessionError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
# Where the demo or bench_loop runs this process SCHED_FIFO: the plant stands for a lab's
# hardware, which never takes the daemon's CPU, and on a host this small it shares one with the
# companion. So below the companion's threads (FIFO 10, softarmd/daemon/daemon.py) and above any
# unrelated load (docs/realtime.md has the transit it costs at 50).
PLANT_FIFO_PRIORITY = 5


def _print_json(obj: dict[str, Any], stream=sys.stdout) -> None:
    print(json.dumps(obj, separators=(",", ":")), file=stream, flush=True)


def _fail(message: str | Sequence[str], code: int = EXIT_USAGE) -> int:
    lines = [message] if isinstance(message, str) else list(message)
    print("softarm-sim: " + lines[0], file=sys.stderr)
    for line in lines[1:]:
        print("  " + line, file=sys.stderr)
    return code


def _daemon_config(path: Path | None, can_spec: str | None) -> DaemonConfig:
    daemon = load_config(path)
    if can_spec is not None:
        interface, sep, channel = can_spec.partition(":")
        if not sep or not interface or not channel:
            raise ConfigError(f"--can: expected INTERFACE:CHANNEL (e.g. socketcan:vcan0), got "
                              f"{can_spec!r}")
        daemon = daemon.with_overrides({"can": {"interface": interface, "channel": channel}})
    return daemon


def build_config(args: argparse.Namespace) -> SimConfig:
    """The SimConfig the command line asks for; raises ConfigError saying what is wrong."""
    cfg = load_sim_config(_daemon_config(args.config, args.can), args.sim_config)
    if args.connect is not None or args.listen is not None:
        zenoh = replace(cfg.zenoh, connect=tuple(args.connect or ()),
                        listen=tuple(args.listen or ()))
        cfg = replace(cfg, zenoh=zenoh)
    if args.payload_g is not None:
        cfg = replace(cfg, payload_kg=args.payload_g / 1000.0)
    if args.mocap_rate_hz is not None:
        cfg = replace(cfg, mocap=replace(cfg.mocap, rate_hz=args.mocap_rate_hz))
    if args.plant is not None:
        cfg = replace(cfg, plant=args.plant)
    return cfg


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="softarm-sim",
        description="Virtual plant: valve node on CAN, simulated arm, mocap on Zenoh. "
                    "`softarm-sim fault --help` for fault injection.")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="daemon TOML (arm, can, zenoh prefix; default /etc/softarm/softarm.toml "
                        "if present, else built-in defaults)")
    p.add_argument("--sim-config", type=Path, metavar="FILE",
                   help="sim TOML: payload, mocap, valves, node, timing, zenoh, faults")
    p.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="override can.interface and can.channel, e.g. socketcan:vcan0")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable); replaces the configured "
                        "endpoints together with --listen")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    p.add_argument("--payload-g", type=float, metavar="G", help="true tip payload [g]")
    p.add_argument("--plant", choices=PLANT_KINDS,
                   help="arm model: pcc (the PCC Lagrangian) or rod (elastic rods, MuJoCo); "
                        "default: the sim TOML's plant, else pcc")
    p.add_argument("--mocap-rate-hz", type=float, metavar="HZ", help="mocap rate (default 120)")
    p.add_argument("--duration", type=float, metavar="S", help="exit 0 after S seconds")
    p.add_argument("--status-every", type=float, metavar="S",
                   help="print a JSON status line every S seconds")
    p.add_argument("--publication-log", type=Path, metavar="FILE",
                   help="on exit, save each published mocap frame's source stamp and "
                        "publication instant (wall clock ns, an (n, 2) .npy) to FILE")
    return p


def _fault_parser() -> argparse.ArgumentParser:
    from sim_bus.faults import FAULT_NAMES

    p = argparse.ArgumentParser(prog="softarm-sim fault",
                                description="Send one fault command to a running softarm-sim.")
    p.add_argument("name", choices=FAULT_NAMES)
    p.add_argument("fields", nargs="?", default="{}",
                   help='JSON object of fields, e.g. \'{"on": true}\' (default {})')
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="daemon TOML, for the key prefix and where to connect")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint (default: the daemon's, as the plant derives it)")
    p.add_argument("--prefix", help="key prefix (default: the daemon config's zenoh.prefix)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S")
    return p


def fault_main(argv: Sequence[str]) -> int:
    from sim_bus.faults import call_fault
    from sim_bus.virtual_plant import open_sim_session
    from softarmd.wire.rpc import NoReplyError

    args = _fault_parser().parse_args(argv)
    try:
        fields = json.loads(args.fields)
    except ValueError as e:
        return _fail(f"fields: not JSON: {e}")
    if not isinstance(fields, dict):
        return _fail(f"fields: expected a JSON object, got {args.fields!r}")
    fields.pop("v", None)
    try:
        cfg = SimConfig.from_daemon(load_config(args.config))
        # A one-shot client: it must reach the network the plant is on, or fail at once.
        zenoh = replace(cfg.zenoh, mode="client", listen=(),
                        connect=tuple(args.connect) if args.connect else cfg.zenoh.connect)
        prefix = args.prefix or cfg.zenoh.prefix
    except ConfigError as e:
        return _fail(["invalid configuration:", *e.errors])
    try:
        session = open_sim_session(zenoh)
    except SessionError as e:
        return _fail(str(e))
    try:
        reply = call_fault(session, prefix, args.name, timeout_s=args.timeout, **fields)
    except NoReplyError as e:
        return _fail(f"{e} (is softarm-sim running with prefix {prefix!r}?)")
    except ValueError as e:
        return _fail(str(e))
    finally:
        session.close()
    _print_json({"ok": reply.ok, "reason": reply.reason, "data": reply.data})
    return EXIT_OK if reply.ok else EXIT_FAILED


def run_main(argv: Sequence[str]) -> int:
    from sim_bus.virtual_plant import VirtualPlant

    args = _run_parser().parse_args(argv)
    for name in ("duration", "status_every"):
        value = getattr(args, name)
        if value is not None and not 0 < value < 1e9:
            return _fail(f"--{name.replace('_', '-')}: must be a positive number of seconds, "
                         f"got {value}")
    try:
        cfg = build_config(args)
    except ConfigError as e:
        return _fail(["invalid configuration:", *e.errors])

    stop = threading.Event()
    received: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        received.append(signum)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)

    if cfg.can.interface == "virtual":
        print("softarm-sim: note: can.interface 'virtual' only reaches buses inside this "
              "process; for a separate softarmd use --can socketcan:vcan0", file=sys.stderr)
    try:
        plant = VirtualPlant(cfg)
    except (can.CanError, SessionError) as e:
        return _fail(str(e), EXIT_FAILED)
    code = EXIT_OK
    try:
        plant.start()
        _print_json({"event": "ready", "can": f"{cfg.can.interface}:{cfg.can.channel}",
                     "node_id": cfg.can.node_id, "prefix": cfg.zenoh.prefix,
                     "connect": list(cfg.zenoh.connect), "listen": list(cfg.zenoh.listen),
                     "payload_kg": plant.payload_kg, "mocap_rate_hz": cfg.mocap.rate_hz,
                     "plant": cfg.plant})
        t_end = None if args.duration is None else time.monotonic() + args.duration
        t_status = None if args.status_every is None else time.monotonic() + args.status_every
        while not stop.is_set():
            now = time.monotonic()
            waits = [0.25] + [t - now for t in (t_end, t_status) if t is not None]
            stop.wait(max(0.0, min(waits)))
            if not plant.running:
                break
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if t_status is not None and now >= t_status:
                _print_json({"event": "status", **plant.status()})
                t_status += args.status_every
        if plant.error is not None:
            code = _fail(f"plant stopped: {type(plant.error).__name__}: {plant.error}",
                         EXIT_FAILED)
    finally:
        plant.close()  # vents, then closes the bus and the session
        if args.publication_log is not None:
            import numpy as np

            try:
                np.save(args.publication_log, plant.publication_log())
            except OSError as e:
                code = _fail(f"--publication-log: cannot write {args.publication_log}: {e}",
                             EXIT_FAILED)
    _print_json({"event": "exit", "signal": received[0] if received else None,
                 **plant.stats()})
    return code


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "fault":
        return fault_main(argv[1:])
    return run_main(argv)


if __name__ == "__main__":
    sys.exit(main())
