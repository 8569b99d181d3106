"""PNG figures of a recorded run: tip tracking, error, chamber pressures, loop timing.

Uses matplotlib's object API with the Agg canvas, so it never touches pyplot's global state
or needs a display. Long logs are decimated for drawing only (metrics use every cycle).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from softarmd.model.params import PRESSURE_LIMIT_BAR
from softarmd.recording.layout import RUNNING_STATE
from softarmd.recording.metrics import M_TO_CM, state_code, tracking_metrics
from softarmd.recording.reader import read_log

_RUN = RUNNING_STATE.lower()  # as shown in labels
_MAX_POINTS = 20_000  # per drawn line; enough for a sharp 1600 px wide figure
_DPI = 120
_ACTUAL, _DESIRED, _CMD, _MEAS = "#1f5fa8", "#d1495b", "#d1495b", "#1f5fa8"


def _stride(n: int) -> slice:
    return slice(None, None, max(1, -(-n // _MAX_POINTS)))


def _new(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _style(ax) -> None:
    ax.grid(True, color="#dddddd", linewidth=0.6)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def _running_spans(t: np.ndarray, running: np.ndarray) -> list[tuple[float, float]]:
    if not running.any():
        return []
    edges = np.flatnonzero(np.diff(running.astype(np.int8))) + 1
    bounds = np.concatenate([[0], edges, [running.size]])
    return [(t[a], t[b - 1]) for a, b in itertools.pairwise(bounds) if running[a]]


def _shade(ax, spans: list[tuple[float, float]], label: bool) -> None:
    for i, (a, b) in enumerate(spans):
        ax.axvspan(
            a,
            b,
            color="#2a9d8f",
            alpha=0.07,
            lw=0,
            label=f"{_RUN}" if label and i == 0 else None,
        )


def _timing_hist(ax, us: np.ndarray, label: str, period_us: float | None) -> None:
    """Histogram that stays readable with a long tail: log-spaced bins once the tail spans
    more than a decade above the median."""
    p50, p99 = np.percentile(us, [50, 99])
    lo, hi = max(float(us.min()), 1.0), float(us.max())
    if hi > 20 * max(p50, 1.0) and hi > lo:
        ax.hist(
            np.clip(us, lo, None), bins=np.geomspace(lo, hi * 1.01, 90), color=_ACTUAL, alpha=0.85
        )
        ax.set_xscale("log")
    else:
        ax.hist(us, bins=100 if np.ptp(us) > 0 else 1, color=_ACTUAL, alpha=0.85)
    ax.axvline(p50, color="#555555", ls="--", lw=1, label=f"median {p50:.0f} µs")
    ax.axvline(p99, color=_DESIRED, ls=":", lw=1.2, label=f"p99 {p99:.0f} µs")
    if period_us is not None and (hi > 0.5 * period_us):
        ax.axvline(period_us, color="#2a9d8f", ls="-", lw=1.2, label=f"period {period_us:.0f} µs")
    ax.set_yscale("log")
    ax.set_xlabel(f"{label} [µs]")
    ax.set_ylabel("cycles")
    ax.legend(frameon=False)
    _style(ax)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI, facecolor="white")
    return path


def plot_log(path: Path | str, out_dir: Path | str, *, title: str | None = None) -> list[Path]:
    """Renders the figures of the recording at `path` (file or directory) into `out_dir`."""
    log = read_log(path)
    c = log.cycles
    if not c or len(c["cycle"]) == 0:
        raise ValueError(f"plot_log: no recorded cycles in {path}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = title or Path(path).name
    n = len(c["cycle"])
    st = _stride(n)
    t = (c["t_mono_ns"] - c["t_mono_ns"][0]).astype(np.float64) / 1e9
    ts = t[st]
    code = state_code(c, RUNNING_STATE)
    running = c["state"] == code if code is not None else np.zeros(n, dtype=bool)
    spans = _running_spans(t, running)
    x_cm, xd_cm = c["x"] * M_TO_CM, c["x_d"] * M_TO_CM
    m = tracking_metrics(c)
    files = []

    # Top view of the tip: the arm hangs, so x/y is the plane the trajectories are drawn in.
    fig = _new((6.4, 6.0))
    ax = fig.add_subplot()
    sel = running if running.any() else np.ones(n, dtype=bool)
    xs, xds = x_cm[sel][_stride(int(sel.sum()))], xd_cm[sel][_stride(int(sel.sum()))]
    ax.plot(xds[:, 0], xds[:, 1], "--", color=_DESIRED, lw=1.4, label="desired $x_d$")
    ax.plot(xs[:, 0], xs[:, 1], color=_ACTUAL, lw=1.1, label="measured $x$")
    first = np.flatnonzero(sel & np.isfinite(x_cm).all(axis=1))
    if first.size:
        ax.plot(*x_cm[first[0], :2], "o", color=_ACTUAL, ms=5, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [cm]")
    ax.set_ylabel("y [cm]")
    scope = f"{_RUN} cycles" if running.any() else "all cycles"
    ax.set_title(f"Tip trajectory, top view ({scope})\n{name}", fontsize=11)
    ax.legend(loc="best", frameon=False)
    _style(ax)
    files.append(_save(fig, out / "tip_xy.png"))

    fig = _new((10, 7))
    axes = fig.subplots(3, 1, sharex=True)
    for i, (ax, lab) in enumerate(zip(axes, "xyz", strict=True)):
        _shade(ax, spans, label=i == 0)
        ax.plot(ts, xd_cm[st, i], "--", color=_DESIRED, lw=1.2, label="desired")
        ax.plot(ts, x_cm[st, i], color=_ACTUAL, lw=1.0, label="measured")
        ax.set_ylabel(f"{lab} [cm]")
        _style(ax)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Tip position vs time — {name}", fontsize=12)
    fig.legend(
        *axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=3, frameon=False
    )
    files.append(_save(fig, out / "tip_xyz.png"))

    fig = _new((10, 4))
    ax = fig.add_subplot()
    err = np.linalg.norm(x_cm - xd_cm, axis=1)
    _shade(ax, spans, label=True)
    ax.plot(ts, err[st], color=_ACTUAL, lw=1.0, label="|x − x_d|")
    if np.isfinite(m["mean_error_cm"]):
        ax.axhline(m["mean_error_cm"], color="#555555", ls=":", lw=1.2, label=f"mean while {_RUN}")
        stats = (
            f"{_RUN}: max {m['max_error_cm']:.2f} cm, mean "
            f"{m['mean_error_cm']:.2f} cm, std {m['std_error_cm']:.2f} cm"
        )
    else:
        stats = f"no {_RUN} cycles with a reference"
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tracking error [cm]")
    ax.set_ylim(bottom=0)
    fig.suptitle(f"Tip tracking error — {name}\n{stats}", fontsize=12)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=3, frameon=False)
    _style(ax)
    files.append(_save(fig, out / "tracking_error.png"))

    n_ch = c["pressure_cmd_bar"].shape[1]
    cols = 3 if n_ch % 3 == 0 else min(n_ch, 4)
    rows = -(-n_ch // cols)
    fig = _new((4.0 * cols, 2.6 * rows + 0.6))
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False)).ravel()
    for j, ax in enumerate(axes):
        if j >= n_ch:
            ax.set_visible(False)
            continue
        ax.axhline(
            PRESSURE_LIMIT_BAR,
            color="#888888",
            ls=":",
            lw=1.0,
            label=f"limit {PRESSURE_LIMIT_BAR} bar",
        )
        ax.plot(ts, c["pressure_meas_bar"][st, j], color=_MEAS, lw=0.9, alpha=0.8, label="measured")
        ax.plot(ts, c["pressure_cmd_bar"][st, j], color=_CMD, lw=1.1, label="commanded")
        seg, ch = divmod(j, 3) if n_ch % 3 == 0 else (0, j)
        ax.set_title(
            f"segment {seg + 1}, chamber {ch + 1}" if n_ch % 3 == 0 else f"chamber {j + 1}",
            fontsize=10,
        )
        if j % cols == 0:
            ax.set_ylabel("pressure [bar]")
        if j >= n_ch - cols:
            ax.set_xlabel("time [s]")
        _style(ax)
    fig.suptitle(f"Chamber pressures, commanded vs measured — {name}", fontsize=12)
    fig.legend(
        *axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=3, frameon=False
    )
    files.append(_save(fig, out / "pressures.png"))

    fig = _new((10, 4))
    axes = fig.subplots(1, 2)
    steps = np.diff(c["t_mono_ns"].astype(np.int64))
    period_us = float(np.median(steps[steps > 0])) / 1e3 if (steps > 0).any() else None
    for ax, col, lab in (
        (axes[0], "wake_latency_ns", "wake-up latency"),
        (axes[1], "work_ns", "work time per cycle"),
    ):
        _timing_hist(ax, c[col].astype(np.float64) / 1e3, lab, period_us)
    overruns = m["overruns"] if m["cycles"] else int(c["overrun_count"][-1])
    fig.suptitle(
        f"Loop timing — {n} cycles, {overruns} overruns, "
        f"{int(c['dropped_total'][-1])} dropped by the recorder — {name}",
        fontsize=12,
    )
    files.append(_save(fig, out / "loop_timing.png"))
    return files
