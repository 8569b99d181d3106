"""The paper's Table II in simulation: circle and star, AC and ID, 0/12/25 g, low/high speed."""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

# Reproduction targets: AC's mean error at most 0.62 x ID's in every cell (the paper's 38 %),
# at most 0.5 cm on the circle and 1.5 cm on the star, never above the 1.2 bar ceiling.
AC_TO_ID_MAX = 0.62
AC_MEAN_MAX_CM = {"circle": 0.5, "star": 1.5}

TRAJECTORIES = ("circle", "star")
CONTROLLERS = ("ID", "AC")
LOADS_G = (0, 12, 25)
SPEEDS = ("low", "high")


def _case(args: tuple[str, str, int, str]) -> dict:
    from sim_bus.experiments.closed_loop import Scenario, run
    from softarmd.trajectory import paper_trajectory

    traj, ctl, load_g, speed = args
    log = run(Scenario(paper_trajectory(traj, speed), controller=ctl, payload_kg=load_g / 1000))
    row = {"trajectory": traj, "controller": ctl, "load_g": load_g, "speed": speed,
           **{k: round(v, 3) for k, v in log.tracking().items()}}
    sel = log.t >= log.path_start_s
    trace = {"x": log.x[sel][::4].tolist(), "x_d": log.x_d[sel][::4].tolist()}
    return {"row": row, "trace": trace}


def run_table(workers: int | None = None, progress=None) -> tuple[list[dict], dict]:
    cases = list(itertools.product(TRAJECTORIES, CONTROLLERS, LOADS_G, SPEEDS))
    workers = workers or min(len(cases), os.cpu_count() or 1)
    rows, traces = [], {}
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(_case, c): c for c in cases}
        for i, fut in enumerate(as_completed(futs), 1):
            res = fut.result()
            rows.append(res["row"])
            traces[futs[fut]] = res["trace"]
            if progress:
                progress(i, len(cases), res["row"])
    order = {c: i for i, c in enumerate(cases)}
    rows.sort(key=lambda r: order[(r["trajectory"], r["controller"], r["load_g"], r["speed"])])
    return rows, traces


def format_table(rows: list[dict]) -> str:
    head = (f"{'traj':6} {'ctl':3} {'load':>4} | {'low: Me':>8} {'mu':>6} {'sigma':>6} | "
            f"{'high: Me':>8} {'mu':>6} {'sigma':>6} | {'p_max':>5}")
    lines = [head, "-" * len(head)]
    by = {(r["trajectory"], r["controller"], r["load_g"], r["speed"]): r for r in rows}
    for traj, ctl, load in itertools.product(TRAJECTORIES, CONTROLLERS, LOADS_G):
        lo, hi = by.get((traj, ctl, load, "low")), by.get((traj, ctl, load, "high"))
        if not (lo and hi):
            continue
        p_max = max(lo["max_pressure_bar"], hi["max_pressure_bar"])
        lines.append(
            f"{traj:6} {ctl:3} {load:4d} | {lo['max_error_cm']:8.2f} {lo['mean_error_cm']:6.2f} "
            f"{lo['std_error_cm']:6.2f} | {hi['max_error_cm']:8.2f} {hi['mean_error_cm']:6.2f} "
            f"{hi['std_error_cm']:6.2f} | {p_max:5.2f}")
    return "\n".join(lines)


def check_targets(rows: list[dict]) -> list[str]:
    """One line per violated reproduction target (empty when all hold), plus a summary."""
    by = {(r["trajectory"], r["controller"], r["load_g"], r["speed"]): r for r in rows}
    bad, ratios = [], []
    for traj, load, speed in itertools.product(TRAJECTORIES, LOADS_G, SPEEDS):
        ac, idc = by.get((traj, "AC", load, speed)), by.get((traj, "ID", load, speed))
        if ac is None:
            continue
        cell = f"{traj} {load} g {speed}"
        if ac["mean_error_cm"] > AC_MEAN_MAX_CM[traj]:
            bad.append(f"{cell}: AC mean {ac['mean_error_cm']:.2f} cm > "
                       f"{AC_MEAN_MAX_CM[traj]} cm")
        if ac["max_pressure_bar"] > 1.2 + 1e-9:
            bad.append(f"{cell}: AC pressure {ac['max_pressure_bar']:.3f} bar > 1.2 bar")
        if idc is not None:
            ratio = ac["mean_error_cm"] / idc["mean_error_cm"]
            ratios.append(ratio)
            if ratio > AC_TO_ID_MAX:
                bad.append(f"{cell}: AC/ID mean error {ratio:.2f} > {AC_TO_ID_MAX}")
    summary = (f"targets: {'all met' if not bad else f'{len(bad)} missed'}; "
               f"worst AC/ID ratio {max(ratios, default=float('nan')):.3f}")
    return [*bad, summary]


def plot_figures(traces: dict, out_dir: Path) -> list[Path]:
    """Top views like the paper's Fig. 5 (circle) and Fig. 6 (star): AC blue, ID red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fig_no, traj in ((5, "circle"), (6, "star")):
        fig, axes = plt.subplots(2, 3, figsize=(13, 8.5), sharex=True, sharey=True)
        for (row, speed), (col, load) in itertools.product(enumerate(SPEEDS),
                                                           enumerate(LOADS_G)):
            ax = axes[row][col]
            for ctl, color in (("ID", "tab:red"), ("AC", "tab:blue")):
                tr = traces.get((traj, ctl, load, speed))
                if tr is None:
                    continue
                x = np.asarray(tr["x"]) * 100
                ax.plot(x[:, 0], x[:, 1], color=color, lw=1.2, label=ctl)
            tr = traces.get((traj, "AC", load, speed))
            if tr is not None:
                xd = np.asarray(tr["x_d"]) * 100
                ax.plot(xd[:, 0], xd[:, 1], "k:", lw=1.5, label="reference")
            ax.set_title(f"{load} g payload, {speed} speed")
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("x [cm]")
            if col == 0:
                ax.set_ylabel("y [cm]")
        axes[0][0].legend(loc="upper right")
        fig.suptitle(f"Fig. {fig_no} (simulation): {traj} tracking, AC vs ID")
        fig.tight_layout()
        path = out_dir / f"fig{fig_no}_{traj}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main(as_json: bool = False, out_dir: Path = Path("runs/table2")) -> int:
    t0 = time.monotonic()

    def progress(i: int, n: int, row: dict) -> None:
        print(f"[{i:2d}/{n}] {row['trajectory']:6} {row['controller']} {row['load_g']:2d} g "
              f"{row['speed']:4}: mean {row['mean_error_cm']:.2f} cm "
              f"({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)

    rows, traces = run_table(progress=progress)
    figs = plot_figures(traces, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "table2.json").write_text(json.dumps({"rows": rows}, indent=1))
    if as_json:
        print(json.dumps({"rows": rows}))
    else:
        print(format_table(rows))
        print("\n".join(check_targets(rows)))
        print("figures: " + ", ".join(str(p) for p in figs))
    return 0
