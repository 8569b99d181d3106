"""softarmctl: command and watch a running softarmd over Zenoh.

Exit codes: 0 accepted, 1 refused (reason printed), 2 no reply / timeout / cannot connect,
64 usage error. ``watch`` exits 0 once it has shown telemetry, 2 if none arrived. A timeout
never reads as a refusal: the command carries --timeout, the daemon starts nothing once it has
passed, and softarmctl says the state is unknown (check status).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from softarmd.wire.codec import PayloadError, loads_object
from softarmd.wire.commands import CONTROLLERS, GAIN_SPECS, SPEEDS, Reply
from softarmd.wire.keys import DEFAULT_PREFIX, WireKeys
from softarmd.wire.rpc import CommandClient, NoReplyError
from softarmd.wire.session import CLIENT_CONFIG, SessionError, open_session

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_NO_REPLY = 2
EXIT_USAGE = 64  # sysexits EX_USAGE: keeps argparse's default 2 from meaning "no reply"

MAX_TELEMETRY_BYTES = 64 * 1024
WATCH_REFRESH_S = 0.1


class UsageError(Exception):
    """Bad command-line input found after argparse (e.g. a malformed waypoint file)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _gain_pair(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a number") from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="softarmctl",
        description="Command and watch softarmd over Zenoh.",
        epilog="exit codes: 0 accepted, 1 refused, 2 no reply/timeout/cannot connect, "
        "64 usage error",
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="daemon endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; default: from --config)",
    )
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix ({DEFAULT_PREFIX})")
    p.add_argument(
        "--config",
        type=Path,
        default=CLIENT_CONFIG,
        help="zenoh json5 client config (credentials go here; default: the shipped one)",
    )
    p.add_argument("--timeout", type=float, default=2.0,
                   help="reply timeout in s (2); sent with the command: the daemon starts "
                   "nothing once it has passed")
    p.add_argument("--json", action="store_true", help="print replies as JSON")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for name, doc in (
        ("arm", "enable valves and closed-loop control"),
        ("disarm", "vent and disable valves"),
        ("stop", "stop the current trajectory and hold"),
        ("estop", "emergency stop (latched until reset)"),
        ("reset", "leave FAULT/ESTOP"),
        ("reset-adaptation", "reset the adaptive controller's estimates"),
        ("status", "print the daemon status"),
    ):
        sub.add_parser(name, help=doc, description=doc)

    run = sub.add_parser("run", help="run a trajectory", description="run a trajectory")
    run_sub = run.add_subparsers(dest="trajectory", required=True, metavar="TRAJECTORY")
    for traj in ("circle", "star"):
        t = run_sub.add_parser(traj, help=f"the {traj} trajectory")
        t.add_argument("--speed", choices=SPEEDS, default="low")
    wp = run_sub.add_parser(
        "waypoints",
        help="tip waypoints in the world frame",
        description="Waypoints from --file (JSON {points_m, times_s} or CSV rows t,x,y,z) "
        "or repeated --point T X Y Z; m and s, times strictly increasing.",
    )
    src = wp.add_mutually_exclusive_group(required=True)
    src.add_argument("--file", type=Path, help="JSON or CSV waypoint file")
    src.add_argument(
        "--point",
        nargs=4,
        type=float,
        action="append",
        metavar=("T", "X", "Y", "Z"),
        help="one waypoint: time s, position m (repeatable)",
    )

    sel = sub.add_parser("select-controller", aliases=["controller"], help="select the controller")
    sel.add_argument("controller", choices=CONTROLLERS)

    gains = sub.add_parser(
        "set-gains",
        aliases=["gains"],
        help="set named gains",
        description="Gains: "
        + "; ".join(f"{n} [{s.controller}] {s.interval(n)}" for n, s in GAIN_SPECS.items()),
    )
    gains.add_argument("pairs", nargs="+", type=_gain_pair, metavar="NAME=VALUE")

    watch = sub.add_parser("watch", help="live telemetry display")
    watch.add_argument("--count", type=int, help="stop after N telemetry samples")
    watch.add_argument("--duration", type=float, help="stop after S seconds")
    return p


# --- commands ----------------------------------------------------------------------------


def read_waypoints(path: Path) -> dict[str, Any]:
    """Load waypoints as command fields; raises UsageError saying what was wrong."""
    try:
        text = path.read_text()
    except OSError as e:
        raise UsageError(f"cannot read waypoint file: {e}") from None
    if path.suffix.lower() == ".json":
        try:
            obj = json.loads(text)
        except ValueError as e:
            raise UsageError(f"{path}: not valid JSON: {e}") from None
        if not isinstance(obj, dict) or set(obj) != {"points_m", "times_s"}:
            raise UsageError(f"{path}: expected an object with exactly points_m and times_s")
        return {"trajectory": "waypoints", **obj}
    points, times = [], []
    for lineno, row in enumerate(csv.reader(text.splitlines()), 1):
        if not row or row[0].strip().startswith("#"):
            continue
        try:
            t, x, y, z = (float(c) for c in row)
        except ValueError:
            if lineno == 1:
                continue  # a header line
            raise UsageError(f"{path}:{lineno}: expected 4 numbers t,x,y,z, got {row}") from None
        times.append(t)
        points.append([x, y, z])
    return {"trajectory": "waypoints", "points_m": points, "times_s": times}


def command_request(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """(verb, fields) for the parsed command line."""
    cmd = args.command
    if cmd == "run":
        if args.trajectory == "waypoints":
            if args.file is not None:
                return "run", read_waypoints(args.file)
            pts = args.point
            return "run", {
                "trajectory": "waypoints",
                "points_m": [p[1:] for p in pts],
                "times_s": [p[0] for p in pts],
            }
        return "run", {"trajectory": args.trajectory, "speed": args.speed}
    if cmd in ("select-controller", "controller"):
        return "select_controller", {"controller": args.controller}
    if cmd in ("set-gains", "gains"):
        return "set_gains", {"gains": dict(args.pairs)}
    return cmd.replace("-", "_"), {}


def print_reply(reply: Reply, as_json: bool, out: TextIO, err: TextIO) -> int:
    if as_json:
        print(json.dumps({"ok": reply.ok, "reason": reply.reason, "data": reply.data}), file=out)
    elif reply.ok:
        print("accepted" + (f": {reply.reason}" if reply.reason else ""), file=out)
        for k, v in reply.data.items():
            print(f"  {k:<18} {json.dumps(v) if not isinstance(v, str) else v}", file=out)
    else:
        print(f"refused: {reply.reason}", file=err)
    return EXIT_OK if reply.ok else EXIT_REFUSED


# --- watch -------------------------------------------------------------------------------


def _vec(v: Any, scale: float = 1.0, fmt: str = "{:8.4f}") -> str:
    if not isinstance(v, list):
        return "   -"
    return " ".join(fmt.format(x * scale) if isinstance(x, int | float) else "    null" for x in v)


def _num(v: Any, fmt: str, scale: float = 1.0) -> str:
    return fmt.format(v * scale) if isinstance(v, int | float) and math.isfinite(v) else "-"


def render_telemetry(t: dict[str, Any], prefix: str, n: int, last_event: str) -> list[str]:
    """Lines of the watch display for telemetry sample ``t`` (the n-th received)."""
    faults = t.get("faults") or []
    return [
        f"{prefix}  state {t.get('state', '-')}  controller {t.get('controller', '-')}  "
        f"t {_num(t.get('t'), '{:.3f}')} s  [#{n}]",
        f"tip error  {_num(t.get('tip_error_m'), '{:8.2f}', 1e3)} mm",
        f"x      m   {_vec(t.get('x'))}",
        f"x_d    m   {_vec(t.get('x_d'))}",
        f"p_cmd  bar {_vec(t.get('p_cmd_bar'), fmt='{:6.3f}')}",
        f"p_meas bar {_vec(t.get('p_meas_bar'), fmt='{:6.3f}')}",
        f"loop {_num(t.get('loop_rate_hz'), '{:7.1f}')} Hz   "
        f"wake {_num(t.get('wake_latency_us'), '{:6.0f}')} us   "
        f"work {_num(t.get('work_time_us'), '{:6.0f}')} us   "
        f"mocap->CAN {_num(t.get('mocap_to_can_ms'), '{:5.1f}')} ms   "
        f"overruns {t.get('overruns', '-')}",
        f"faults {', '.join(map(str, faults)) if faults else 'none'}",
        f"event  {last_event or '-'}",
    ]


class _Latest:
    """Latest decoded telemetry and event, filled by Zenoh callbacks, read by the display."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.changed = threading.Event()
        self.telemetry: dict[str, Any] | None = None
        self.count = 0
        self.bad = 0
        self.event = ""

    def on_telemetry(self, sample: Any) -> None:
        try:
            obj = loads_object(sample.payload.to_bytes(), MAX_TELEMETRY_BYTES)
        except PayloadError:
            with self.lock:
                self.bad += 1
            return
        with self.lock:
            self.telemetry = obj
            self.count += 1
        self.changed.set()

    def on_event(self, sample: Any) -> None:
        try:
            obj = loads_object(sample.payload.to_bytes(), MAX_TELEMETRY_BYTES)
        except PayloadError:
            return
        with self.lock:
            self.event = f"[{obj.get('kind', '?')}] {str(obj.get('message', ''))[:80]}"
        self.changed.set()


def watch(
    session: Any, keys: WireKeys, count: int | None, duration: float | None, out: TextIO
) -> int:
    latest = _Latest()
    subs = [
        session.declare_subscriber(keys.telemetry, latest.on_telemetry),
        session.declare_subscriber(keys.events_all, latest.on_event),
    ]
    tty = out.isatty()
    drawn = 0
    shown = 0
    deadline = None if duration is None else time.monotonic() + duration
    try:
        while True:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            latest.changed.wait(
                WATCH_REFRESH_S if remaining is None else min(WATCH_REFRESH_S, remaining)
            )
            latest.changed.clear()
            with latest.lock:
                tel, n, event = latest.telemetry, latest.count, latest.event
            if tel is not None and n != shown:
                lines = render_telemetry(tel, keys.prefix, n, event)
                if tty:
                    # Cursor up over the previous frame, clear to end of screen, redraw.
                    out.write((f"\x1b[{drawn}F" if drawn else "") + "\x1b[J")
                    out.write("\n".join(lines) + "\n")
                    drawn = len(lines)
                else:
                    out.write(" | ".join(lines) + "\n")
                out.flush()
                shown = n
            if count is not None and n >= count:
                break
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
    if shown == 0:
        print(f"no telemetry on {keys.telemetry}", file=sys.stderr)
        return EXIT_NO_REPLY
    return EXIT_OK


# --- entry point -------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already printed
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    try:
        keys = WireKeys(prefix=args.prefix)
        if args.command == "watch":
            if args.count is not None and args.count < 1:
                raise UsageError("--count must be >= 1")
            if args.duration is not None and not args.duration > 0:
                raise UsageError("--duration must be > 0")
        else:
            if not (math.isfinite(args.timeout) and args.timeout > 0):
                raise UsageError("--timeout must be a positive number of seconds")
            verb, fields = command_request(args)
    except (UsageError, ValueError) as e:
        print(f"softarmctl: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        session = open_session(args.config, connect=args.connect)
    except SessionError as e:
        print(f"softarmctl: {e}", file=sys.stderr)
        return EXIT_NO_REPLY
    try:
        if args.command == "watch":
            return watch(session, keys, args.count, args.duration, sys.stdout)
        try:
            reply = CommandClient(session, keys).call(verb, timeout_s=args.timeout, **fields)
        except NoReplyError as e:
            print(f"timed out, no reply: {e}", file=sys.stderr)
            return EXIT_NO_REPLY
        except ValueError as e:  # e.g. a non-finite gain: refused before sending
            print(f"refused: {e}", file=sys.stderr)
            return EXIT_REFUSED
        return print_reply(reply, args.json, sys.stdout, sys.stderr)
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
