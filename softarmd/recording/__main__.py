"""Command line for recorded logs.

    python -m softarmd.recording metrics PATH [--all] [--json]  Table II figures (RUNNING cycles)
    python -m softarmd.recording plot PATH OUT_DIR              PNG figures
    python -m softarmd.recording events PATH                    events, one per line
    python -m softarmd.recording info PATH                      files, cycles, layout, truncation

PATH is one .mcap file or a directory of rotated files. A figure with no cycles to compute it
from prints as n/a (null with --json, as in `softarm metrics`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from softarmd.recording.metrics import format_metrics, metrics_json, tracking_metrics
from softarmd.recording.reader import read_log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m softarmd.recording", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("metrics")
    m.add_argument("path", type=Path)
    m.add_argument("--all", action="store_true", help="every cycle, not only RUNNING ones")
    m.add_argument("--json", action="store_true")
    p = sub.add_parser("plot")
    p.add_argument("path", type=Path)
    p.add_argument("out_dir", type=Path)
    for name in ("events", "info"):
        sub.add_parser(name).add_argument("path", type=Path)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "plot":
            from softarmd.recording.plot import plot_log  # matplotlib only when plotting

            for f in plot_log(args.path, args.out_dir):
                print(f)
            return 0
        log = read_log(args.path)
        if args.cmd == "metrics":
            res = tracking_metrics(log.cycles, only_running=not args.all)
            print(metrics_json(res) if args.json else format_metrics(res))
        elif args.cmd == "events":
            for e in log.events:
                print(f"{e['t_mono_ns']} {e['kind']:>10}  {e['message']}  {json.dumps(e['data'])}")
        else:
            n = len(log.cycles.get("cycle", []))
            print(f"files: {len(log.files)}  cycles: {n}  events: {len(log.events)}")
            for f in log.files:
                mark = "  (truncated: no summary; read up to the last complete chunk)"
                print(f"  {f}{mark if f in log.truncated else ''}")
            if log.layout is not None:
                print(f"layout: {log.layout.to_json()}")
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
