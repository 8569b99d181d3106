"""The paper's step-response check (Fig. 4): centroid model vs tip-mass model vs the "real" arm.

The step p = (0.4, 0.3, 0, 1.1, 0.8, 0) bar goes through the valves into the simulated arm
(true parameters, rotational inertia: our stand-in for the measured arm). The chamber pressures
the valves deliver are then replayed, as a recorded run would be, into two forward simulations
with the *nominal* parameters: the paper's model (mass at each segment's arc centroid) and
Falkenhahn's (mass at each segment's tip). Both are the pure models: point masses, no
rotational inertia, integrated in the plant's singularity-free (u, v) coordinates.

A third, diagnostic simulation runs the centroid model with the *true* parameters: its error is
what the structure alone (neglected rotational inertia) costs, so the rest of the centroid
model's error is parameter mismatch.

    softarm model-compare [--out runs/model-compare]
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim_bus.experiments.sim_loop import BASE_POSITION, BASE_ROTATION
from sim_bus.plant import ArmPlant, ValveBank, true_params
from softarmd.model import ArmParams

STEP_BAR = (0.4, 0.3, 0.0, 1.1, 0.8, 0.0)
DURATION_S = 8.0
SAMPLE_DT_S = 0.002  # valve and logging period (the control rate)
STEADY_WINDOW_S = 0.5  # steady state = mean over the last half second
# Point-mass models keep a fast relative mode (~ -5100 1/s, see sim_bus/plant/arm.py) that RK4
# only integrates stably below ~0.5 ms.
MODEL_DT_S = 2e-4
M_TO_CM = 100.0

LABELS = {
    "arm": "simulated arm (true parameters)",
    "centroid": "centroid model (paper)",
    "tip": "tip-mass model (Falkenhahn)",
    "centroid_true": "centroid model, true parameters",
}


@dataclass
class StepResponse:
    t: np.ndarray  # (N,) [s]
    tip: dict[str, np.ndarray]  # name -> (N, 3) tip position, world frame [m]
    p_meas: np.ndarray  # (N, chambers) pressures the valves delivered [bar]
    step_bar: tuple[float, ...] = STEP_BAR
    summary: dict[str, dict[str, float]] = field(default_factory=dict)

    def error_cm(self, name: str) -> np.ndarray:
        """Euclidean distance of a model's tip from the arm's, over time [cm]."""
        return np.linalg.norm(self.tip[name] - self.tip["arm"], axis=1) * M_TO_CM


def point_mass_model(params: ArmParams, mass_at: str) -> ArmPlant:
    return ArmPlant(params, mass_at=mass_at, dt=MODEL_DT_S, inertia=[(0.0, 0.0)] * params.n)


def simulate(step_bar: tuple[float, ...] = STEP_BAR, *, duration_s: float = DURATION_S,
             nominal: ArmParams | None = None, payload_kg: float = 0.0,
             diagnostic: bool = True) -> StepResponse:
    """Step response of the arm and of the models, all starting straight at rest."""
    nominal = nominal or ArmParams.paper()
    p_step = np.asarray(step_bar, dtype=float)
    if p_step.shape != (nominal.n_chambers,) or not np.isfinite(p_step).all():
        raise ValueError(f"step_bar: need {nominal.n_chambers} finite pressures, got {step_bar!r}")
    if not (np.isfinite(duration_s) and 2 * STEADY_WINDOW_S <= duration_s <= 600):
        raise ValueError(f"duration_s: must be in [{2 * STEADY_WINDOW_S}, 600], got {duration_s}")
    arm = ArmPlant(true_params(payload_kg, nominal))
    sims = {"arm": arm, "centroid": point_mass_model(nominal, "centroid"),
            "tip": point_mass_model(nominal, "tip")}
    if diagnostic:
        sims["centroid_true"] = point_mass_model(true_params(payload_kg, nominal), "centroid")
    for sim in sims.values():
        sim.set_payload(payload_kg)
    valves = ValveBank(nominal.n_chambers, dt=SAMPLE_DT_S)
    steps = round(duration_s / SAMPLE_DT_S)
    t = np.arange(1, steps + 1) * SAMPLE_DT_S
    tips = {name: np.zeros((steps, 3)) for name in sims}
    p_meas = np.zeros((steps, nominal.n_chambers))
    for k in range(steps):
        p_meas[k] = valves.step(p_step)
        for name, sim in sims.items():
            sim.step(p_meas[k], SAMPLE_DT_S)
            tips[name][k] = BASE_ROTATION @ sim.tip_base() + BASE_POSITION
    res = StepResponse(t, tips, p_meas, tuple(float(x) for x in p_step))
    res.summary = summarize(res)
    return res


def summarize(res: StepResponse) -> dict[str, dict[str, float]]:
    window = res.t > res.t[-1] - STEADY_WINDOW_S
    out = {}
    for name, tip in res.tip.items():
        ss = tip[window].mean(axis=0) * M_TO_CM
        row = {"x_cm": float(ss[0]), "y_cm": float(ss[1]), "z_cm": float(ss[2])}
        if name != "arm":
            err = res.error_cm(name)
            row["steady_error_cm"] = float(np.linalg.norm(
                (tip[window] - res.tip["arm"][window]).mean(axis=0)) * M_TO_CM)
            row["max_error_cm"] = float(err.max())
            row["mean_error_cm"] = float(err.mean())
        out[name] = row
    return out


def format_table(res: StepResponse) -> str:
    head = (f"{'':34s} {'x [cm]':>8} {'y [cm]':>8} {'z [cm]':>8} {'steady err':>11} "
            f"{'max err':>8} {'mean err':>9}")
    lines = [f"step p = {res.step_bar} bar, steady state = mean of the last "
             f"{STEADY_WINDOW_S} s of {res.t[-1]:.1f} s", head, "-" * len(head)]
    for name, row in res.summary.items():
        errs = ("" if name == "arm" else f"{row['steady_error_cm']:8.2f} cm "
                f"{row['max_error_cm']:5.2f} cm {row['mean_error_cm']:6.2f} cm")
        lines.append(f"{LABELS[name]:34s} {row['x_cm']:8.2f} {row['y_cm']:8.2f} "
                     f"{row['z_cm']:8.2f} {errs}")
    return "\n".join(lines)


def plot(res: StepResponse, path: Path) -> Path:
    """Tip x, y, z over time for arm and models, and each model's position error."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True).ravel()
    style = {"arm": dict(color="k", ls=":", lw=2.0), "centroid": dict(color="tab:blue", lw=1.4),
             "tip": dict(color="tab:red", lw=1.4),
             "centroid_true": dict(color="tab:blue", ls="--", lw=1.0, alpha=0.6)}
    for ax, axis, label in zip(axes[:3], range(3), "xyz", strict=False):
        for name, tip in res.tip.items():
            ax.plot(res.t, tip[:, axis] * M_TO_CM, label=LABELS[name], **style[name])
        ax.set_ylabel(f"tip {label} [cm]")
    ax = axes[3]
    for name in res.tip:
        if name != "arm":
            ax.plot(res.t, res.error_cm(name), label=LABELS[name], **style[name])
    ax.set_ylabel("position error [cm]")
    for ax in axes:
        ax.grid(True, color="#dddddd", linewidth=0.6)
    for ax in axes[2:]:
        ax.set_xlabel("time [s]")
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(f"Step response, p = {res.step_bar} bar (world frame, z up)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def main(out_dir: Path | str = Path("runs/model-compare")) -> int:
    out = Path(out_dir)
    res = simulate()
    print(format_table(res))
    fig = plot(res, out / "model_compare.png")
    (out / "model_compare.json").write_text(json.dumps(
        {"step_bar": res.step_bar, "duration_s": float(res.t[-1]), "summary": res.summary},
        indent=1))
    print(f"figure: {fig}\nnumbers: {out / 'model_compare.json'}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(*sys.argv[1:2]))
