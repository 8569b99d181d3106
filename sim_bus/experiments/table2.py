"""The paper's Table II in simulation: circle and star, every controller of the daemon, 0/12/25 g,
low/high speed, on the PCC plant or the independent rod plant. Every cell is one run of the
daemon's own loop (`sim_loop.py`); cells run in parallel, one process per core.

    softarm table2 [--plant pcc|rod] [--json] [--out runs/table2]
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from drivers.protocol import PRESSURE_LIMIT_BAR as PRESSURE_MAX_BAR
from sim_bus.plant import PLANT_KINDS as PLANTS
from softarmd.daemon.loop import LAW_OF

# Reproduction targets per plant. PCC (the paper's): AC's mean error at most 0.62 x ID's in
# every cell (the paper's 38 %), at most 0.5 cm on the circle and 1.5 cm on the star. Rod (issue
# 11): at most 0.3 / 0.6 cm, 0.62 x ID and 0.8 x the practitioner baseline, saturated in at most
# 5 % of the path's cycles. Never above the 1.2 bar ceiling.
AC_TO_ID_MAX = 0.62
AC_TO_BASELINE_MAX = 0.8
AC_MEAN_MAX_CM = {"pcc": {"circle": 0.5, "star": 1.5}, "rod": {"circle": 0.3, "star": 0.6}}
AC_SATURATED_MAX = {"pcc": 1.0, "rod": 0.05}

TRAJECTORIES = ("circle", "star")
CONTROLLERS = tuple(LAW_OF)  # AC, ID and whatever else the daemon can run
LOADS_G = (0, 12, 25)
SPEEDS = ("low", "high")
COLORS = {"AC": "tab:blue", "ID": "tab:red"}


def _case(args: tuple[str, str, str, int, str]) -> dict:
    from sim_bus.experiments.sim_loop import Scenario, run
    from softarmd.trajectory import paper_trajectory

    plant, traj, ctl, load_g, speed = args
    t0, cpu0 = time.monotonic(), time.process_time()
    log = run(Scenario(paper_trajectory(traj, speed), controller=ctl, payload_kg=load_g / 1000,
                       plant=plant))
    row = {"plant": plant, "trajectory": traj, "controller": ctl, "load_g": load_g,
           "speed": speed, **{k: round(v, 3) for k, v in log.tracking().items()},
           "end_state": log.end_state, "faults": log.faults,
           "wall_s": round(time.monotonic() - t0, 1),
           "cpu_s": round(time.process_time() - cpu0, 1)}
    sel = log.t >= log.path_start_s
    trace = {"x": log.x[sel][::4].tolist(), "x_d": log.x_d[sel][::4].tolist()}
    return {"row": row, "trace": trace}


def cases(plant: str, controllers: tuple[str, ...] = CONTROLLERS,
          trajectories: tuple[str, ...] = TRAJECTORIES, loads_g: tuple[int, ...] = LOADS_G,
          speeds: tuple[str, ...] = SPEEDS) -> list[tuple[str, str, str, int, str]]:
    return [(plant, *c) for c in itertools.product(trajectories, controllers, loads_g, speeds)]


def run_table(plant: str = "pcc", workers: int | None = None, progress=None,
              case_list: list | None = None) -> tuple[list[dict], dict]:
    todo = case_list or cases(plant)
    workers = workers or min(len(todo), os.cpu_count() or 1)
    rows, traces = [], {}
    # Longest cells first, so the last worker is not left alone with a long one.
    order = sorted(todo, key=lambda c: (c[1] != "star", c[4] != "low"))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(_case, c): c for c in order}
        for i, fut in enumerate(as_completed(futs), 1):
            res = fut.result()
            rows.append(res["row"])
            traces[futs[fut][1:]] = res["trace"]
            if progress:
                progress(i, len(todo), res["row"])
    index = {c[1:]: i for i, c in enumerate(todo)}
    rows.sort(key=lambda r: index[_key(r)])
    return rows, traces


def _key(r: dict) -> tuple:
    return (r["trajectory"], r["controller"], r["load_g"], r["speed"])


def format_table(rows: list[dict]) -> str:
    head = (f"{'traj':6} {'ctl':4} {'load':>4} | {'low: Me':>8} {'mu':>6} {'sigma':>6} | "
            f"{'high: Me':>8} {'mu':>6} {'sigma':>6} | {'p_max':>5} {'sat':>5}")
    lines = [head, "-" * len(head)]
    by = {_key(r): r for r in rows}
    ctls = [c for c in CONTROLLERS if any(r["controller"] == c for r in rows)]
    ctls += sorted({r["controller"] for r in rows} - set(ctls))
    for traj, ctl, load in itertools.product(TRAJECTORIES, ctls, LOADS_G):
        lo, hi = by.get((traj, ctl, load, "low")), by.get((traj, ctl, load, "high"))
        if not (lo and hi):
            continue
        p_max = max(lo["max_commanded_bar"], hi["max_commanded_bar"])
        sat = max(lo["saturated_fraction"], hi["saturated_fraction"])
        lines.append(
            f"{traj:6} {ctl:4} {load:4d} | {lo['max_error_cm']:8.2f} {lo['mean_error_cm']:6.2f} "
            f"{lo['std_error_cm']:6.2f} | {hi['max_error_cm']:8.2f} {hi['mean_error_cm']:6.2f} "
            f"{hi['std_error_cm']:6.2f} | {p_max:5.2f} {sat:5.2f}")
    return "\n".join(lines)


def check_targets(rows: list[dict], plant: str = "pcc",
                  pcc_rows: list[dict] | None = None) -> list[str]:
    """One line per violated target (empty when all hold), plus a summary line. With
    `pcc_rows` (the PCC plant's table) the rod plant's AC cells must also stay within 2x."""
    by = {_key(r): r for r in rows}
    pcc = {_key(r): r for r in pcc_rows or []}
    others = sorted({r["controller"] for r in rows} - {"AC", "ID"})
    bad, ratios = [], {"ID": [], **{o: [] for o in others}}
    for traj, load, speed in itertools.product(TRAJECTORIES, LOADS_G, SPEEDS):
        ac = by.get((traj, "AC", load, speed))
        if ac is None:
            continue
        cell = f"{traj} {load} g {speed}"
        mean = ac["mean_error_cm"]
        if ac.get("end_state", "ARMED") != "ARMED":
            bad.append(f"{cell}: AC run ended {ac['end_state']} {ac.get('faults')}")
        if mean > AC_MEAN_MAX_CM[plant][traj]:
            bad.append(f"{cell}: AC mean {mean:.2f} cm > {AC_MEAN_MAX_CM[plant][traj]} cm")
        if ac["saturated_fraction"] > AC_SATURATED_MAX[plant]:
            bad.append(f"{cell}: AC saturated in {100 * ac['saturated_fraction']:.1f} % of "
                       f"the cycles > {100 * AC_SATURATED_MAX[plant]:.0f} %")
        ref = pcc.get((traj, "AC", load, speed))
        if ref is not None and mean > 2 * ref["mean_error_cm"]:
            bad.append(f"{cell}: AC mean {mean:.2f} cm > 2x the PCC plant's "
                       f"{ref['mean_error_cm']:.2f} cm")
        for ctl, limit in (("ID", AC_TO_ID_MAX), *((o, AC_TO_BASELINE_MAX) for o in others)):
            other = by.get((traj, ctl, load, speed))
            if other is None:
                continue
            ratio = mean / other["mean_error_cm"]
            ratios[ctl].append(ratio)
            if ratio > limit:
                bad.append(f"{cell}: AC/{ctl} mean error {ratio:.2f} > {limit}")
    for r in rows:
        if r["max_commanded_bar"] > PRESSURE_MAX_BAR + 1e-9:
            bad.append(f"{' '.join(str(v) for v in _key(r))}: {r['max_commanded_bar']:.3f} bar "
                       f"> {PRESSURE_MAX_BAR} bar")
    worst = "; ".join(f"worst AC/{c} ratio {max(v):.3f}" for c, v in ratios.items() if v)
    summary = f"targets ({plant}): {'all met' if not bad else f'{len(bad)} missed'}; {worst}"
    return [*bad, summary]


def plot_figures(traces: dict, out_dir: Path, plant: str = "pcc") -> list[Path]:
    """Top views like the paper's Fig. 5 (circle) and Fig. 6 (star), one line per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    ctls = sorted({k[1] for k in traces}, key=lambda c: (c != "ID", c != "AC", c))
    paths = []
    for fig_no, traj in ((5, "circle"), (6, "star")):
        fig, axes = plt.subplots(2, 3, figsize=(13, 8.5), sharex=True, sharey=True)
        for (row, speed), (col, load) in itertools.product(enumerate(SPEEDS),
                                                           enumerate(LOADS_G)):
            ax = axes[row][col]
            for ctl in ctls:
                tr = traces.get((traj, ctl, load, speed))
                if tr is None:
                    continue
                x = np.asarray(tr["x"]) * 100
                ax.plot(x[:, 0], x[:, 1], color=COLORS.get(ctl, "tab:green"), lw=1.2,
                        label=ctl)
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
        fig.suptitle(f"Fig. {fig_no} (simulation, {plant} plant): {traj} tracking")
        fig.tight_layout()
        path = out_dir / f"fig{fig_no}_{traj}_{plant}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main(as_json: bool = False, out_dir: Path = Path("runs/table2"), plant: str = "pcc",
         workers: int | None = None) -> int:
    if plant not in PLANTS:
        raise ValueError(f"plant: must be one of {PLANTS}, got {plant!r}")
    t0 = time.monotonic()

    def progress(i: int, n: int, row: dict) -> None:
        print(f"[{i:2d}/{n}] {plant} {row['trajectory']:6} {row['controller']} "
              f"{row['load_g']:2d} g {row['speed']:4}: mean {row['mean_error_cm']:.2f} cm "
              f"({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)

    rows, traces = run_table(plant, workers=workers, progress=progress)
    elapsed = time.monotonic() - t0
    cpu = sum(r["cpu_s"] for r in rows)
    figs = plot_figures(traces, out_dir, plant)
    out_dir.mkdir(parents=True, exist_ok=True)
    pcc_path = out_dir / "table2_pcc.json"
    pcc_rows = (json.loads(pcc_path.read_text())["rows"]
                if plant == "rod" and pcc_path.exists() else None)
    (out_dir / f"table2_{plant}.json").write_text(json.dumps(
        {"plant": plant, "wall_s": round(elapsed, 1), "cpu_s": round(cpu, 1), "rows": rows},
        indent=1))
    if as_json:
        print(json.dumps({"plant": plant, "rows": rows}))
    else:
        print(format_table(rows))
        print("\n".join(check_targets(rows, plant, pcc_rows)))
        print(f"{len(rows)} cells in {elapsed:.0f} s ({cpu:.0f} s of CPU in the cells); figures: "
              + ", ".join(str(p) for p in figs))
    return 0
