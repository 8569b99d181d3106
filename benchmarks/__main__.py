"""Run every benchmarks/bench_*.py in turn and print their figures.

    .venv/bin/python -m benchmarks              # all, with short durations
    .venv/bin/python -m benchmarks --only model # one (model, bench_model or bench_model.py)
    .venv/bin/python -m benchmarks --full       # each script's own (longer) defaults

Each benchmark runs in its own interpreter, so one's threads, sockets or compiled libraries
cannot disturb the next one's timings. Arguments after `--` go to every selected script.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# Short runs for the overview; a script not listed here runs with its own defaults.
SHORT_ARGS: dict[str, list[str]] = {
    "bench_can": ["--n", "5000"],
    "bench_frame_io": ["--cycles", "1000"],
    "bench_wire": ["--n", "5000", "--frames", "500"],
    "bench_loop": ["--duration-s", "5"],
    "bench_recording": ["--duration-s", "5", "--baseline-s", "2"],
    "bench_model": ["--max-n", "4", "--n", "5000"],
}


TIMED_OUT = -1


def run_one(cmd: list[str], timeout_s: float) -> int:
    """Exit code of the benchmark; TIMED_OUT after killing its whole process group (a
    benchmark may start daemons or plants of its own), 130 on Ctrl-C."""
    proc = subprocess.Popen(cmd, cwd=HERE.parent, start_new_session=True)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        print(f"\n(no exit after {timeout_s:.0f} s: stopping it)", flush=True)
        _kill_group(proc)
        return TIMED_OUT
    except KeyboardInterrupt:
        _kill_group(proc)
        return 130


def _kill_group(proc: subprocess.Popen) -> None:
    for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def discover() -> list[str]:
    return sorted(p.stem for p in HERE.glob("bench_*.py"))


def _name(text: str) -> str:
    stem = Path(text).stem
    return stem if stem.startswith("bench_") else f"bench_{stem}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", metavar="NAME",
                    help="run only this benchmark (repeatable), e.g. model or bench_wire")
    ap.add_argument("--full", action="store_true", help="use each script's own defaults")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    ap.add_argument("--timeout-s", type=float, default=900.0,
                    help="stop a benchmark (and its children) after this long [s]")
    args = ap.parse_args(argv)

    available = discover()
    if args.list:
        print("\n".join(available))
        return 0
    selected = available
    if args.only:
        wanted = [_name(o) for o in args.only]
        unknown = [w for w in wanted if w not in available]
        if unknown:
            print(f"unknown benchmark(s): {', '.join(unknown)}; available: "
                  f"{', '.join(available)}", file=sys.stderr)
            return 2
        selected = wanted

    results: list[tuple[str, int, float]] = []
    for name in selected:
        cmd = [sys.executable, str(HERE / f"{name}.py"),
               *([] if args.full else SHORT_ARGS.get(name, [])), *extra]
        print(f"\n=== {name}  ({' '.join(cmd[2:]) or 'defaults'})", flush=True)
        t0 = time.monotonic()
        rc = run_one(cmd, args.timeout_s)
        if rc == 130:
            print(f"\n{name}: interrupted", file=sys.stderr)
            return 130
        results.append((name, rc, time.monotonic() - t0))

    print("\n=== summary")
    for name, rc, dur in results:
        status = {0: "ok", TIMED_OUT: "TIMED OUT"}.get(rc, f"FAILED (exit {rc})")
        print(f"{name:24s} {status:18s} {dur:7.1f} s")
    return 0 if all(rc == 0 for _, rc, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
