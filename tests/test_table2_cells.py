"""Table II cells on a short path, run by the daemon's loop (sim_bus.experiments.sim_loop) on both
plants, against the targets of issue 11 (rod plant: AC <= 0.3 cm on the circle, <= 0.6 cm on the
star, within 2x of the PCC plant's cell, <= 0.62 x ID and <= 0.8 x the PID baseline, never
above 1.2 bar, saturated in at most 5 % of the cycles; a 25 g payload added mid-path recovered
from within 5 s) and the paper's on the PCC plant (sim_bus.experiments.table2)."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

import pytest

from sim_bus.experiments import table2
from sim_bus.experiments.payload_step import recovery, truncated
from sim_bus.experiments.sim_loop import Scenario, run
from softarmd.trajectory import Trajectory, paper_trajectory

pytestmark = pytest.mark.slow

PATH_S = 6.0  # of the path itself, after the approach
# (trajectory, speed, load g) -> controllers run on the rod plant; AC also runs on the PCC plant
# (its target there, and the rod's "within 2x"). The full grid is `softarm table2`.
CELLS = {
    ("circle", "low", 25): ("AC", "ID", "PID"),
    ("star", "high", 12): ("AC", "PID"),
}
PAYLOAD_CHANGE_S = 3.0  # into the path, 0 -> 25 g
RECOVERY_S = 5.0
RECOVERY_FACTOR = 1.5
WINDOW_S = 0.5  # error averaged over this window when judging the recovery


def _short(name: str, speed: str, path_s: float = PATH_S) -> Trajectory:
    return truncated(paper_trajectory(name, speed), path_s)


def _job(key: tuple) -> tuple[tuple, dict]:
    plant, traj, speed, load_g, ctl = key
    if traj == "payload":  # circle-low from 0 g, 25 g added mid-path
        path = _short("circle", "low", PAYLOAD_CHANGE_S + RECOVERY_S + 2.0)
        t_change = path.path_start_s + PAYLOAD_CHANGE_S
        log = run(Scenario(path, controller=ctl, plant=plant, payload_change=(t_change, 0.025)))
        extra = recovery(log, t_change, window_s=WINDOW_S, factor=RECOVERY_FACTOR)
    else:
        log = run(Scenario(_short(traj, speed), controller=ctl, payload_kg=load_g / 1000,
                           plant=plant))
        extra = {}
    return key, {**log.tracking(), **extra, "end_state": log.end_state, "faults": log.faults}


@pytest.fixture(scope="module")
def cells() -> dict[tuple, dict]:
    keys = [("rod", *cell, ctl) for cell, ctls in CELLS.items() for ctl in ctls]
    keys += [("pcc", *cell, "AC") for cell in CELLS]
    keys.append(("rod", "payload", "low", 0, "AC"))
    with ProcessPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        out = dict(pool.map(_job, keys))
    for key, res in out.items():
        assert res["end_state"] == "ARMED" and res["faults"] == [], (key, res)
    return out


PARAMS = [(plant, *cell) for plant in ("pcc", "rod") for cell in CELLS]


@pytest.mark.parametrize(("plant", "traj", "speed", "load_g"), PARAMS)
def test_ac_meets_the_plant_targets(cells, plant: str, traj: str, speed: str,
                                    load_g: int) -> None:
    ac = cells[(plant, traj, speed, load_g, "AC")]
    cell = f"{plant} {traj}-{speed} {load_g} g: {ac}"
    assert ac["mean_error_cm"] <= table2.AC_MEAN_MAX_CM[plant][traj], cell
    assert ac["max_commanded_bar"] <= table2.PRESSURE_MAX_BAR, cell
    assert ac["saturated_fraction"] <= table2.AC_SATURATED_MAX[plant], cell
    if plant == "rod":
        pcc = cells[("pcc", traj, speed, load_g, "AC")]
        assert ac["mean_error_cm"] <= 2 * pcc["mean_error_cm"], (cell, pcc)


@pytest.mark.parametrize(("traj", "speed", "load_g"), list(CELLS))
def test_ac_beats_the_other_controllers_on_the_rod(cells, traj: str, speed: str,
                                                   load_g: int) -> None:
    ac = cells[("rod", traj, speed, load_g, "AC")]
    for ctl in CELLS[(traj, speed, load_g)][1:]:
        other = cells[("rod", traj, speed, load_g, ctl)]
        limit = table2.AC_TO_ID_MAX if ctl == "ID" else table2.AC_TO_BASELINE_MAX
        ratio = ac["mean_error_cm"] / other["mean_error_cm"]
        assert ratio <= limit, f"{traj}-{speed} {load_g} g: AC/{ctl} {ratio:.2f}"
        assert other["max_commanded_bar"] <= table2.PRESSURE_MAX_BAR


def test_a_payload_added_mid_path_is_recovered_from_on_the_rod(cells) -> None:
    res = cells[("rod", "payload", "low", 0, "AC")]
    text = (f"steady {res['steady_cm']:.3f} cm, worst window after the change "
            f"{res['worst_window_cm']:.3f} cm, back within {RECOVERY_FACTOR}x after "
            f"{res['recovered_s']:.1f} s")
    assert res["windows"] >= RECOVERY_S / WINDOW_S, text
    assert res["max_commanded_bar"] <= table2.PRESSURE_MAX_BAR, text
    assert res["recovered_s"] <= RECOVERY_S, text
