"""The daemon's `ControlLoop` on a simulated clock, closed around a simulated plant.

No threads and no sleeping: `SimLoop.cycle()` runs one loop period at an exact simulated
instant — plant side first (mocap capture/delivery, the node's feedback), then the loop's own
`cycle_once` and the after-cycle bookkeeping its `run()` does (recording, telemetry snapshot,
cycle count), then one period of valves and arm. The valves and the mocap stand behind the
interfaces the loop uses in the daemon (`sim_devices.py`), so frame assembly, the estimator at
the loop's (simulated) wall-clock instant, every safety check and the state machine run as in
the daemon; states change only through loop requests, as commands make them. Every figure the
project reports in simulation (Table II, identification, the vcan reference) comes from here.

The simulated clock starts far from 0 (a "never received" stamp cannot look recent) and its
wall clock is a fixed offset of it. Deadlines are met exactly, so no cycle ever overruns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from sim_bus.experiments.sim_devices import SimMocap, SimValves
from sim_bus.plant import PLANT_KINDS, MocapConfig, MocapModel, make_plant, true_params
from softarmd.control import Controller
from softarmd.daemon import ops
from softarmd.daemon.commands import _arm, _select
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.loop import ControlLoop
from softarmd.daemon.states import STATE_NAMES, State
from softarmd.estimate import ConfigurationEstimator
from softarmd.estimate.rotations import matrix_from_quat
from softarmd.model import ArmParams
from softarmd.recording import CycleLayout
from softarmd.recording.layout import blank_record, record_dtype
from softarmd.trajectory import Trajectory, paper_trajectory
from softarmd.wire.commands import Reply

T0_NS = 10**12  # simulated CLOCK_MONOTONIC at the first cycle
WALL_OFFSET_NS = 1_700_000_000 * 10**9  # simulated CLOCK_REALTIME - CLOCK_MONOTONIC
ARM_TIMEOUT_S = 1.0  # mocap and the node's heartbeat must be live by then
FINISH_MARGIN_S = 2.0  # past the trajectory's duration, a run that did not end is an error
SATURATION_TOL_BAR = 1e-6

# The default configuration's base pose: the arm hangs, base z axis (along the arm) down.
_DEFAULT_POSE = DaemonConfig.default().arm.base_to_world
BASE_ROTATION = matrix_from_quat(np.asarray(_DEFAULT_POSE.quaternion_wxyz, float))
BASE_POSITION = np.asarray(_DEFAULT_POSE.position, float)


class SimClock:
    """Simulated CLOCK_MONOTONIC and CLOCK_REALTIME [ns]; only the harness moves them."""

    def __init__(self, t0_ns: int = T0_NS, wall_offset_ns: int = WALL_OFFSET_NS) -> None:
        self.now_ns = t0_ns
        self.wall_offset_ns = wall_offset_ns

    def mono(self) -> int:
        return self.now_ns

    def wall(self) -> int:
        return self.now_ns + self.wall_offset_ns


class ArrayRecorder:
    """The loop's recorder interface (`slot`/`commit`/`event`) into one preallocated array of
    records (the MCAP recorder's own record dtype), for offline runs."""

    def __init__(self, layout: CycleLayout, capacity: int) -> None:
        self.layout = layout
        self.rows = np.zeros(capacity, record_dtype(layout))
        self._blank = blank_record(layout)
        self.n = 0
        self.dropped = 0
        self._claimed = False
        self.events: list[tuple[str, str, dict]] = []

    def slot(self):
        if self.n >= self.rows.size:
            self.dropped += 1
            return None
        self.rows[self.n] = self._blank
        self._claimed = True
        return self.rows[self.n]

    def commit(self) -> None:
        if self._claimed:
            self._claimed = False
            self.n += 1

    def event(self, kind: str, message: str, data: dict | None = None) -> None:
        self.events.append((kind, message, data or {}))

    def cycles(self) -> dict[str, np.ndarray]:
        """Field -> array over the recorded cycles (as `softarmd.recording.read_cycles`)."""
        rows = self.rows[:self.n]
        out = {name: rows[name] for name in rows.dtype.names}
        out["state_names"] = np.asarray(self.layout.state_names)
        return out


def controller_for(cfg: DaemonConfig, tip_source: str = "measured") -> Controller:
    """The compiled controller the daemon builds from `cfg` (softarmd.daemon.daemon);
    `tip_source="model"` is the former law (closed on the estimate's PCC tip), an ablation."""
    gains, id_gains = cfg.controller_gains()
    return Controller(cfg.arm.params(), dt=cfg.loop.period_s,
                      p_max_bar=cfg.limits.pressure_max_bar, gains=gains, id_gains=id_gains,
                      pid_gains=cfg.controller.pid.gains(),
                      payload_columns=cfg.controller.ac.payload_columns, tip_source=tip_source)


class SimLoop:
    """`ControlLoop` + simulated valves, mocap and arm, advanced one period per `cycle()`."""

    def __init__(self, cfg: DaemonConfig, plant, *, controller: Controller | None = None,
                 mocap: MocapConfig | None = None, valve_tau_s: float = 0.03,
                 valve_dead_s: float = 0.01, capacity_s: float = 120.0) -> None:
        self.cfg = cfg
        self.plant = plant
        params = cfg.arm.params()
        n, nc = params.n, params.n_chambers
        self.clock = SimClock()
        self.period_ns = round(1e9 / cfg.loop.rate_hz)
        self.dt = self.period_ns * 1e-9
        self.valves = SimValves(nc, period_s=self.dt, tau_s=valve_tau_s,
                                dead_time_s=valve_dead_s, limit_bar=cfg.limits.pressure_max_bar)
        pose = cfg.arm.base_to_world
        R_wb = matrix_from_quat(np.asarray(pose.quaternion_wxyz, float))
        p_wb = np.asarray(pose.position, float)
        # The mocap model stamps monotonic instants; the source stamps on the wire are wall.
        model = MocapModel(mocap or MocapConfig(), R_wb, p_wb)
        model.next_capture_ns = self.clock.now_ns
        self.mocap = SimMocap(model, n + 1, self.clock.wall_offset_ns)
        self.controller = controller or controller_for(cfg)
        est = cfg.estimator
        estimator = ConfigurationEstimator(n, meas_std=est.meas_std_rad,
                                           accel_std=est.accel_std_rad_s2)
        capacity = int(capacity_s * cfg.loop.rate_hz) + 1
        layout = CycleLayout(n + 1, 2 * n, nc, self.controller.r, state_names=STATE_NAMES)
        self.recorder = ArrayRecorder(layout, capacity)
        self.loop = ControlLoop(cfg, valves=self.valves, mocap_source=self.mocap,
                                controller=self.controller, estimator=estimator,
                                recorder=self.recorder, clock=self.clock.mono,
                                wall_clock=self.clock.wall)
        # Ground truth per recorded cycle (index = loop cycle): the true tip, world [m].
        self.tip_true = np.full((capacity, 3), np.nan)
        self.hooks: list[tuple[int, Callable[[SimLoop], None]]] = []  # (t_mono_ns, action)
        self._R_wb, self._p_wb = R_wb, p_wb

    # -- one period -------------------------------------------------------------------------
    @property
    def now_ns(self) -> int:
        return self.clock.now_ns

    def at(self, t_mono_ns: int, action: Callable[[SimLoop], None]) -> None:
        """Run `action(self)` on the plant side before the first cycle at or after t."""
        self.hooks.append((t_mono_ns, action))
        self.hooks.sort(key=lambda h: h[0])

    def cycle(self) -> None:
        now = self.clock.now_ns
        lp = self.loop
        while self.hooks and self.hooks[0][0] <= now:
            self.hooks.pop(0)[1](self)
        # Plant side before the cycle: mocap samples, the node's clock.
        self.mocap.tick(now, self.plant.frames_base)
        self.valves.now_ns = now
        k = lp.cycle
        if k < self.tip_true.shape[0]:
            self.tip_true[k] = self._R_wb @ self.plant.tip_base() + self._p_wb
        # The daemon's cycle as run() performs it (the clock does not move in between: work
        # time 0, never an overrun).
        lp.tick(now, 0)
        lp.consecutive_overruns = 0
        # One period of valves and arm.
        self.plant.step(self.valves.advance(), self.dt)
        self.clock.now_ns += self.period_ns

    def cycles(self, n: int) -> None:
        for _ in range(n):
            self.cycle()

    # -- requests, as commands make them ----------------------------------------------------
    def request(self, apply: Callable[[ControlLoop, int], Reply]) -> Reply:
        """A loop request, applied at the start of the next cycle."""
        fut = self.loop.submit(apply)
        self.cycle()
        return fut.result(timeout=0)

    def start(self) -> None:
        """INIT -> IDLE, as the loop's run() does."""
        if self.loop.state == State.INIT:
            self.loop.transition(State.IDLE, "loop running")

    def select(self, controller: str) -> Reply:
        return self.request(lambda lp, now: _select(lp, controller))

    def arm(self) -> Reply:
        """IDLE -> ARMED once mocap and the node are live (the arm command's checks)."""
        reply = Reply(False, "not tried")
        for _ in range(max(1, round(ARM_TIMEOUT_S / self.dt))):
            reply = self.request(_arm)
            if reply.ok:
                break
        return reply

    def run(self, world: Trajectory, name: str | None = None) -> Reply:
        """ARMED -> RUNNING on `world` (world frame), as the run command does."""
        base = world.to_base(self.loop.R_wb, self.loop.p_wb)
        name = name or world.name
        data = {"trajectory": name, "duration_s": world.duration_s,
                "path_start_s": world.path_start_s}
        return self.request(lambda lp, now: ops.run(lp, now, base, name, data))

    def until_finished(self, max_s: float) -> State:
        """Cycle while RUNNING (the loop ends the run itself), at most `max_s` seconds."""
        for _ in range(round(max_s / self.dt)):
            if self.loop.state != State.RUNNING:
                break
            self.cycle()
        return self.loop.state

    def finish(self) -> None:
        """What the loop does when the daemon stops: vent, leave the log vented."""
        self.loop.vent()
        self.loop.record_stop()


# -- runs on a trajectory ------------------------------------------------------------------------
@dataclass
class RunLog:
    """The RUNNING cycles of one trajectory run, t from the run command [s]."""

    t: np.ndarray
    x: np.ndarray  # true tip, world [m]
    x_d: np.ndarray
    p_cmd: np.ndarray
    p_meas: np.ndarray
    a_hat: np.ndarray
    path_start_s: float
    x_meas: np.ndarray | None = None  # the mocap's tip, as the loop recorded it
    q: np.ndarray | None = None  # the loop's configuration estimate
    saturated: np.ndarray | None = None  # per cycle: some chamber at the ceiling
    end_state: str = ""
    faults: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    def tracking(self) -> dict[str, float]:
        sel = self.t >= self.path_start_s
        err = np.linalg.norm(self.x[sel] - self.x_d[sel], axis=1) * 100.0
        sat = 0.0 if self.saturated is None else float(self.saturated[sel].mean())
        out = {"max_error_cm": float(err.max()), "mean_error_cm": float(err.mean()),
               "std_error_cm": float(err.std()),
               "max_commanded_bar": float(self.p_cmd.max()), "saturated_fraction": sat}
        if self.x_meas is not None:
            meas = np.linalg.norm(self.x_meas[sel] - self.x_d[sel], axis=1) * 100.0
            out["mean_error_measured_cm"] = float(np.nanmean(meas))
        return out


@dataclass
class Scenario:
    trajectory: Trajectory  # world frame
    controller: str = "AC"
    payload_kg: float = 0.0
    plant: str = "pcc"
    rate_hz: float = 500.0
    mocap: MocapConfig = field(default_factory=MocapConfig)
    valve_tau_s: float = 0.03
    valve_dead_s: float = 0.01
    payload_columns: bool = False
    payload_change: tuple[float, float] | None = None  # (s after the run command, new kg)
    tip_source: str = "measured"  # "model": the former law's ablation (Controller tip_source)


def scenario_config(sc: Scenario, cfg: DaemonConfig | None = None) -> DaemonConfig:
    """The daemon's default configuration (lab limits) at the scenario's rate."""
    cfg = cfg or DaemonConfig.default()
    ac = replace(cfg.controller.ac, payload_columns=sc.payload_columns)
    return replace(cfg, loop=replace(cfg.loop, rate_hz=sc.rate_hz),
                   controller=replace(cfg.controller, ac=ac))


def run(sc: Scenario, nominal: ArmParams | None = None, plant_params: ArmParams | None = None,
        controller: Controller | None = None, cfg: DaemonConfig | None = None) -> RunLog:
    """One trajectory run of the daemon's loop: start, select, arm, run until the loop ends it."""
    cfg = scenario_config(sc, cfg)
    nominal = nominal or cfg.arm.params()
    if sc.plant not in PLANT_KINDS:
        raise ValueError(f"plant: must be one of {PLANT_KINDS}, got {sc.plant!r}")
    plant = make_plant(sc.plant, plant_params or true_params(sc.payload_kg, nominal))
    plant.set_payload(sc.payload_kg)
    if controller is not None:
        if controller.tip_source != sc.tip_source:
            raise ValueError(f"Scenario.tip_source {sc.tip_source!r}, the controller's "
                             f"{controller.tip_source!r}")
        controller.reset_adaptation()
    else:
        controller = controller_for(cfg, sc.tip_source)
    approach = 1.0  # s of cycles before the run command (arming included)
    sim = SimLoop(cfg, plant, controller=controller, mocap=sc.mocap,
                  valve_tau_s=sc.valve_tau_s, valve_dead_s=sc.valve_dead_s,
                  capacity_s=sc.trajectory.duration_s + approach + FINISH_MARGIN_S + 1.0)
    sim.start()
    _check(sim.select(sc.controller), "select")
    _check(sim.arm(), "arm")
    t_run = sim.now_ns
    if sc.payload_change is not None:
        t_s, kg = sc.payload_change
        sim.at(t_run + round(t_s * 1e9), lambda s: s.plant.set_payload(kg))
    _check(sim.run(sc.trajectory), "run")
    sim.until_finished(sc.trajectory.duration_s + FINISH_MARGIN_S)
    end = sim.loop.state
    sim.finish()
    return run_log(sim, t_run, sc.trajectory.path_start_s, end)


def _check(reply: Reply, what: str) -> None:
    if not reply.ok:
        raise RuntimeError(f"simulated daemon refused {what}: {reply.reason}")


def run_log(sim: SimLoop, t_run_ns: int, path_start_s: float, end: State) -> RunLog:
    c = sim.recorder.cycles()
    sel = (c["state"] == int(State.RUNNING)) & (c["t_mono_ns"] >= t_run_ns)
    idx = c["cycle"][sel].astype(np.int64)
    p_max = sim.cfg.limits.pressure_max_bar
    p_cmd = c["pressure_cmd_bar"][sel]
    return RunLog(t=(c["t_mono_ns"][sel] - t_run_ns) * 1e-9, x=sim.tip_true[idx],
                  x_d=c["x_d"][sel], p_cmd=p_cmd, p_meas=c["pressure_meas_bar"][sel],
                  a_hat=c["a_hat"][sel], path_start_s=path_start_s, x_meas=c["x"][sel],
                  q=c["q"][sel],
                  saturated=(p_cmd >= p_max - SATURATION_TOL_BAR).any(axis=1).astype(float),
                  end_state=end.name, faults=_fault_list(sim.loop))


def _fault_list(lp: ControlLoop) -> list[str]:
    from softarmd.daemon.faults import fault_names

    return fault_names(int(lp.faults))


def reference_tracking(name: str, rate_hz: float,
                       payload_change: tuple[float, float] | None = None, *,
                       speed: str = "high", plant: str = "pcc") -> dict[str, float]:
    """The offline figure of a vcan tracking case (the inputs and outputs of
    tests/integration/tracking_cases.py `offline_tracking`): the daemon's loop on the simulated
    plant, same trajectory, default controller, valves, mocap and loop rate."""
    log = run(Scenario(paper_trajectory(name, speed), rate_hz=rate_hz,
                       payload_change=payload_change, plant=plant))
    if log.end_state != State.ARMED.name:
        raise RuntimeError(f"reference run of {name}-{speed} ended {log.end_state} "
                           f"{log.faults}")
    return log.tracking()
