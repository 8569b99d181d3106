"""`softarmd`: the real-time control daemon's command line.

Exit codes: 0 after a clean stop (SIGTERM/SIGINT), 2 for a configuration or usage problem found
before the loop runs (invalid file, bad option, unwritable recording directory), 1 when a part
could not be built (CAN interface, Zenoh session, compiled controller). No traceback in either.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from dataclasses import replace
from pathlib import Path

from softarmd.daemon.config import DEFAULT_CONFIG_PATH, ConfigError, load_config

log = logging.getLogger("softarmd")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def parse_log_level(name: str) -> str:
    level = name.upper()
    if level not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(
            f"must be one of {', '.join(LOG_LEVELS)} (any case), got {name!r}")
    return level


def parse_can(spec: str) -> tuple[str, str]:
    """'socketcan:vcan0' -> ('socketcan', 'vcan0')."""
    iface, sep, channel = spec.partition(":")
    if not sep or not iface or not channel:
        raise argparse.ArgumentTypeError(f"--can: expected INTERFACE:CHANNEL, got {spec!r}")
    return iface, channel


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="softarmd", description=__doc__)
    ap.add_argument("--config", type=Path, default=None,
                    help=f"TOML configuration (default {DEFAULT_CONFIG_PATH} if it exists)")
    ap.add_argument("--can", type=parse_can, help="override can.interface:can.channel")
    ap.add_argument("--listen", action="append", help="override zenoh.listen (repeatable)")
    ap.add_argument("--connect", action="append", help="override zenoh.connect (repeatable)")
    ap.add_argument("--record-dir", type=Path, help="override recording.directory")
    ap.add_argument("--no-record", action="store_true", help="disable MCAP recording")
    ap.add_argument("--log-level", type=parse_log_level, default="INFO",
                    help=f"one of {', '.join(LOG_LEVELS)} (INFO)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config)
        if args.can:  # validated like the file (udp_multicast only in a private netns)
            cfg = cfg.with_overrides({"can": {"interface": args.can[0], "channel": args.can[1]}})
        if args.listen or args.connect:
            cfg = replace(cfg, zenoh=replace(cfg.zenoh, listen=tuple(args.listen or ()),
                                             connect=tuple(args.connect or ())))
        if args.record_dir or args.no_record:
            rec = replace(cfg.recording, enabled=not args.no_record,
                          directory=args.record_dir or cfg.recording.directory)
            cfg = replace(cfg, recording=rec)
    except ConfigError as e:
        print(f"softarmd: invalid configuration:\n{e}", file=sys.stderr)
        return 2
    from softarmd.daemon.daemon import Daemon, StartupError

    try:
        daemon = Daemon(cfg)  # closes what it opened if a later part fails
    except Exception as e:
        print(f"softarmd: start-up failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %s: venting and stopping", signal.Signals(signum).name)
        daemon.request_stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        daemon.start()
    except StartupError as e:
        # start() stopped whatever it had started; closing the rest lets the process exit
        # (an open session or bus left behind kept it alive, deaf to SIGTERM).
        daemon.stop()
        print(f"softarmd: invalid configuration:\n{e}", file=sys.stderr)
        return 2
    log.info("running at %.0f Hz, CAN %s:%s, zenoh %s, prefix %s", cfg.loop.rate_hz,
             cfg.can.interface, cfg.can.channel, list(cfg.zenoh.listen or cfg.zenoh.connect),
             cfg.zenoh.prefix)
    while not daemon.wait(0.5):
        pass
    daemon.stop()
    log.info("stopped after %d cycles (%d overruns)", daemon.loop.cycle, daemon.loop.overruns)
    return 0


if __name__ == "__main__":
    sys.exit(main())
