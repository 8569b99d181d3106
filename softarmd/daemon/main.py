"""`softarmd`: the real-time control daemon's command line."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from dataclasses import replace
from pathlib import Path

from softarmd.daemon.config import DEFAULT_CONFIG_PATH, ConfigError, load_config

log = logging.getLogger("softarmd")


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
    ap.add_argument("--log-level", default="INFO")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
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
    from softarmd.daemon.daemon import Daemon

    try:
        daemon = Daemon(cfg)
    except Exception as e:
        print(f"softarmd: start-up failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %s: venting and stopping", signal.Signals(signum).name)
        daemon.request_stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    daemon.start()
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
