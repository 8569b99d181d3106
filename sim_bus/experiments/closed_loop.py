"""Controller + estimator + simulated arm in one process, stepped on exact simulated time.

The same pieces the daemon runs (estimator, compiled controller) close the loop around the plant
(true parameters, payload, valves, mocap); only the wire is left out, so runs are deterministic
and fast. Used by `softarm table2`, the tests and the benchmarks.

The task-space laws close on the measured tip (the mocap's tip body through the estimator's
tip filter), or on the estimate's PCC tip with `Controller(tip_source="model")`; in "truth"
runs the tip is the plant's exact one. `Scenario.plant` picks the arm model ("pcc": the
controller's own Lagrangian with true parameters; "rod": the independent rod,
`sim_bus.plant.make_plant`).

`Scenario.state` chooses what the controller sees: "mocap" (the daemon's path: mocap frames ->
estimator -> (phi, theta)), "mocap_uv" (the estimator's bending vectors, `Controller(coords=
"uv")`), or "truth" (the plant's exact state, for ablations that separate sensing from
actuation effects).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim_bus.plant import (
    PLANT_KINDS,
    ArmPlant,
    MocapConfig,
    MocapModel,
    ValveBank,
    make_plant,
    true_params,
)
from softarmd.control import Controller
from softarmd.estimate import ConfigurationEstimator
from softarmd.model import ArmParams
from softarmd.trajectory import Trajectory

# World pose of the base: the arm hangs, so the base z axis (along the arm) points down.
BASE_ROTATION = np.diag([1.0, -1.0, -1.0])
BASE_POSITION = np.zeros(3)
LAWS = {"AC": "ac_task", "ID": "id_task", "PID": "static_pid"}
STATE_SOURCES = {"mocap": "pcc", "mocap_uv": "uv", "truth": "uv"}  # -> controller coordinates


@dataclass
class RunLog:
    t: np.ndarray
    x: np.ndarray  # true tip, world [m]
    x_d: np.ndarray
    p_cmd: np.ndarray
    p_meas: np.ndarray
    a_hat: np.ndarray
    path_start_s: float
    extra: dict = field(default_factory=dict)
    saturated: np.ndarray | None = None  # 0/1 per logged cycle: some chamber at p_max

    def tracking(self) -> dict[str, float]:
        sel = self.t >= self.path_start_s
        err = np.linalg.norm(self.x[sel] - self.x_d[sel], axis=1) * 100.0
        sat = 0.0 if self.saturated is None else float(self.saturated[sel].mean())
        return {"max_error_cm": float(err.max()), "mean_error_cm": float(err.mean()),
                "std_error_cm": float(err.std()),
                "max_pressure_bar": float(self.p_cmd.max()), "saturated_fraction": sat}


@dataclass
class Scenario:
    trajectory: Trajectory  # world frame
    controller: str = "AC"
    payload_kg: float = 0.0
    rate_hz: float = 500.0
    mocap: MocapConfig = field(default_factory=MocapConfig)
    valve_tau_s: float = 0.03
    valve_dead_s: float = 0.01
    payload_columns: bool = False
    payload_change: tuple[float, float] | None = None  # (time s, new payload kg)
    log_every: int = 5
    state: str = "mocap"  # what the controller sees: "mocap", "mocap_uv" or "truth"
    plant: str = "pcc"  # "pcc" or "rod"


def _make_plant(kind: str, params: ArmParams):
    if kind not in PLANT_KINDS:
        raise ValueError(f"Scenario.plant: must be one of {PLANT_KINDS}, got {kind!r}")
    return ArmPlant(params) if kind == "pcc" else make_plant(kind, params)


def run(sc: Scenario, nominal: ArmParams | None = None, plant_params: ArmParams | None = None,
        controller: Controller | None = None) -> RunLog:
    nominal = nominal or ArmParams.paper()
    if sc.state not in STATE_SOURCES:
        raise ValueError(f"Scenario.state: must be one of {tuple(STATE_SOURCES)}, "
                         f"got {sc.state!r}")
    dt = 1.0 / sc.rate_hz
    ctrl = controller or Controller(nominal, dt=dt, payload_columns=sc.payload_columns,
                                    coords=STATE_SOURCES[sc.state])
    if ctrl.coords != STATE_SOURCES[sc.state]:
        raise ValueError(f"Scenario.state {sc.state!r} needs Controller(coords="
                         f"{STATE_SOURCES[sc.state]!r}), the controller has {ctrl.coords!r}")
    ctrl.select(LAWS[sc.controller])
    ctrl.reset_adaptation()
    plant = _make_plant(sc.plant, plant_params or true_params(sc.payload_kg, nominal))
    plant.set_payload(sc.payload_kg)
    valves = ValveBank(nominal.n_chambers, tau_s=sc.valve_tau_s, dead_time_s=sc.valve_dead_s,
                       dt=dt)
    mocap = MocapModel(sc.mocap, BASE_ROTATION, BASE_POSITION)
    est = ConfigurationEstimator(nominal.n)
    est.set_base_pose(BASE_ROTATION, BASE_POSITION)
    traj = sc.trajectory.to_base(BASE_ROTATION, BASE_POSITION)
    steps = int(traj.duration_s / dt) + 1
    q, dq, ref, tip = np.zeros(ctrl.nq), np.zeros(ctrl.nq), np.zeros(9), np.zeros(6)
    p_cmd = np.zeros(nominal.n_chambers)
    rows = steps // sc.log_every + 1
    log_t, log_x, log_xd = np.zeros(rows), np.zeros((rows, 3)), np.zeros((rows, 3))
    log_p, log_pm = np.zeros((rows, nominal.n_chambers)), np.zeros((rows, nominal.n_chambers))
    log_a = np.zeros((rows, ctrl.r))
    log_sat = np.zeros(rows)
    saturated = 0.0
    r = 0
    for k in range(steps):
        t = k * dt
        t_ns = round(t * 1e9)
        if sc.payload_change is not None and abs(t - sc.payload_change[0]) < dt / 2:
            plant.set_payload(sc.payload_change[1])
        if mocap.due(t_ns):
            mocap.capture(t_ns, plant.frames_base())
        for fr in mocap.deliver(t_ns):
            est.add_sample(fr.quats_wxyz, fr.t_capture_ns, fr.positions)
        if sc.state == "truth":
            np.copyto(q, plant.q)
            np.copyto(dq, plant.dq)
            x_now = plant.tip_base()  # exact; the rate by a backward difference (any plant)
            tip[3:] = 0.0 if k == 0 else (x_now - tip[:3]) / dt
            tip[:3] = x_now
            have = True
        elif sc.state == "mocap_uv":
            have = est.estimate_bending_into(t_ns, q, dq)
        else:
            have = est.estimate_into(t_ns, q, dq)
        if sc.state != "truth":
            have = est.tip_into(t_ns, tip) and have
        if have:
            traj.sample_into(t, ref)
            res = ctrl.step(q, dq, ref, tip)
            p_cmd[:] = res.p_bar if res.finite else 0.0
            saturated = float(res.saturated)
        p_meas = valves.step(p_cmd)
        plant.step(p_meas, dt)
        if k % sc.log_every == 0:
            log_t[r] = t
            log_x[r] = BASE_ROTATION @ plant.tip_base() + BASE_POSITION
            log_xd[r] = sc.trajectory.sample(t)[:3]
            log_p[r], log_pm[r], log_a[r] = p_cmd, p_meas, ctrl.a_hat
            log_sat[r] = saturated
            r += 1
    return RunLog(log_t[:r], log_x[:r], log_xd[:r], log_p[:r], log_pm[:r], log_a[:r],
                  sc.trajectory.path_start_s, saturated=log_sat[:r])


# -- figures from the command line -------------------------------------------------------------
CELL_TRAJECTORIES, CELL_LOADS_G, CELL_SPEEDS = ("circle", "star"), (0, 12, 25), ("low", "high")
RECOVERY_WINDOW_S = 0.5  # error averaged over this window when judging a payload recovery


def _cell(args: tuple) -> dict:
    from softarmd.control import StaticPidGains
    from softarmd.trajectory import paper_trajectory

    plant, ctl, traj, load_g, speed, tip_source, pid = args
    c = Controller(ArmParams.paper(), tip_source=tip_source,
                   pid_gains=StaticPidGains(**pid) if pid else None)
    log = run(Scenario(paper_trajectory(traj, speed), controller=ctl, payload_kg=load_g / 1000,
                       plant=plant), controller=c)
    return {"plant": plant, "controller": ctl, "trajectory": traj, "load_g": load_g,
            "speed": speed, "tip": tip_source, **{k: round(v, 4) for k, v in
                                                   log.tracking().items()}}


def payload_step(plant: str = "rod", change_after_s: float = 15.0, load_g: float = 25.0,
                 tip_source: str = "measured") -> dict:
    """AC on the slow circle, payload 0 -> load_g once change_after_s of the path has run.

    steady: mean error over the 5 s before the change; recovery_s: time after the change from
    which the error (mean over RECOVERY_WINDOW_S windows) stays within 1.5x steady."""
    from softarmd.trajectory import paper_trajectory

    traj = paper_trajectory("circle", "low")
    t_change = traj.path_start_s + change_after_s
    c = Controller(ArmParams.paper(), tip_source=tip_source)
    log = run(Scenario(traj, controller="AC", plant=plant,
                       payload_change=(t_change, load_g / 1000), log_every=1), controller=c)
    err = np.linalg.norm(log.x - log.x_d, axis=1) * 100.0
    steady = float(err[(log.t >= t_change - 5.0) & (log.t < t_change)].mean())
    w = max(1, round(RECOVERY_WINDOW_S / (log.t[1] - log.t[0])))
    after = np.flatnonzero(log.t >= t_change)
    smooth = np.convolve(err, np.ones(w) / w, mode="full")[w - 1:len(err) + w - 1]
    bad = after[smooth[after] > 1.5 * steady]
    last_bad = log.t[bad[-1]] if bad.size else t_change
    return {"plant": plant, "steady_cm": round(steady, 4),
            "peak_cm": round(float(err[after].max()), 4),
            "recovery_s": round(float(last_bad - t_change), 3),
            "end_s": round(float(log.t[-1] - t_change), 1)}


def tune_baseline(grid: dict[str, tuple[float, ...]], plant: str = "rod", workers: int = 2,
                  base: dict | None = None) -> list[dict]:
    """The baseline's gain search: every combination of `grid` (StaticPidGains fields) on the
    one tuning cell (circle, low speed, 0 g), sorted by mean error."""
    import itertools
    from concurrent.futures import ProcessPoolExecutor

    names = list(grid)
    combos = [{**(base or {}), **dict(zip(names, vals, strict=True))}
              for vals in itertools.product(*grid.values())]
    cells = [(plant, "PID", "circle", 0, "low", "measured", pid) for pid in combos]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = [{**pid, **r} for pid, r in zip(combos, pool.map(_cell, cells), strict=True)]
    return sorted(rows, key=lambda r: r["mean_error_cm"])


def main(argv: list[str] | None = None) -> int:
    """Every Table II cell for AC, ID and the baseline on one plant, in this module's loop:
    python -m sim_bus.experiments.closed_loop --plant rod [--tip model] [--json PATH]"""
    import argparse
    import json
    import sys
    from concurrent.futures import ProcessPoolExecutor

    ap = argparse.ArgumentParser(prog="python -m sim_bus.experiments.closed_loop")
    ap.add_argument("--plant", choices=PLANT_KINDS, default="pcc")
    ap.add_argument("--controllers", default="AC,ID,PID")
    ap.add_argument("--tip", choices=("measured", "model"), default="measured")
    ap.add_argument("--trajectories", default=",".join(CELL_TRAJECTORIES))
    ap.add_argument("--speeds", default=",".join(CELL_SPEEDS))
    ap.add_argument("--loads", default=",".join(map(str, CELL_LOADS_G)))
    ap.add_argument("--pid", default="", help="baseline gains, e.g. Kp=2,Ki=10")
    ap.add_argument("--payload-step", action="store_true", help="only the 0 -> 25 g step")
    ap.add_argument("--tune", default="", help="baseline search, e.g. 'Kp=2:5:10;Ki=10:50'")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    if a.payload_step:
        print(json.dumps(payload_step(a.plant, tip_source=a.tip)))
        return 0
    pid = {k: float(v) for k, v in (kv.split("=") for kv in a.pid.split(",") if kv)}
    if a.tune:
        grid = {k: tuple(float(x) for x in v.split(":"))
                for k, v in (kv.split("=") for kv in a.tune.split(";") if kv)}
        for r in tune_baseline(grid, a.plant, a.workers, pid):
            print(json.dumps(r))
        return 0
    # Controller by controller (AC first), each row on stderr as it completes.
    cells = [(a.plant, ctl, traj, int(load), speed, a.tip, pid)
             for ctl in a.controllers.split(",") for traj in a.trajectories.split(",")
             for load in a.loads.split(",") for speed in a.speeds.split(",")]
    rows = []
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        for row in pool.map(_cell, cells):
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    by = {(r["trajectory"], r["load_g"], r["speed"], r["controller"]): r for r in rows}
    ctls = a.controllers.split(",")
    print(f"plant {a.plant}, tip {a.tip}: mean / max error [cm], saturated [%], p_max [bar]")
    print(f"{'cell':18} | " + " | ".join(f"{c:>3}  mean   max  sat%  pmax" for c in ctls))
    for traj in a.trajectories.split(","):
        for load in a.loads.split(","):
            for speed in a.speeds.split(","):
                cols = []
                for c in ctls:
                    r = by[(traj, int(load), speed, c)]
                    cols.append(f"     {r['mean_error_cm']:5.3f} {r['max_error_cm']:5.2f} "
                                f"{100 * r['saturated_fraction']:5.1f} "
                                f"{r['max_pressure_bar']:5.2f}")
                print(f"{traj:6} {load:>2} g {speed:5} | " + " | ".join(cols))
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
