"""Tracking figures of a recorded run (the paper's Table II) and loop-health statistics."""

from __future__ import annotations

import json
import math

import numpy as np

from softarmd.recording.layout import RUNNING_STATE

M_TO_CM = 100.0


def state_code(cycles: dict[str, np.ndarray], name: str) -> int | None:
    """Code of lifecycle state `name` (case-insensitive) in a read_cycles() result, or None."""
    names = [str(n).lower() for n in cycles.get("state_names", ())]
    return names.index(name.lower()) if name.lower() in names else None


def _stats_us(ns: np.ndarray) -> tuple[float, float, float]:
    v = ns.astype(np.float64) / 1e3
    if v.size == 0:
        return math.nan, math.nan, math.nan
    p50, p99 = np.percentile(v, [50, 99])
    return float(p50), float(p99), float(v.max())


def tracking_metrics(
    cycles: dict[str, np.ndarray], *, only_running: bool = True, running_state: str = RUNNING_STATE
) -> dict[str, float | int | list[str]]:
    """Tip-error and pressure figures over the selected cycles.

    A figure with no cycles to compute it from is NaN (`metrics_json` writes it as null,
    `format_metrics` as n/a). Pressures are the highest measured and commanded chamber
    pressure [bar gauge].

    Error is the Euclidean distance |x - x_d| in cm over cycles where both are finite; std is
    the population std (ddof=0). `only_running` keeps cycles whose lifecycle state is
    `running_state`. Drop and overrun counts are deltas of the cumulative counters between the
    first and last selected cycle; `missing_cycles` counts gaps in the cycle index there.
    """
    required = ("t_mono_ns", "cycle", "x", "x_d", "state")
    missing = [k for k in required if k not in cycles]
    n_all = len(cycles["cycle"]) if "cycle" in cycles else 0
    if missing and n_all:
        raise ValueError(f"tracking_metrics: cycles lack columns {missing}; pass read_cycles()")
    sel = np.ones(n_all, dtype=bool)
    if only_running and n_all:
        code = state_code(cycles, running_state)
        sel = cycles["state"] == code if code is not None else np.zeros(n_all, dtype=bool)
    idx = np.flatnonzero(sel)
    out: dict[str, float | int | list[str]] = {
        "cycles": int(idx.size),
        "duration_s": math.nan,
        "error_samples": 0,
        "max_error_cm": math.nan,
        "mean_error_cm": math.nan,
        "std_error_cm": math.nan,
        "rms_error_cm": math.nan,
        "max_measured_bar": math.nan,
        "max_commanded_bar": math.nan,
        "missing_cycles": 0,
        "recorder_dropped": 0,
        "overruns": 0,
        "wake_latency_p50_us": math.nan,
        "wake_latency_p99_us": math.nan,
        "wake_latency_max_us": math.nan,
        "work_p50_us": math.nan,
        "work_p99_us": math.nan,
        "work_max_us": math.nan,
        "controllers": [],
    }
    if idx.size == 0:
        return out
    first, last = int(idx[0]), int(idx[-1])
    t = cycles["t_mono_ns"]
    out["duration_s"] = float(t[last] - t[first]) / 1e9

    err = np.linalg.norm(cycles["x"][idx] - cycles["x_d"][idx], axis=1) * M_TO_CM
    err = err[np.isfinite(err)]
    if err.size:
        out.update(
            error_samples=int(err.size),
            max_error_cm=float(err.max()),
            mean_error_cm=float(err.mean()),
            std_error_cm=float(err.std()),
            rms_error_cm=float(np.sqrt(np.mean(err**2))),
        )
    for key, col in (
        ("max_measured_bar", "pressure_meas_bar"),
        ("max_commanded_bar", "pressure_cmd_bar"),
    ):
        if col in cycles:
            p = cycles[col][idx]
            if np.isfinite(p).any():
                out[key] = float(np.nanmax(p))

    cyc = cycles["cycle"][first : last + 1].astype(np.int64)
    steps = np.diff(cyc)
    out["missing_cycles"] = int(np.sum(steps[steps > 1] - 1))
    for key, col in (("recorder_dropped", "dropped_total"), ("overruns", "overrun_count")):
        if col in cycles:
            c = cycles[col]
            out[key] = int(c[last]) - int(c[first])
    for prefix, col in (("wake_latency", "wake_latency_ns"), ("work", "work_ns")):
        if col in cycles:
            p50, p99, mx = _stats_us(cycles[col][idx])
            out[f"{prefix}_p50_us"], out[f"{prefix}_p99_us"], out[f"{prefix}_max_us"] = p50, p99, mx
    if "controller" in cycles:
        names = [str(n) for n in cycles.get("controller_names", ())]
        codes = np.unique(cycles["controller"][idx]).tolist()
        out["controllers"] = [names[c] if c < len(names) else f"code{c}" for c in codes]
    return out


def format_metrics(m: dict) -> str:
    """One line per figure, for terminals and reports; NaN (nothing to compute from) is n/a."""
    lines = []
    for k, v in m.items():
        if isinstance(v, float):
            v = f"{v:.4g}" if math.isfinite(v) else "n/a"
        lines.append(f"{k:>22}: {v}")
    return "\n".join(lines)


def metrics_json(m: dict) -> str:
    """Strict JSON of a tracking_metrics() result: NaN (nothing to compute from) is null."""
    clean = {k: None if isinstance(v, float) and not math.isfinite(v) else v
             for k, v in m.items()}
    return json.dumps(clean, indent=2, allow_nan=False)
