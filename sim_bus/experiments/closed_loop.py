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

import numpy as np

from sim_bus.plant import ArmPlant, MocapConfig, MocapModel, ValveBank, true_params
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


PLANTS = ("pcc", "rod")


def _make_plant(kind: str, params: ArmParams):
    if kind not in PLANTS:
        raise ValueError(f"Scenario.plant: must be one of {PLANTS}, got {kind!r}")
    if kind == "pcc":
        return ArmPlant(params)
    from sim_bus.plant import make_plant  # the rod model and its engine load only when asked

    return make_plant(kind, params)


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
