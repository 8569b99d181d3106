"""`softarm`: the researcher's and operator's tools.

    softarm demo          daemon + virtual plant tracking the paper's circle (the main job)
    softarm table2        the paper's Table II in simulation, --plant pcc|rod (+ Fig. 5/6 PNGs)
    softarm model-compare step response: centroid vs tip-mass model vs the simulated arm
    softarm identify      stiffness/damping identification from sinusoidal pressure runs
    softarm plot LOG      tracking and pressure figures from a recorded MCAP log
    softarm metrics LOG   Table II figures from a recorded MCAP log
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim_bus.plant import PLANT_KINDS as PLANTS
from softarmd.daemon.loop import LAW_OF


def _table2(args: argparse.Namespace) -> int:
    from sim_bus.experiments.table2 import main

    return main(as_json=args.json, out_dir=args.out, plant=args.plant, workers=args.workers)


def _model_compare(args: argparse.Namespace) -> int:
    from sim_bus.experiments.model_compare import main

    return main(args.out)


def _identify(args: argparse.Namespace) -> int:
    from sim_bus.experiments.identify import main

    return main(log=args.log, out_dir=args.out)


def _plot(args: argparse.Namespace) -> int:
    from softarmd.recording.plot import plot_log

    out = args.out or (args.log if args.log.is_dir() else args.log.parent)
    for p in plot_log(args.log, out):
        print(p)
    return 0


def _metrics(args: argparse.Namespace) -> int:
    from softarmd.recording import read_cycles
    from softarmd.recording.metrics import metrics_json, tracking_metrics

    print(metrics_json(tracking_metrics(read_cycles(args.log))))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from softarmd.demo import run_demo

    return run_demo(args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="softarm", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="daemon + virtual plant tracking a trajectory")
    d.add_argument("--trajectory", choices=("circle", "star"), default="circle")
    d.add_argument("--speed", choices=("low", "high"), default="low")
    d.add_argument("--controller", choices=tuple(LAW_OF), default="AC")
    d.add_argument("--plant", choices=PLANTS, default="pcc",
                   help="simulated arm: pcc (the model's Lagrangian) or rod (independent)")
    d.add_argument("--payload-g", type=float, default=25.0,
                   help="tip payload of the simulated arm, unknown to the controller [g]")
    d.add_argument("--can", default="virtual:softarm-demo",
                   help="INTERFACE:CHANNEL, e.g. socketcan:vcan0 (then the plant runs as a "
                        "separate process)")
    d.add_argument("--port", type=int, default=7447, help="loopback Zenoh port of the daemon")
    d.add_argument("--out", type=Path, default=Path("runs"), help="output directory")
    d.add_argument("--separate-processes", action="store_true",
                   help="run the virtual plant as its own process (needs a shared CAN bus)")
    d.set_defaults(fn=_demo)
    t = sub.add_parser("table2", help="the paper's Table II in simulation")
    t.add_argument("--plant", choices=PLANTS, default="pcc",
                   help="simulated arm: pcc (the model's Lagrangian) or rod (independent)")
    t.add_argument("--json", action="store_true", help="print the rows as JSON")
    t.add_argument("--workers", type=int, default=None,
                   help="parallel processes (default: one per core)")
    t.add_argument("--out", type=Path, default=Path("runs/table2"))
    t.set_defaults(fn=_table2)
    m = sub.add_parser("model-compare", help="centroid vs tip-mass step response")
    m.add_argument("--out", type=Path, default=Path("runs/model-compare"))
    m.set_defaults(fn=_model_compare)
    i = sub.add_parser("identify", help="identify stiffness and damping")
    i.add_argument("log", type=Path, nargs="?", help="recorded MCAP run (default: simulate)")
    i.add_argument("--out", type=Path, default=Path("runs/identify"))
    i.set_defaults(fn=_identify)
    p = sub.add_parser("plot", help="figures from a recorded MCAP log")
    p.add_argument("log", type=Path)
    p.add_argument("--out", type=Path)
    p.set_defaults(fn=_plot)
    q = sub.add_parser("metrics", help="Table II figures from a recorded MCAP log")
    q.add_argument("log", type=Path)
    q.set_defaults(fn=_metrics)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
