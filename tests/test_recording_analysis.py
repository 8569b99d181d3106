"""Metrics and plots computed from a recorded log."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from softarmd.recording import CycleLayout, Recorder, read_cycles, read_log, record_dtype
from softarmd.recording.metrics import format_metrics, tracking_metrics
from softarmd.recording.plot import plot_log

LAYOUT = CycleLayout(n_bodies=3, n_q=4, n_chambers=6, n_coeffs=8)
RUNNING = LAYOUT.state_names.index("RUNNING")
ARMED = LAYOUT.state_names.index("ARMED")


def circle_run(n: int = 3000, seed: int = 0) -> np.ndarray:
    """ARMED, then RUNNING a 12 cm circle with a wobbling error, then ARMED again; cycle 1500
    never reaches the log (a loop overrun skipped it) and one tip sample is lost."""
    rng = np.random.default_rng(seed)
    recs = np.zeros(n, record_dtype(LAYOUT))
    i = np.arange(n)
    t = i * 0.002
    recs["cycle"] = i + (i >= 1500)
    recs["t_mono_ns"] = 10**10 + recs["cycle"].astype(np.int64) * 2_000_000
    run = (i >= 400) & (i < n - 300)
    recs["state"] = np.where(run, RUNNING, ARMED)
    recs["controller"] = np.where(run, 1, 0)
    w = 2 * math.pi / 4.0
    recs["x_d"] = np.c_[0.06 * np.cos(w * t), 0.06 * np.sin(w * t), np.full(n, -0.25)]
    recs["x"] = recs["x_d"] + rng.normal(0, 0.003, (n, 3))
    recs["x"][1000] = np.nan
    recs["x"][~run] += 0.05  # large error outside RUNNING: must not count
    recs["body_quat_xyzw"][..., 3] = 1.0
    recs["pressure_cmd_bar"] = rng.uniform(0.2, 1.0, (n, 6))
    recs["pressure_meas_bar"] = recs["pressure_cmd_bar"] - 0.02
    recs["pressure_meas_bar"][2000, 4] = 1.19
    recs["pressure_meas_bar"][100, 0] = 1.2  # ARMED only
    recs["wake_latency_ns"] = rng.integers(10_000, 200_000, n)
    recs["work_ns"] = rng.integers(100_000, 900_000, n)
    recs["overrun_count"] = i // 1000
    return recs


def record(tmp_path: Path, recs: np.ndarray) -> Path:
    with Recorder(tmp_path, LAYOUT) as rec:
        rec.event("state", "ARMED -> RUNNING")
        for r in recs:
            s = rec.slot()
            for name in r.dtype.names:
                if name != "dropped_total":
                    s[name] = r[name]
            rec.commit()
    assert rec.dropped == 0
    return tmp_path


def test_metrics_match_a_numpy_computation(tmp_path: Path) -> None:
    recs = circle_run()
    m = tracking_metrics(read_cycles(record(tmp_path, recs)))
    run = recs["state"] == RUNNING
    err = np.linalg.norm(recs["x"][run] - recs["x_d"][run], axis=1) * 100
    err = err[np.isfinite(err)]
    assert m["cycles"] == run.sum() and m["error_samples"] == run.sum() - 1
    assert m["max_error_cm"] == pytest.approx(err.max(), rel=1e-12)
    assert m["mean_error_cm"] == pytest.approx(err.mean(), rel=1e-12)
    assert m["std_error_cm"] == pytest.approx(err.std(), rel=1e-12)
    assert m["rms_error_cm"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-12)
    assert m["max_measured_bar"] == pytest.approx(1.19)
    assert m["max_commanded_bar"] == pytest.approx(recs["pressure_cmd_bar"][run].max())
    t = recs["t_mono_ns"][run]
    assert m["duration_s"] == pytest.approx((t[-1] - t[0]) / 1e9)
    assert m["missing_cycles"] == 1 and m["recorder_dropped"] == 0
    first, last = np.flatnonzero(run)[[0, -1]]
    assert m["overruns"] == recs["overrun_count"][last] - recs["overrun_count"][first]
    p50, p99 = np.percentile(recs["wake_latency_ns"][run] / 1e3, [50, 99])
    assert (m["wake_latency_p50_us"], m["wake_latency_p99_us"]) == pytest.approx((p50, p99))
    assert m["work_max_us"] == pytest.approx(recs["work_ns"][run].max() / 1e3)
    assert m["controllers"] == ["AC"]
    assert "max_error_cm" in format_metrics(m)

    everything = tracking_metrics(read_cycles(tmp_path), only_running=False)
    assert everything["cycles"] == len(recs) and everything["max_measured_bar"] == 1.2
    assert everything["max_error_cm"] > m["max_error_cm"]


def test_metrics_without_running_cycles_are_empty_not_an_error(tmp_path: Path) -> None:
    recs = circle_run()
    recs["state"] = ARMED
    m = tracking_metrics(read_cycles(record(tmp_path, recs)))
    assert m["cycles"] == 0 and math.isnan(m["max_error_cm"])
    assert tracking_metrics({})["cycles"] == 0
    with pytest.raises(ValueError, match="lack columns"):
        tracking_metrics({"cycle": np.arange(3)})


def test_plot_log_renders_non_empty_pngs(tmp_path: Path) -> None:
    log_dir = record(tmp_path / "log", circle_run())
    files = plot_log(log_dir, tmp_path / "plots")
    names = [p.name for p in files]
    assert names == [
        "tip_xy.png",
        "tip_xyz.png",
        "tracking_error.png",
        "pressures.png",
        "loop_timing.png",
    ]
    for p in files:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = imread(p)
        assert img.shape[0] >= 400 and img.shape[1] >= 600, p.name
        assert img[..., :3].std() > 0.05, f"{p.name} looks blank"


def test_plot_log_of_an_empty_recording_is_a_clear_error(tmp_path: Path) -> None:
    Recorder(tmp_path / "log", LAYOUT).close()  # nothing recorded: no file at all
    (tmp_path / "log" / "x.mcap").write_bytes(b"")
    assert read_log(tmp_path / "log").cycles == {}
    with pytest.raises(ValueError, match="no recorded cycles"):
        plot_log(tmp_path / "log", tmp_path / "plots")


def test_command_line_prints_metrics_as_json(tmp_path: Path, capsys) -> None:
    from softarmd.recording.__main__ import main

    log_dir = record(tmp_path, circle_run())
    assert main(["metrics", str(log_dir), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cycles"] == (circle_run()["state"] == RUNNING).sum()
    assert main(["info", str(tmp_path / "nothing")]) == 1
    assert "no recording" in capsys.readouterr().err


def test_both_command_lines_print_missing_figures_alike(tmp_path: Path, capsys) -> None:
    from softarmd.cli.softarm import main as softarm_main
    from softarmd.recording.__main__ import main

    recs = circle_run()
    recs["state"] = ARMED  # no RUNNING cycle: the tracking figures have nothing to go on
    log_dir = record(tmp_path, recs)
    assert main(["metrics", str(log_dir), "--json"]) == 0
    out = capsys.readouterr().out
    assert softarm_main(["metrics", str(log_dir)]) == 0
    assert capsys.readouterr().out == out
    m = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert m["max_error_cm"] is None and m["max_measured_bar"] is None and m["cycles"] == 0
    assert main(["metrics", str(log_dir)]) == 0
    text = capsys.readouterr().out
    assert re.search(r"max_error_cm: n/a$", text, re.M) and "nan" not in text.lower()
