"""The fixed-rate control loop: read -> update -> write, on absolute monotonic deadlines.

One cycle:
  read    latest valve feedback (non-blocking CAN drain) and the latest complete mocap frame
  update  estimate (phi, theta) and rates at the cycle instant, check every safety limit,
          run the compiled control step (law, allocation, adaptation: one call)
  write   one transmission of the setpoints (vented unless RUNNING)
then hand the cycle to the recorder (a preallocated ring slot) and, every few cycles, refresh
the telemetry snapshot. Commands reach the loop as requests queued by other threads and are
applied between cycles; nothing here blocks, logs or waits on I/O.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from queue import Empty, SimpleQueue
from threading import Event, Lock

import numpy as np

from drivers.interfaces import MocapSource, ValveBus
from softarmd.control import Controller
from softarmd.control.names import CONTROLLER_CODES
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.cycle_step import COMMITTED, ESTIMATE, LAW, RUNNING, TIP, CycleStep
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.mocap_input import MocapInput
from softarmd.daemon.ops import LAW_OF, Envelope, apply_envelope
from softarmd.daemon.rt import DeadlineSleeper
from softarmd.daemon.states import State, check_transition
from softarmd.estimate import ConfigurationEstimator
from softarmd.estimate.rotations import matrix_from_quat
from softarmd.trajectory import Trajectory
from softarmd.wire.commands import Reply

CONTROLLER_NAMES = {v: k for k, v in CONTROLLER_CODES.items()}
NODE_GRACE_CYCLES = 25  # the node needs a few valid frames to leave its vented state
E2E_RING = 1 << 16


@dataclass
class LoopRequest:
    """A command for the loop thread: `apply(loop, now_ns)` returns the reply."""

    apply: Callable[[ControlLoop, int], Reply]
    future: Future


class ControlLoop:
    def __init__(self, cfg: DaemonConfig, *, valves: ValveBus, mocap_source: MocapSource,
                 controller: Controller, estimator: ConfigurationEstimator, recorder=None,
                 notifier=None, clock: Callable[[], int] = time.monotonic_ns,
                 wall_clock: Callable[[], int] = time.time_ns) -> None:
        self.cfg = cfg
        self.valves = valves
        self.controller = controller
        self.estimator = estimator
        self.recorder = recorder
        self.notifier = notifier
        self.clock = clock
        self.wall_clock = wall_clock  # CLOCK_REALTIME ns: the mocap's source time stamps
        self.period_ns = round(1e9 / cfg.loop.rate_hz)
        lim = cfg.limits
        self.stale_s = lim.mocap_stale_s
        self.heartbeat_s = lim.valve_heartbeat_timeout_s
        self.tol_bar = lim.pressure_tracking_tolerance_bar
        self.tol_cycles = max(1, int(lim.pressure_tracking_time_s * cfg.loop.rate_hz))
        self.max_overruns = cfg.loop.max_consecutive_overruns
        n = controller.n
        self.n_bodies = n + 1
        self.mocap = MocapInput(mocap_source, self.n_bodies)
        b2w = cfg.arm.base_to_world
        self.R_wb = matrix_from_quat(np.asarray(b2w.quaternion_wxyz, float))
        self.p_wb = np.asarray(b2w.position, float)
        estimator.set_base_pose(self.R_wb, self.p_wb)  # the measured tip in the base frame
        # Buffers of the real-time path: allocated once.
        self.q, self.dq = np.zeros(2 * n), np.zeros(2 * n)
        self.ref = np.zeros(9)
        self.tip = np.zeros(6)  # measured tip (x, x'), base frame, at the cycle instant
        self.zero = np.zeros(controller.n_chambers)
        self.p_cmd = np.zeros(controller.n_chambers)
        self.x_w, self.xd_w = np.full(3, np.nan), np.full(3, np.nan)
        self._bind_buffers()
        # Per answered mocap frame: its source stamp -> the CAN frame that answers it (wall
        # clock), and the mocap input's receipt of it -> that frame (monotonic): the difference
        # is the mocap's transit, the rest the daemon's own part. The stamp itself too, so a
        # source that logs when it published a frame can be joined with it.
        self.e2e_ns = np.zeros(E2E_RING, dtype=np.int64)
        self.rx_to_can_ns = np.zeros(E2E_RING, dtype=np.int64)
        self.e2e_src_ns = np.zeros(E2E_RING, dtype=np.int64)
        self.e2e_count = 0
        self._fresh = False
        self._tracking = False  # this cycle sent the controller's pressures: check them
        # State.
        self.state = State.INIT
        self.faults = Fault.NONE
        self.controller_name = cfg.controller.default
        controller.select(LAW_OF[self.controller_name])
        self.trajectory: Trajectory | None = None  # base frame
        self.trajectory_name: str | None = None
        # A run accepted while RUNNING: it starts in the cycle the running one ends.
        self.queued: Trajectory | None = None
        self.queued_name: str | None = None
        self.t0_ns = 0
        self.cycle = 0
        self.overruns = 0
        self.consecutive_overruns = 0
        self.tracking_bad = 0
        self.state_since_cycle = 0
        self.cpu_share = 0.0  # loop thread CPU time / wall time of the last run()
        self.started_ns = clock()
        self.requests: SimpleQueue[LoopRequest] = SimpleQueue()
        self.events: deque[tuple[int, str, str, dict]] = deque(maxlen=1024)
        # Telemetry snapshot, refreshed by the loop, read by the telemetry thread.
        self.tele_lock = Lock()
        self.tele: dict = {}
        self._new_window()
        self.tele_every = max(1, int(cfg.loop.rate_hz / cfg.telemetry.rate_hz))
        self.watchdog_every = max(1, int(cfg.loop.rate_hz / 4))

    def _bind_buffers(self) -> None:
        """The compiled calls read and write the loop's buffers in place (again after they
        move): the estimator's outputs are the controller's inputs."""
        est, ctrl = self.estimator, self.controller
        est.bind_outputs(self.q, self.dq, self.tip)
        ctrl.bind_inputs(self.q, self.dq, self.ref, self.tip)
        self._step = CycleStep(estimator=est.call, laws=ctrl.law_calls, p_law=ctrl.p_bar,
                               ref=self.ref, tip_body=self.mocap.pos[-1], x_w=self.x_w,
                               R_wb=self.R_wb, p_wb=self.p_wb, xd_w=self.xd_w,
                               measured=self.valves.measured_bar, commanded=self.p_cmd)

    # -- state machine ------------------------------------------------------------------------
    def transition(self, dst: State, why: str, now_ns: int | None = None) -> None:
        if dst == self.state:
            return
        check_transition(self.state, dst)
        src, self.state = self.state, dst
        self.state_since_cycle = self.cycle
        if dst in (State.FAULT, State.ESTOP, State.IDLE, State.ARMED):
            self.trajectory = None
            if self.queued is not None:
                self._event("info", f"queued run {self.queued_name} dropped ({why})", {})
                self.queued = self.queued_name = None
        self._event("state", f"{src.name} -> {dst.name}: {why}",
                    {"from": src.name, "to": dst.name, "why": why,
                     "faults": fault_names(int(self.faults))})

    def fault(self, code: Fault, why: str) -> None:
        """Enter FAULT (vented) unless already faulted; codes accumulate."""
        new = code & ~self.faults
        self.faults |= code
        if new:
            self._event("fault", why, {"fault": fault_names(int(new))})
        if self.state not in (State.FAULT, State.ESTOP):
            self.transition(State.FAULT, why)

    def _event(self, kind: str, message: str, data: dict) -> None:
        self.events.append((self.clock(), kind, message, data))
        if self.recorder is not None:
            try:
                self.recorder.event(kind, message, data)
            except Exception:  # a broken recorder must not stop a transition to safety
                pass

    # -- requests from other threads --------------------------------------------------------
    def submit(self, apply: Callable[[ControlLoop, int], Reply]) -> Future:
        fut: Future = Future()
        self.requests.put(LoopRequest(apply, fut))
        return fut

    def submit_envelope(self, env: Envelope) -> Future:
        """A loop operation message (softarmd.daemon.ops), as the real-time core applies it."""
        return self.submit(lambda lp, now: apply_envelope(lp, now, env))

    def _apply_requests(self, now_ns: int) -> None:
        requests = self.requests
        for _ in range(4):
            if requests.empty():  # the usual case: no exception raised and caught per cycle
                return
            try:
                req = requests.get_nowait()
            except Empty:
                return
            try:
                reply = req.apply(self, now_ns)
            except Exception as e:  # a handler bug must not take the loop down
                reply = Reply(False, f"internal error: {type(e).__name__}: {e}")
            req.future.set_result(reply)

    # -- the cycle ------------------------------------------------------------------------------
    def cycle_once(self, now_ns: int) -> None:
        """read -> update -> write for the cycle starting at now_ns."""
        try:
            self._apply_requests(now_ns)
            p = self._read_update(now_ns)
        except Exception as e:
            self._fresh = self._tracking = False
            self.fault(Fault.EXCEPTION, f"unexpected {type(e).__name__} in the loop: {e}")
            p = self.zero
        self.valves.write(p)  # write: one transmission per cycle
        if self._fresh:  # the frame that answers this mocap sample just went out
            self._answered()
        # A tracking fault takes effect from the next cycle, as it did when checked before
        # the write.
        if self._tracking:
            self._tracking = False
            try:
                self._check_tracking(float(self._step.worst[0]))
            except Exception as e:
                self.fault(Fault.EXCEPTION, f"unexpected {type(e).__name__} in the loop: {e}")

    def _answered(self, src: int | None = None, rx_mono: int | None = None) -> None:
        """The CAN frame answering the latest mocap frame (its source stamp and receipt: the
        mocap input's unless given) just went out: its latencies."""
        if src is None:
            src, rx_mono = self.mocap.last_frame_t_ns, self.mocap.last_frame_rx_mono_ns
        k = self.e2e_count & (E2E_RING - 1)
        e2e = self.wall_clock() - src
        self.e2e_ns[k] = e2e
        if e2e > self.window_mocap_to_can_ns:
            self.window_mocap_to_can_ns = e2e
        self.rx_to_can_ns[k] = self.clock() - rx_mono
        self.e2e_src_ns[k] = src
        self.e2e_count += 1

    def _read_update(self, now_ns: int) -> np.ndarray:
        # read
        self.valves.poll(now_ns)
        self._fresh = self.mocap.read()
        if self._fresh:
            self.estimator.add_sample(self.mocap.quat, self.mocap.last_frame_t_ns,
                                      self.mocap.pos)
        # Until a first frame the estimator leaves its outputs as they were (arming needs
        # live mocap); its evaluation is made in the cycle step, below.
        flags = ESTIMATE if self.estimator.prepare(self.wall_clock()) else 0
        # update
        st = self.state
        if st == State.INIT:  # nothing measured yet, nothing commanded
            self._step(flags)
            return self.zero
        if st in (State.ARMED, State.RUNNING):
            self._check_limits(now_ns)
        t = 0.0
        if self.state == State.RUNNING and self.trajectory is not None:
            t = (now_ns - self.t0_ns) * 1e-9
            if t > self.trajectory.duration_s:
                if self.queued is None:
                    self._event("info", f"trajectory {self.trajectory_name} finished", {})
                    self.transition(State.ARMED, "trajectory finished")
                else:
                    t = self._start_queued(t)
        if self.state != State.RUNNING or self.trajectory is None:
            self._step(flags | TIP)
            return self.zero
        step = self._step
        if step.trajectory is not self.trajectory:
            step.set_trajectory(self.trajectory)
        if self.controller.law != step.law_name:
            step.select(self.controller.law)
        # The law's step committed only if valid and its pressures finite (compiled check).
        if not step(flags | TIP | RUNNING | LAW, t) & COMMITTED:
            self.fault(Fault.NON_FINITE, "the controller produced a non-finite output")
            return self.zero
        self._tracking = True
        return self.p_cmd

    @property
    def trajectory_end_w(self) -> np.ndarray | None:
        """Where the running trajectory ends (world frame): a queued run starts there."""
        if self.trajectory is None:
            return None
        return self.R_wb @ self.trajectory.x[-1] + self.p_wb

    def _start_queued(self, t: float) -> float:
        """The queued run takes over where the running one ended (both at rest there): its
        clock starts at the old one's end, so no cycle is lost or repeated. Returns its t."""
        ended, ended_s = self.trajectory_name, self.trajectory.duration_s
        self.trajectory, self.trajectory_name = self.queued, self.queued_name
        self.queued = self.queued_name = None
        self.t0_ns += round(ended_s * 1e9)
        self.tracking_bad = 0
        self._handed_over()
        self._event("info", f"trajectory {ended} finished; running {self.trajectory_name}",
                    {"from": ended, "to": self.trajectory_name})
        return t - ended_s

    def _handed_over(self) -> None:
        """A queued trajectory became the running one (the core publishes which)."""

    def _check_limits(self, now_ns: int) -> None:
        age = self.mocap.age_s(now_ns)
        if age > self.stale_s:
            self.fault(Fault.MOCAP_STALE, f"mocap stale: no complete frame for {age:.3f} s "
                                          f"(limit {self.stale_s} s)")
        elif self.mocap.frozen:
            self.fault(Fault.MOCAP_FROZEN, "mocap frozen: identical poses in "
                                           f"{self.mocap.identical} consecutive frames")
        hb = self.valves.heartbeat_age_s(now_ns)
        if hb > self.heartbeat_s:
            self.fault(Fault.VALVE_HEARTBEAT, f"valve node heartbeat lost for {hb:.3f} s "
                                              f"(limit {self.heartbeat_s} s)")
        elif (problem := self.valve_feedback_problem(now_ns)) is not None:
            # Before the vented-flag check: without feedback that flag is stale, not news.
            self.fault(Fault.VALVE_FEEDBACK, problem)
        if (self.state == State.RUNNING and self.valves.node_reports_vented
                and self.cycle - self.state_since_cycle > NODE_GRACE_CYCLES):
            self.fault(Fault.NODE_VENTED, "the valve node vented on its own (node watchdog or "
                                          f"rejected frames: {self.valves.node_vent_reason})")

    def valve_feedback_problem(self, now_ns: int) -> str | None:
        """Why the node's pressure feedback is missing while its heartbeat is not, or None.
        Checked in every ARMED/RUNNING cycle and by `arm`."""
        fb = self.valves.feedback_age_s(now_ns)
        if fb <= self.heartbeat_s:
            return None
        since = "from every bank yet" if math.isinf(fb) else f"for {fb:.3f} s"
        return (f"valve feedback missing: no pressure feedback frame {since} (limit "
                f"{self.heartbeat_s} s) while the node's NodeStatus heartbeat arrives")

    def interface_counters(self) -> dict[str, dict[str, int]]:
        """The hardware interfaces' counters for status replies (copies; never in the cycle).
        A MocapSource counts no rejections: the Zenoh subscriber does, where it runs (the
        companion: CoreProxy.interface_counters)."""
        return {"valve_counters": dict(self.valves.counters), "mocap_rejected": {}}

    def _check_tracking(self, worst: float) -> None:
        """`worst`: this cycle's largest |measured - commanded| [bar] (NaN: a sensor invalid,
        which counts as far off)."""
        if not worst <= self.tol_bar:
            self.tracking_bad += 1
            if self.tracking_bad > self.tol_cycles:
                self.fault(Fault.PRESSURE_TRACKING,
                           f"measured pressure {worst:.2f} bar away from commanded for "
                           f"{self.tracking_bad / self.cfg.loop.rate_hz:.2f} s "
                           f"(tolerance {self.tol_bar} bar)")
        else:
            self.tracking_bad = 0

    # -- recording and telemetry --------------------------------------------------------------
    def _record(self, now_ns: int, wake_ns: int, work_ns: int, p: np.ndarray) -> None:
        rec = self.recorder
        slot = rec.slot() if rec is not None else None
        if slot is None:
            return
        slot["t_mono_ns"] = now_ns
        slot["cycle"] = self.cycle
        slot["wake_latency_ns"] = wake_ns
        slot["work_ns"] = work_ns
        slot["overrun_count"] = self.overruns
        slot["body_position"] = self.mocap.pos
        quat = slot["body_quat_xyzw"]
        quat[:, :3] = self.mocap.quat[:, 1:]
        quat[:, 3] = self.mocap.quat[:, 0]
        slot["q"] = self.q
        slot["qd"] = self.dq
        slot["x"] = self.x_w
        slot["x_d"] = self.xd_w
        slot["pressure_cmd_bar"] = p
        slot["pressure_meas_bar"] = self.valves.measured_bar
        slot["a_hat"] = self.controller.a_hat
        slot["b_hat"] = self.controller.b_hat
        slot["s"] = self.controller.s
        slot["fault_mask"] = int(self.faults)
        slot["controller"] = CONTROLLER_CODES[self.controller_name]
        slot["state"] = int(self.state)
        h = getattr(self.controller, "h", None)  # the task-space AC's adapted preview [s]
        if h is not None and "preview_s" in slot.dtype.names:
            slot["preview_s"] = h[0]
        rec.commit()

    def _snapshot(self, now_ns: int, p: np.ndarray) -> None:
        err = float(np.linalg.norm(self.x_w - self.xd_w))
        snap = {
            "t": now_ns * 1e-9, "state": self.state.name, "controller": self.controller_name,
            "tip_error_m": err if math.isfinite(err) else None,
            "x": self.x_w.tolist(), "x_d": self.xd_w.tolist(), "q": self.q.tolist(),
            "p_cmd_bar": p.tolist(), "p_meas_bar": self.valves.measured_bar.tolist(),
            "wake_latency_us": self.window_wake_max_ns * 1e-3,
            "work_time_us": self.window_work_max_ns * 1e-3,
            "mocap_to_can_ms": (self.window_mocap_to_can_ns * 1e-6
                                if self.window_mocap_to_can_ns >= 0 else None),
            "window_cycles": self.window_cycles, "overruns": self.overruns,
            "faults": fault_names(int(self.faults)), "cycle": self.cycle,
            "trajectory": self.trajectory_name if self.trajectory is not None else None,
            "trajectory_t": ((now_ns - self.t0_ns) * 1e-9 if self.trajectory is not None
                             else None),
        }
        with self.tele_lock:
            self.tele = snap
        self._new_window()

    def _new_window(self) -> None:
        """Start the next telemetry window's worst-of figures."""
        self.window_wake_max_ns = self.window_work_max_ns = self.window_cycles = 0
        self.window_mocap_to_can_ns = -1  # -1: no new mocap frame in the window

    # -- the loop -------------------------------------------------------------------------------
    def run(self, stop: Event, sleeper: DeadlineSleeper | None = None,
            max_cycles: int | None = None) -> None:
        """Run until `stop` is set; vents the valves on the way out."""
        sleeper = sleeper or DeadlineSleeper()
        if self.state == State.INIT:
            self.transition(State.IDLE, "loop running")
        if self.notifier is not None:
            self.notifier.ready()
        deadline = self.clock()
        period = self.period_ns
        cpu0, wall0 = time.thread_time_ns(), time.monotonic_ns()
        try:
            while not stop.is_set() and (max_cycles is None or self.cycle < max_cycles):
                sleeper.sleep_until(deadline)
                now = self.clock()
                end = self.tick(now, now - deadline)
                deadline += period
                if end > deadline:  # this cycle ran into the next period
                    missed = (end - deadline) // period + 1
                    self.overruns += missed
                    self.consecutive_overruns += 1
                    deadline += (missed - 1) * period  # skip the periods already lost
                    if self.consecutive_overruns > self.max_overruns and \
                            self.state in (State.ARMED, State.RUNNING):
                        self.fault(Fault.OVERRUNS, f"{self.consecutive_overruns} consecutive "
                                                   "overruns")
                else:
                    self.consecutive_overruns = 0
        finally:
            self.cpu_share = (time.thread_time_ns() - cpu0) / max(1, time.monotonic_ns() - wall0)
            self.vent()
            if stop.is_set():
                self.record_stop()

    def tick(self, now: int, wake: int) -> int:
        """One cycle as `run()` performs it: `cycle_once`, then recording, telemetry and the
        watchdog; returns the clock after the cycle's work. A simulated clock calls the same."""
        self.cycle_once(now)
        end = self.clock()
        try:
            self._after_cycle(now, wake, end - now)
        except Exception as e:  # telemetry/recording must never stop the loop
            self.fault(Fault.EXCEPTION, f"unexpected {type(e).__name__} after the cycle: {e}")
        self.cycle += 1
        return end

    def record_stop(self) -> None:
        """Leave the log ending on what the valves were told last: vented, not RUNNING."""
        try:
            if self.state == State.RUNNING:
                self.transition(State.ARMED, "daemon stopping")
            if self.state == State.ARMED:
                self.transition(State.IDLE, "daemon stopping")
            self._record(self.clock(), 0, 0, self.zero)
            self.cycle += 1
        except Exception:  # stopping must never fail on the log
            pass

    def _after_cycle(self, now: int, wake: int, work: int) -> None:
        p = self.p_cmd if self.state == State.RUNNING else self.zero
        self._record(now, wake, work, p)
        if wake > self.window_wake_max_ns:
            self.window_wake_max_ns = wake
        if work > self.window_work_max_ns:
            self.window_work_max_ns = work
        self.window_cycles += 1
        if self.cycle % self.tele_every == 0:
            self._snapshot(now, p)
        if self.notifier is not None and self.cycle % self.watchdog_every == 0:
            self.notifier.watchdog()

    def vent(self) -> None:
        for _ in range(3):  # a lost frame must not leave the node at the last setpoint
            self.valves.vent()
