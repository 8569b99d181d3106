"""Stiffness and damping identification (paper, Sec. V-B.1): Y2 a2 = A p - Y1 a1.

The nine experiments drive every segment's chambers with p_i(t) = A sin^2(2 pi t / T + i 2 pi / 3)
(A = 0.4, 0.6, 0.8 bar; T = 8, 16, 24 s). The regressor with q'_r = q', q''_r = q'' splits into
the columns of the known mass/length coefficients a1 (weighed and measured) and those of
a2 = (k_s,1..n, k_d,1..n), so a2 is a linear least-squares problem.

Choices that the paper leaves open:
- q' and q'' come from the recorded q by Savitzky-Golay differentiation (cubic, 0.5 s window:
  flat far beyond the 0.25 Hz of the fastest experiment, zero phase). phi is unwrapped first.
  The same filter smooths the pressures, so every signal has the same (zero) delay.
- Pressures are the *measured* chamber pressures, not the setpoints: the valves lag the
  setpoints by tens of ms, which would bias k_d (it is identified from a phase lag). They are
  the node's feedback as the daemon records it, so `softarm identify` shifts them back by half
  a feedback period (`FEEDBACK_HOLD_S`).
- The simulated experiments run through the daemon's own loop (`sim_loop.py`) with a pressure
  program in place of the control law: q is the daemon's estimate at its cycle instants.
- Rows: the theta equations of every sample; the phi equations only where theta_i >= 0.1 rad
  (phi is undefined at theta = 0 and its equation scales with theta), divided by theta_i so
  they weigh like the theta equations. Then each of the 2n equation kinds is weighted by the
  inverse RMS of its own residual (one reweighting pass), so the small damping torques in the
  phi equations are not drowned by the theta equations' larger model error.
- The first second of every run and the filter edges are dropped; rows are thinned to 50 Hz.

Why this works with these inputs: the three phase-shifted sin^2 pressures add up to a bending
moment of constant size whose direction turns at 4 pi / T, so theta stays away from 0 and phi
turns steadily; k_s balances the bend (theta rows) and k_d the lag of phi behind the pressure
direction (phi rows). The plant's rotational inertia, which the model lacks, does not enter
that steady rotation.

    softarm identify [LOG] [--out runs/identify]
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.signal import savgol_filter

from drivers import protocol
from sim_bus.plant import MocapConfig, true_params
from softarmd.model import ArmModel, ArmParams, CoefficientLayout
from softarmd.recording import CycleLayout, Recorder, read_log
from softarmd.recording.layout import RUNNING_STATE

AMPLITUDES_BAR = (0.4, 0.6, 0.8)
PERIODS_S = (8.0, 16.0, 24.0)
PERIODS_PER_RUN = 2
CONTROL_DT_S = 0.002
SG_WINDOW_S = 0.5
SG_ORDER = 3
SETTLE_S = 1.0  # dropped at the start of every run
ROW_RATE_HZ = 50.0
THETA_MIN_RAD = 0.1  # phi equations below this bending are not used
GAP_FACTOR = 5.0  # a time step this many times the median starts a new run
# The daemon records the node's measured pressures as they arrive, at the node's feedback
# rate (the DBC's cycle time), held between frames: on average half a feedback period older
# than the cycle that records them. Without this shift k_d1 comes out ~11 % low.
FEEDBACK_HOLD_S = protocol.layout().feedback_period_s / 2


def sin2_pressures(t: float, amplitude_bar: float, period_s: float, chambers: int = 3
                   ) -> np.ndarray:
    """p_i = A sin^2(2 pi t / T + i 2 pi / c) for one segment's c chambers."""
    i = np.arange(chambers)
    return amplitude_bar * np.sin(2 * np.pi * t / period_s + i * 2 * np.pi / chambers) ** 2


@dataclass
class Run:
    """One experiment as recorded: time [s], q = (phi, theta, ...) and chamber pressures."""

    t: np.ndarray
    q: np.ndarray
    p_meas: np.ndarray
    label: str = ""
    p_cmd: np.ndarray | None = None
    q_true: np.ndarray | None = None


@dataclass
class Identification:
    """Identified k_s, k_d per segment with the data that produced them."""

    ks: np.ndarray
    kd: np.ndarray
    names: list[str]
    a2: np.ndarray
    rows: dict[str, int] = field(default_factory=dict)  # equation kind -> rows used
    residual_rms: dict[str, float] = field(default_factory=dict)  # [N m] per kind
    runs: int = 0

    def as_dict(self) -> dict:
        return {"ks": self.ks.tolist(), "kd": self.kd.tolist(), "rows": self.rows,
                "residual_rms": self.residual_rms, "runs": self.runs}


# -- identification -------------------------------------------------------------------------------
def split_runs(t: np.ndarray) -> list[slice]:
    """Continuous stretches of t: a step > GAP_FACTOR times the median (or backwards) splits."""
    if t.size < 2:
        return [slice(0, t.size)]
    dt = np.diff(t)
    step = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
    cuts = np.flatnonzero((dt <= 0) | (dt > GAP_FACTOR * step)) + 1
    edges = [0, *cuts.tolist(), t.size]
    return [slice(a, b) for a, b in itertools.pairwise(edges) if b > a]


def _prepare(t: np.ndarray, q: np.ndarray, p: np.ndarray, n: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Smoothed q, q', q'', p of one continuous run, edges and settling dropped, thinned."""
    dt = float(np.median(np.diff(t)))
    win = round(SG_WINDOW_S / dt) | 1  # odd
    if t.size < win + 2 or t[-1] - t[0] < SETTLE_S + SG_WINDOW_S:
        return None
    q = q.copy()
    for i in range(n):
        q[:, 2 * i] = np.unwrap(q[:, 2 * i])
    qs = savgol_filter(q, win, SG_ORDER, axis=0)
    dq = savgol_filter(q, win, SG_ORDER, deriv=1, delta=dt, axis=0)
    ddq = savgol_filter(q, win, SG_ORDER, deriv=2, delta=dt, axis=0)
    ps = savgol_filter(p, win, SG_ORDER, axis=0)
    keep = (t >= t[0] + max(SETTLE_S, SG_WINDOW_S)) & (t <= t[-1] - SG_WINDOW_S / 2)
    stride = max(1, round(1.0 / (ROW_RATE_HZ * dt)))
    idx = np.flatnonzero(keep)[::stride]
    return qs[idx], dq[idx], ddq[idx], ps[idx]


def _batch(fn: ca.Function, *cols: np.ndarray) -> list[np.ndarray]:
    """Evaluate fn on N samples at once (rows of each array are samples)."""
    N = cols[0].shape[0]
    out = fn.map(N)(*[c.T for c in cols])
    return [np.asarray(o) for o in (out if isinstance(out, tuple | list) else [out])]


def identify_from_arrays(t: np.ndarray, q: np.ndarray, p_meas: np.ndarray,
                         params: ArmParams, *, pressure_delay_s: float = 0.0,
                         model: ArmModel | None = None) -> Identification:
    """k_s and k_d from recorded q = (phi_1, theta_1, ...) [rad] and measured chamber pressures
    [bar] at times t [s]. Several runs may be concatenated: a time gap separates them.
    `params` supplies the known part (masses, lengths, actuator gains).

    `pressure_delay_s`: how much older than its time stamp each pressure sample is (sensor and
    bus latency); the pressures are shifted back by it. k_d comes from a phase lag, so timing
    matters: on the paper's arm 1 ms of misalignment moves k_d1 by about 4 %."""
    t = np.asarray(t, float).ravel()
    q = np.asarray(q, float)
    p = np.asarray(p_meas, float)
    n, nq, nc = params.n, 2 * params.n, params.n_chambers
    if q.shape != (t.size, nq) or p.shape != (t.size, nc):
        raise ValueError(f"identify: need q ({t.size}, {nq}) and p_meas ({t.size}, {nc}) for "
                         f"{t.size} times, got {q.shape} and {p.shape}")
    ok = np.isfinite(t) & np.isfinite(q).all(axis=1) & np.isfinite(p).all(axis=1)
    t, q, p = t[ok], q[ok], p[ok]
    # A known payload belongs to the known part: its columns join Y1.
    model = model or ArmModel(params, payload_columns=params.payload_mass > 0)
    names = model.layout.names
    i2 = [names.index(f"ks{i + 1}") for i in range(n)] + [names.index(f"kd{i + 1}")
                                                           for i in range(n)]
    i1 = [k for k in range(len(names)) if k not in i2]
    a1 = model.coefficients()[i1]

    Ys, rhss, kinds = [], [], []
    runs = 0
    if not math.isfinite(pressure_delay_s) or abs(pressure_delay_s) > 1.0:
        raise ValueError(f"pressure_delay_s: must be a finite number of seconds within +-1 s, "
                         f"got {pressure_delay_s!r}")
    for sl in split_runs(t):
        p_run = p[sl]
        if pressure_delay_s:  # the sample stamped t + delay is the pressure at time t
            tr = t[sl]
            p_run = np.column_stack([np.interp(tr + pressure_delay_s, tr, p_run[:, j])
                                     for j in range(nc)])
        prep = _prepare(t[sl], q[sl], p_run, n)
        if prep is None:
            continue
        runs += 1
        qs, dq, ddq, ps = prep
        N = qs.shape[0]
        Y = _batch(model.regressor_function, qs, dq, dq, ddq)[0].reshape(nq, N, -1)
        A = _batch(model.library["dyn"], qs, dq)[5].reshape(nq, N, nc)
        tau = np.einsum("enc,nc->en", A, ps)  # (equation, sample)
        rhs = tau - Y[:, :, i1] @ a1
        Y2 = Y[:, :, i2]
        for e in range(nq):
            sel = slice(None)
            scale = np.ones(N)
            if e % 2 == 0:  # phi_i equation: away from theta ~ 0, per unit theta
                theta = qs[:, e + 1]
                sel = theta >= THETA_MIN_RAD
                scale = 1.0 / np.maximum(theta, THETA_MIN_RAD)
            Ys.append(Y2[e][sel] * scale[sel, None])
            rhss.append(rhs[e][sel] * scale[sel])
            kinds.append(np.full(int(np.count_nonzero(sel) if e % 2 == 0 else N), e))
    if not Ys:
        raise ValueError("identify: no usable data (need runs longer than "
                         f"{SETTLE_S + SG_WINDOW_S} s with finite q and pressures)")
    Yall, rall, kall = np.vstack(Ys), np.concatenate(rhss), np.concatenate(kinds)
    kind_names = [f"{'phi' if e % 2 == 0 else 'theta'}{e // 2 + 1}" for e in range(nq)]
    rows = {kind_names[e]: int(np.count_nonzero(kall == e)) for e in range(nq)}
    if Yall.shape[0] < Yall.shape[1] or rows.get("theta1", 0) == 0:
        raise ValueError(f"identify: too few usable rows ({rows})")
    # Ordinary least squares, then reweight each equation kind by its residual RMS.
    w = np.ones_like(rall)
    for _ in range(2):
        a2, *_ = np.linalg.lstsq(Yall * w[:, None], rall * w, rcond=None)
        res = rall - Yall @ a2
        for e in range(nq):
            m = kall == e
            if m.any():
                w[m] = 1.0 / max(float(np.sqrt(np.mean(res[m] ** 2))), 1e-12)
    res = rall - Yall @ a2
    rms = {kind_names[e]: float(np.sqrt(np.mean(res[kall == e] ** 2)))
           for e in range(nq) if np.any(kall == e)}
    return Identification(a2[:n].copy(), a2[n:].copy(), [names[k] for k in i2], a2, rows, rms,
                          runs)


def runs_from_mcap(path: Path | str) -> list[Run]:
    """The recorded cycles of a softarm MCAP log (file or directory), split into runs at time
    gaps; only cycles in the running state with finite q and measured pressures are kept."""
    log = read_log(path)
    c = log.cycles
    if not c or "q" not in c:
        raise ValueError(f"{path}: no control cycles recorded")
    t = c["t_mono_ns"].astype(np.int64) * 1e-9
    keep = np.isfinite(c["q"]).all(axis=1) & np.isfinite(c["pressure_meas_bar"]).all(axis=1)
    names = [str(s).lower() for s in c.get("state_names", [])]
    if RUNNING_STATE.lower() in names:
        keep &= c["state"] == names.index(RUNNING_STATE.lower())
    t, q, p = t[keep], c["q"][keep], c["pressure_meas_bar"][keep]
    return [Run(t[sl], q[sl], p[sl], f"run {k + 1}") for k, sl in enumerate(split_runs(t))]


def identify_from_mcap(path: Path | str, params: ArmParams | None = None, *,
                       pressure_delay_s: float = 0.0) -> Identification:
    """Identify k_s, k_d from a recorded log (fields q, pressure_meas_bar per cycle)."""
    runs = runs_from_mcap(path)
    if not runs:
        raise ValueError(f"{path}: no running cycles with q and measured pressures")
    params = params or ArmParams.paper()
    return identify_from_arrays(*concatenate(runs), params, pressure_delay_s=pressure_delay_s)


def concatenate(runs: list[Run], gap_s: float = 1.0) -> tuple[np.ndarray, ...]:
    """(t, q, p_meas) of several runs on one time axis with a gap between them."""
    ts, offset = [], 0.0
    for r in runs:
        ts.append(r.t - r.t[0] + offset)
        offset = ts[-1][-1] + gap_s
    return (np.concatenate(ts), np.vstack([r.q for r in runs]),
            np.vstack([r.p_meas for r in runs]))


# -- the simulated experiments ---------------------------------------------------------------------
def simulate_experiments(amplitudes_bar: tuple[float, ...] = AMPLITUDES_BAR,
                         periods_s: tuple[float, ...] = PERIODS_S, *,
                         params: ArmParams | None = None, periods_per_run: float = PERIODS_PER_RUN,
                         mocap: MocapConfig | None = None, record_dir: Path | None = None,
                         progress=None) -> list[Run]:
    """Run the sinusoidal experiments through the daemon's loop (`sim_loop.py`) on the
    simulated arm (true parameters, valves, mocap): the loop runs a pressure program instead
    of a control law, so q is the daemon's estimate and the pressures are the node's measured
    feedback, as in a recorded lab run. With `record_dir` the cycles also go to an MCAP log
    there, one recording with a 1 s time gap and an event before each experiment."""
    params = params or true_params()
    n, nc = params.n, params.n_chambers
    rec = None
    queue_len = 8192
    if record_dir is not None:
        layout = CycleLayout(n_bodies=n + 1, n_q=2 * n, n_chambers=nc,
                             n_coeffs=CoefficientLayout.build(n).size)
        rec = Recorder(record_dir, layout, queue_len=queue_len, prefix="identify")
        rec.start()
        running = layout.state_names.index(RUNNING_STATE)
    runs: list[Run] = []
    t0_ns, cycle = 0, 0
    try:
        for T in periods_s:
            for A in amplitudes_bar:
                label = f"A={A:g} bar, T={T:g} s"
                if rec is not None:
                    rec.event("experiment", label, {"amplitude_bar": A, "period_s": T})
                run = _one_experiment(params, A, T, periods_per_run * T,
                                      mocap or MocapConfig(), label)
                runs.append(run)
                if rec is not None:
                    for k in range(run.t.size):
                        while rec.queued >= queue_len - 1:  # offline: wait for the writer
                            time.sleep(0.002)
                        slot = rec.slot()
                        if slot is None:
                            continue
                        slot["t_mono_ns"] = t0_ns + round(run.t[k] * 1e9)
                        slot["cycle"] = cycle
                        slot["q"] = run.q[k]
                        slot["pressure_cmd_bar"] = run.p_cmd[k]
                        slot["pressure_meas_bar"] = run.p_meas[k]
                        slot["state"] = running
                        rec.commit()
                        cycle += 1
                    t0_ns += round((run.t[-1] + 1.0) * 1e9)
                if progress:
                    progress(label)
    finally:
        if rec is not None:
            rec.close()
    return runs


@dataclass
class _ProgramStep:
    p_bar: np.ndarray
    finite: bool = True
    saturated: bool = False


class PressureProgram:
    """Stands where the loop's compiled controller stands and ignores the state: the chamber
    pressures of one experiment, as a function of the time since the run command (the loop's
    own clock and run start, bound with `bind`)."""

    def __init__(self, params: ArmParams, amplitude_bar: float, period_s: float) -> None:
        self.n, self.nq, self.n_chambers = params.n, 2 * params.n, params.n_chambers
        self.r = CoefficientLayout.build(params.n).size
        self.a_hat, self.b_hat, self.s = np.zeros(self.r), np.zeros(self.nq), np.zeros(self.nq)
        self.gains = self.id_gains = None
        self.chambers = [s.chambers for s in params.segments]
        self.A, self.T = amplitude_bar, period_s
        self._out = _ProgramStep(np.zeros(self.n_chambers))
        self._loop = None

    def bind(self, loop) -> None:
        self._loop = loop

    def select(self, law: str) -> None:
        pass

    def reset_adaptation(self) -> None:
        pass

    def step(self, *state) -> _ProgramStep:
        lp = self._loop
        t = (lp.clock() - lp.t0_ns) * 1e-9
        col = 0
        for c in self.chambers:
            self._out.p_bar[col:col + c] = sin2_pressures(t, self.A, self.T, c)
            col += c
        return self._out


def _one_experiment(params: ArmParams, A: float, T: float, duration_s: float,
                    mocap_cfg: MocapConfig, label: str) -> Run:
    from sim_bus.experiments.sim_loop import SimLoop, run_log
    from sim_bus.plant import make_plant
    from softarmd.daemon.config import DaemonConfig
    from softarmd.trajectory import Trajectory

    cfg = DaemonConfig.default()
    cfg = replace(cfg, loop=replace(cfg.loop, rate_hz=1.0 / CONTROL_DT_S))
    program = PressureProgram(params, A, T)
    sim = SimLoop(cfg, make_plant("pcc", params), controller=program, mocap=mocap_cfg,
                  capacity_s=duration_s + 3.0)
    program.bind(sim.loop)
    sim.start()
    reply = sim.arm()
    if not reply.ok:
        raise RuntimeError(f"{label}: simulated daemon refused arm: {reply.reason}")
    # The reference is irrelevant to the program: the straight pose for the whole run.
    k = round(duration_s / CONTROL_DT_S) + 1
    straight = np.tile(sim.loop.R_wb @ np.array([0.0, 0.0, sum(g.length for g in params.segments)])
                       + sim.loop.p_wb, (k, 1))
    hold = Trajectory("identify", CONTROL_DT_S, straight, np.zeros((k, 3)), np.zeros((k, 3)),
                      0.0)
    t_run = sim.now_ns
    reply = sim.run(hold, label)
    if not reply.ok:
        raise RuntimeError(f"{label}: simulated daemon refused run: {reply.reason}")
    end = sim.until_finished(duration_s + 1.0)
    sim.finish()
    log = run_log(sim, t_run, 0.0, end)
    if log.end_state != "ARMED":
        raise RuntimeError(f"{label}: the loop ended {log.end_state} {log.faults}")
    return Run(log.t, log.q, log.p_meas, label, log.p_cmd)


# -- report ---------------------------------------------------------------------------------------
def format_table(ident: Identification, truth: ArmParams | None,
                 reference_label: str = "true") -> str:
    ref = None
    if truth is not None:
        ref = [s.stiffness for s in truth.segments] + [s.damping for s in truth.segments]
    head = f"{'coefficient':12s} {'identified':>12s}"
    if ref is not None:
        diff = "error %" if reference_label == "true" else "diff %"
        head += f" {reference_label:>12s} {diff:>8s}"
    lines = [head, "-" * len(head)]
    units = {"ks": "N m/rad", "kd": "N m s/rad"}
    for k, name in enumerate(ident.names):
        line = f"{name:12s} {ident.a2[k]:12.5f}"
        if ref is not None:
            line += f" {ref[k]:12.5f} {100 * (ident.a2[k] - ref[k]) / ref[k]:+8.2f}"
        lines.append(f"{line}   [{units[name[:2]]}]")
    lines.append(f"rows per equation: {ident.rows}; runs: {ident.runs}")
    lines.append("residual RMS [N m]: " + ", ".join(f"{k} {v:.2e}"
                                                   for k, v in ident.residual_rms.items()))
    return "\n".join(lines)


def validation_figure(runs: list[Run], ident: Identification, params: ArmParams, path: Path,
                      which: str = "A=0.4 bar, T=16 s") -> Path | None:
    """The paper's Fig. 3a: phi_i, theta_i of the arm and of the identified model, replaying
    the measured pressures of one experiment."""
    run = next((r for r in runs if r.label == which), None)
    if run is None:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from sim_bus.experiments.model_compare import point_mass_model

    segs = [replace(s, stiffness=float(ident.ks[i]), damping=float(ident.kd[i]))
            for i, s in enumerate(params.segments)]
    sim = point_mass_model(replace(params, segments=segs), "centroid")
    q_sim = np.zeros_like(run.q)
    for k in range(run.t.size):
        q_sim[k] = sim.pcc()[0]
        sim.step(run.p_meas[k], CONTROL_DT_S)
    fig = Figure(figsize=(10, 6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, params.n, sharex=True, squeeze=False)
    for i in range(params.n):
        for row, (j, label) in enumerate(((2 * i, "phi"), (2 * i + 1, "theta"))):
            ax = axes[row][i]
            ok = np.isfinite(run.q[:, j])
            t, meas, model = run.t[ok], run.q[ok, j], q_sim[ok, j]
            if label == "phi":  # phi turns steadily: unwrap both, on the same branch
                start = t >= SETTLE_S
                t, meas, model = t[start], np.unwrap(meas[start]), np.unwrap(model[start])
                model += 2 * np.pi * np.round((meas[0] - model[0]) / (2 * np.pi))
            ax.plot(t, meas, "k:", lw=2, label="simulated arm (estimator)")
            ax.plot(t, model, color="tab:blue", lw=1.2, label="identified model")
            ax.set_ylabel(f"{label}_{i + 1} [rad]")
            ax.grid(True, color="#dddddd", linewidth=0.6)
        axes[1][i].set_xlabel("time [s]")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"Model validation with sin^2 pressures, {which}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def main(log: Path | str | None = None, out_dir: Path | str = Path("runs/identify")) -> int:
    out = Path(out_dir)
    if log is None:
        truth = true_params()
        log_dir = out / "log"
        for old in log_dir.glob("*.mcap") if log_dir.exists() else []:
            old.unlink()  # a fresh recording each time
        t0 = time.monotonic()
        runs = simulate_experiments(params=truth, record_dir=log_dir,
                                    progress=lambda s: print(f"  simulated {s} "
                                                             f"({time.monotonic() - t0:.0f} s)",
                                                             flush=True))
        # Identify from what was recorded, as from a real run; a1 and the actuator gains are
        # the plant's (measured, in the paper: weighed, measured, calibrated).
        ident = identify_from_mcap(log_dir, truth, pressure_delay_s=FEEDBACK_HOLD_S)
        print(f"\nidentified from {log_dir} (9 sinusoidal experiments, measured pressures):")
        print(format_table(ident, truth))
        worst = max(abs(ident.a2[k] - ref) / ref for k, ref in enumerate(
            [s.stiffness for s in truth.segments] + [s.damping for s in truth.segments]))
        print(f"largest error {100 * worst:.2f} % (target <= 5 %)")
        fig = validation_figure(runs, ident, truth, out / "identify_validation.png")
        params = truth
    else:
        params = ArmParams.paper()
        ident = identify_from_mcap(log, params, pressure_delay_s=FEEDBACK_HOLD_S)
        print(f"identified from {log} (masses, lengths, actuator gains: the paper's arm):")
        print(format_table(ident, params, "paper"))
        runs = runs_from_mcap(log)
        fig = None
    out.mkdir(parents=True, exist_ok=True)
    (out / "identify.json").write_text(json.dumps(
        {"source": str(log) if log is not None else "simulation", **ident.as_dict(),
         "reference": {"ks": [s.stiffness for s in params.segments],
                       "kd": [s.damping for s in params.segments]}}, indent=1))
    if fig is not None:
        print(f"figure: {fig}")
    print(f"numbers: {out / 'identify.json'}")
    return 0 if all(math.isfinite(v) for v in ident.a2) else 1


if __name__ == "__main__":
    import sys

    sys.exit(main(*(sys.argv[1:2] or [None])))
