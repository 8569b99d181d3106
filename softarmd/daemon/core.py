"""The real-time core: CAN, estimator, compiled controller and state machine, alone in a process.

`core_main` runs in a child that softarmd spawns (or, for python-can's in-process `virtual`
bus, in a thread of softarmd itself: that bus reaches nothing outside its process). It builds
the controller, estimator and valve driver, tells the companion the sizes of the shared
segment, attaches to it and runs `CoreLoop`: the daemon's `ControlLoop` whose outside world is
shared memory (docs/realtime.md):

  in    the latest mocap frame (seqlock), command envelopes (mailbox), the companion's beat
  out   status cells every cycle, the telemetry block (seqlock), cycle records (ring),
        events and replies (message ring)

Nothing here takes a lock another process can hold, and nothing logs: events travel to the
companion, which logs, publishes and records them.

The two watch each other. The core faults (COMPANION_LOST, then vented setpoints every cycle)
when the companion's beat is older than COMPANION_TIMEOUT_S or its parent process has gone;
after a death it sends EXIT_AFTER_CYCLES vented cycles and exits without a vent request, so the
node's own watchdog takes it to its safe state as for a dead daemon. The companion reports a
dead core (CORE_DEAD) and stops the systemd watchdog pings.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import pickle
import signal
import time
from dataclasses import dataclass, replace

import numpy as np

from drivers.interfaces import ValveBus, copy_pose
from drivers.protocol import gripper_every
from drivers.valve_driver import COUNTER_NAMES, ValveBusConfig, ValveDriver
from softarmd.control import Controller
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.fast_cycle import (
    FC_ANSWERED,
    FC_CHANGED,
    FC_DONE,
    FC_NONFINITE,
    FC_TRACK_BAD,
    FC_TRACK_RESET,
    FC_TX_FAILED,
    FastCycle,
)
from softarmd.daemon.faults import Fault
from softarmd.daemon.loop import CONTROLLER_CODES, E2E_RING, ControlLoop
from softarmd.daemon.ops import Envelope, apply_envelope
from softarmd.daemon.rt import apply_realtime, make_sleeper
from softarmd.daemon.shm import (
    Layout,
    MsgRing,
    RecordRing,
    Segment,
    Seqlock,
    add_msg_ring,
    add_record_ring,
    add_seqlock,
)
from softarmd.daemon.states import STATE_NAMES, State
from softarmd.estimate import ConfigurationEstimator
from softarmd.recording.layout import CycleLayout, blank_record, record_dtype
from softarmd.trajectory import Trajectory
from softarmd.trajectory.paths import TABLE_DT_S
from softarmd.wire.commands import Reply

COMPANION_TIMEOUT_S = 1.0
EXIT_AFTER_CYCLES = 2
GC_EVERY_S = 2.0  # young-generation collection in the core, when gc is frozen (loop.freeze_gc)
CMD_SLOTS, CMD_BYTES = 32, 16384
OUT_SLOTS, OUT_BYTES = 1024, 8192
RECORD_RING_MIN = 8192  # cycles (16 s at 500 Hz) the companion may fall behind by
TABLE_MARGIN_ROWS = 16
START_TIMEOUT_S = 300.0  # the first start compiles the model (systemd's TimeoutStartSec: 120)

# Status cells (written by the core only).
(S_PID, S_STATE, S_FAULTS, S_CYCLE, S_OVERRUNS, S_CTRL, S_TRAJ, S_BEAT, S_STARTED, S_E2E,
 S_CPU_PPM, S_SLOT, S_DONE, S_LOST_CYCLE, S_TORN, S_RUNS, S_QUEUED, S_FAST) = range(18)
N_STATUS = 18
RUN_INDEX = "run_index"  # in a run's reply: the S_RUNS value while it runs (companion only)
# Companion cells (written by the companion only).
C_BEAT, C_STOP = 0, 1
N_COMPANION = 4
# Telemetry scalars (float64 in the telemetry seqlock).
(T_T, T_ERR, T_WAKE_US, T_WORK_US, T_WINDOW, T_TRAJ_T, T_CYCLE, T_OVERRUNS, T_STATE, T_CTRL,
 T_FAULTS, T_MOCAP_MS) = range(12)
N_TELE = 12
MOCAP_FIELDS = ("pos", "quat", "t_ns", "seq", "rx")
TELE_FIELDS = ("scal", "x", "x_d", "q", "p_cmd", "p_meas")


@dataclass(frozen=True)
class CoreShape:
    """Sizes the companion needs to lay out the segment (sent by the core once built)."""

    n: int  # segments
    n_chambers: int
    n_coeffs: int
    rows_max: int  # trajectory table rows per slot
    records: int

    @property
    def n_bodies(self) -> int:
        return self.n + 1

    def cycle_layout(self) -> CycleLayout:
        return CycleLayout(self.n_bodies, 2 * self.n, self.n_chambers, self.n_coeffs,
                           state_names=STATE_NAMES)


def build_layout(s: CoreShape) -> Layout:
    nb, nq, nc = s.n_bodies, 2 * s.n, s.n_chambers
    lay = Layout()
    lay.add("status", N_STATUS, np.int64)
    lay.add("companion", N_COMPANION, np.int64)
    lay.add("valve", len(COUNTER_NAMES), np.int64)
    add_seqlock(lay, "mocap", {"pos": ((nb, 3), np.float64), "quat": ((nb, 4), np.float64),
                               "t_ns": (nb, np.int64), "seq": (nb, np.int64),
                               "rx": (nb, np.int64)})
    add_seqlock(lay, "tele", {"scal": (N_TELE, np.float64), "x": (3, np.float64),
                              "x_d": (3, np.float64), "q": (nq, np.float64),
                              "p_cmd": (nc, np.float64), "p_meas": (nc, np.float64)})
    add_msg_ring(lay, "cmd", CMD_SLOTS, CMD_BYTES)
    add_msg_ring(lay, "out", OUT_SLOTS, OUT_BYTES)
    add_record_ring(lay, "rec", s.records, record_dtype(s.cycle_layout()))
    lay.add("e2e", E2E_RING, np.int64)
    lay.add("rx_to_can", E2E_RING, np.int64)
    lay.add("e2e_src", E2E_RING, np.int64)
    lay.add("traj", (2, s.rows_max, 9), np.float64)
    return lay


def build_parts(cfg: DaemonConfig, can_bus=None) -> tuple[Controller, ConfigurationEstimator,
                                                             ValveDriver]:
    """The compiled controller (from the cache), the estimator and the CAN driver."""
    params = cfg.arm.params()
    gains, id_gains = cfg.controller_gains()
    ac = cfg.controller.ac
    controller = Controller(
        params, dt=cfg.loop.period_s, p_max_bar=cfg.limits.pressure_max_bar,
        gains=gains, id_gains=id_gains, pid_gains=cfg.controller.pid.gains(),
        payload_columns=ac.payload_columns)
    est = cfg.estimator
    estimator = ConfigurationEstimator(params.n, meas_std=est.meas_std_rad,
                                       accel_std=est.accel_std_rad_s2)
    valves = ValveDriver(ValveBusConfig(
        interface=cfg.can.interface, channel=cfg.can.channel,
        n_chambers=params.n_chambers, node_id=cfg.can.node_id,
        limit_bar=cfg.limits.pressure_max_bar,
        heartbeat_timeout_s=cfg.limits.valve_heartbeat_timeout_s,
        bitrate=cfg.can.bitrate, gripper_every=gripper_every(cfg.loop.rate_hz)), bus=can_bus)
    return controller, estimator, valves


class ShmMocapSource:
    """The mocap frame from the seqlock: the core's `drivers.interfaces.MocapSource`. A read
    that overlapped a write every time keeps the last consistent frame (counted in `torn`)."""

    def __init__(self, views: dict, n_bodies: int) -> None:
        self.lock = Seqlock(views, "mocap", MOCAP_FIELDS)
        if self.lock.arrays[0].shape != (n_bodies, 3):
            raise ValueError(f"the mocap seqlock holds {self.lock.arrays[0].shape[0]} bodies, "
                             f"not {n_bodies}")
        # A new frame costs two copies: the segment's bytes into scratch (kept only if
        # consistent), scratch into good.
        self._scratch, _ = self.lock.local()
        self._good_buf, self._good = self.lock.local()
        self._good[1][:, 0] = 1.0
        self._good[3][:] = -1
        self.torn = 0
        self._last_seq = -2

    @property
    def last_seq(self) -> int:
        """The sequence of the frame last read whole: an equal one in the segment means no
        write since."""
        return self._last_seq

    @last_seq.setter
    def last_seq(self, seq: int) -> None:  # C code read it (softarmd/daemon/fast_cycle.c)
        self._last_seq = seq

    @property
    def buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """(scratch, good): the frame's bytes as read, and the last consistent frame."""
        return self._scratch, self._good_buf

    def read_into(self, out_pos: np.ndarray, out_quat: np.ndarray, out_t_ns: np.ndarray,
                  out_seq: np.ndarray, *, out_rx_mono_ns: np.ndarray | None = None) -> bool:
        """`out` must be the same arrays every call (MocapInput's): with no write since the
        last read they already hold the frame, nothing is copied and this returns False."""
        s = int(self.lock.seq[0])
        if s == self._last_seq:
            return False
        got = self.lock.read_frame(self._scratch)
        if got >= 0:
            self._last_seq = got
            np.copyto(self._good_buf, self._scratch)
        else:
            self.torn += 1
        copy_pose(self._good, out_pos, out_quat, out_t_ns, out_seq, out_rx_mono_ns)
        return True


class CoreRecorder:
    """The loop's recorder: cycle records into the shared ring, events to the companion."""

    def __init__(self, ring: RecordRing, out: MsgRing) -> None:
        self.ring = ring
        self.out = out

    def slot(self):
        return self.ring.slot()

    def commit(self) -> None:
        self.ring.commit()

    def event(self, kind: str, message: str, data: dict) -> None:
        msg = pickle.dumps(("event", time.monotonic_ns(), kind, message, data))
        if not self.out.put(msg):  # too big: the message alone still says what happened
            self.out.put(pickle.dumps(("event", time.monotonic_ns(), kind, message, {})))


class _Stop:
    """`run()`'s stop condition: a companion request, a signal, or the companion gone."""

    def __init__(self, loop: CoreLoop, cells: np.ndarray) -> None:
        self.loop = loop
        self.cells = cells
        self.signalled = False

    def is_set(self) -> bool:
        return self.signalled or self.loop.exiting or self.cells[C_STOP] != 0


class CoreLoop(ControlLoop):
    def __init__(self, cfg: DaemonConfig, *, views: dict, valves: ValveBus,
                 controller: Controller, estimator: ConfigurationEstimator, blank,
                 ppid: int | None, companion_timeout_s: float = COMPANION_TIMEOUT_S,
                 fast: bool | None = None) -> None:
        self.fast_cycle: FastCycle | None = None  # set last: the loop's state must exist
        self._fast_made = False  # this tick's cycle was made by the fast cycle
        self.out = MsgRing(views, "out")
        self.cmd = MsgRing(views, "cmd")
        self.shm_mocap = ShmMocapSource(views, controller.n + 1)  # its torn reads: status cell
        super().__init__(cfg, valves=valves, mocap_source=self.shm_mocap,
                         controller=controller, estimator=estimator,
                         recorder=CoreRecorder(RecordRing(views, "rec", blank), self.out))
        self.status = views["status"]
        self.companion = views["companion"]
        self.valve_cells = views["valve"]
        self.tables = views["traj"]
        self.e2e_ns, self.rx_to_can_ns = views["e2e"], views["rx_to_can"]
        self.e2e_src_ns = views["e2e_src"]
        self.tele_shm = Seqlock(views, "tele", TELE_FIELDS)
        self._scal = np.zeros(N_TELE)
        self.ppid = ppid
        self.companion_timeout_ns = int(companion_timeout_s * 1e9)
        self.companion_lost = False
        self.companion_dead = False
        self.exiting = False
        self._exit_at = -1
        self.gc_every = 0
        self._queued_slot = -1
        self._stage_record(blank)
        self.status[S_PID] = os.getpid()
        self.status[S_STARTED] = self.started_ns
        self.status[S_CTRL] = CONTROLLER_CODES[self.controller_name]
        self.fast_note = "ordinary cycles: in Python (loop.compiled_cycle = false)"
        if cfg.loop.compiled_cycle if fast is None else fast:
            try:
                self.fast_cycle = FastCycle(self)
                self._fc_call, self._fc_at = self.fast_cycle.call, self.fast_cycle.address
                self.fast_note = "ordinary cycles: compiled (fast_cycle.c)"
            except ValueError as e:
                self.fast_note = f"ordinary cycles: in Python ({e})"

    # -- the ordinary cycle in C (fast_cycle.py) -----------------------------------------------
    def cycle_once(self, now_ns: int) -> None:
        fc = self.fast_cycle
        fresh = False  # a new mocap frame went to the estimator outside the loop's own read
        if fc is not None:
            if self.requests.empty():
                try:
                    rc = self._fc_call(self._fc_at, now_ns, self.wall_clock(), self.cycle)
                    if rc == FC_DONE:  # the usual cycle: nothing more to do here
                        self._fast_made = True
                        return
                    if rc & FC_ANSWERED:
                        fresh = fc.answered
                except Exception as e:  # as in the loop's own cycle: fault, vented setpoints
                    fc.pull(self)
                    self._fast_made = False
                    self.fault(Fault.EXCEPTION, f"unexpected {type(e).__name__} in the loop: {e}")
                    self.valves.write(self.zero)
                    return
                if rc & FC_DONE:
                    self._fast_made = True
                    if rc & ~(FC_DONE | FC_ANSWERED | FC_CHANGED):
                        self._fast_bits(fc, rc)
                    if fresh:
                        self._answered(*fresh)
                    return
            fc.pull(self)
        self._fast_made = False
        super().cycle_once(now_ns)
        if fresh and not self._fresh:  # the frame taken above was not new to the loop's read
            self._answered(*fresh)

    def _fast_bits(self, fc: FastCycle, rc: int) -> None:
        """What a fast cycle left the loop to report: counters, faults, the tracking count."""
        try:
            if rc & FC_TX_FAILED:
                fc.tx.count_failures()
            if rc & FC_NONFINITE:  # it sent nothing: vent as the loop's own cycle does
                self.fault(Fault.NON_FINITE, "the controller produced a non-finite output")
                fc.pull(self)
                self._fast_made = False
                self.valves.write(self.zero)
            if rc & FC_TRACK_BAD:
                self._check_tracking(float(self._step.worst[0]))
                fc.c.tracking_bad = self.tracking_bad
            if rc & FC_TRACK_RESET:
                self.tracking_bad = 0
        except Exception as e:
            self.fault(Fault.EXCEPTION, f"unexpected {type(e).__name__} in the loop: {e}")

    def transition(self, dst: State, why: str, now_ns: int | None = None) -> None:
        super().transition(dst, why, now_ns)
        fc = self.fast_cycle
        if fc is not None:  # no fast cycle on the old state: this tick's push brings the new one
            fc.c.ok = 0
            self._fast_made = False

    # -- the cycle record: computed in place, published by one copy ---------------------------
    def _stage_record(self, blank) -> None:
        """The loop's q, dq, x_w, xd_w and mocap pose are views of one staging record, so the
        cycle writes them where the recording wants them; `_record` adds the rest."""
        self._stage = np.array(blank)  # 0-d, the ring's dtype
        st = self._stage
        self.q, self.dq = st["q"], st["qd"]
        self.x_w, self.xd_w = st["x"], st["x_d"]
        self.x_w[:] = np.nan
        self.xd_w[:] = np.nan
        self.mocap.pos = st["body_position"]
        self._bind_buffers()
        self._r = {name: st[name] for name in (
            "t_mono_ns", "cycle", "wake_latency_ns", "work_ns", "overrun_count",
            "body_quat_xyzw", "pressure_cmd_bar", "pressure_meas_bar", "a_hat", "b_hat", "s",
            "fault_mask", "controller", "state") if name in st.dtype.names}
        # The task-space AC's adapted preview [s], where both the record and the controller
        # have one (test fakes may not): resolved once, not looked up every cycle.
        h = getattr(self.controller, "h", None)
        self._preview = (st["preview_s"], h) if "preview_s" in st.dtype.names and h is not None \
            else None

    def _record(self, now_ns: int, wake_ns: int, work_ns: int, p: np.ndarray) -> None:
        r = self._r
        r["t_mono_ns"][()] = now_ns
        r["cycle"][()] = self.cycle
        r["wake_latency_ns"][()] = wake_ns
        r["work_ns"][()] = work_ns
        r["overrun_count"][()] = self.overruns
        quat, mq = r["body_quat_xyzw"], self.mocap.quat
        quat[:, :3] = mq[:, 1:]
        quat[:, 3] = mq[:, 0]
        np.copyto(r["pressure_cmd_bar"], p)
        np.copyto(r["pressure_meas_bar"], self.valves.measured_bar)
        ctrl = self.controller
        np.copyto(r["a_hat"], ctrl.a_hat)
        np.copyto(r["b_hat"], ctrl.b_hat)
        np.copyto(r["s"], ctrl.s)
        r["fault_mask"][()] = int(self.faults)
        r["controller"][()] = CONTROLLER_CODES[self.controller_name]
        r["state"][()] = int(self.state)
        if self._preview is not None:
            self._preview[0][()] = self._preview[1][0]
        self.recorder.ring.put(self._stage)

    # -- mailbox ------------------------------------------------------------------------------
    def _post(self, item: tuple) -> None:
        self.out.put(pickle.dumps(item))

    def _apply_requests(self, now_ns: int) -> None:
        if self.requests.empty() and not self.cmd.pending():
            return  # the usual cycle: one test each, no loop entered
        super()._apply_requests(now_ns)
        for _ in range(4):
            msg = self.cmd.get()
            if msg is None:
                return
            rid = -1
            try:
                rid, env = pickle.loads(msg)
                slot = -1
                if env.op[0] == "run_slot":
                    env, slot = self._table(env)
                reply = apply_envelope(self, now_ns, env)
                if slot >= 0 and reply.ok:
                    if self.queued is not None and "queued_after" in reply.data:
                        self._queued_slot = slot  # in use from now on, running at the swap
                        index = int(self.status[S_RUNS]) + 1
                    else:
                        self.status[S_SLOT] = slot
                        self.status[S_RUNS] += 1
                        index = int(self.status[S_RUNS])
                    reply.data[RUN_INDEX] = index  # the companion names the run by it
            except Exception as e:  # a bad message must not take the loop down
                reply = Reply(False, f"internal error: {type(e).__name__}: {e}")
            # The status a client asks for right after this reply must show its effect.
            self._publish_state()
            self._post(("reply", rid, reply))

    def _table(self, env: Envelope) -> tuple[Envelope, int]:
        """("run_slot", slot, rows, dt, name, path_start_s, frame, data) -> ("run", view...)."""
        _, slot, rows, dt, name, path_start, frame, data = env.op
        traj = Trajectory.from_table(name, dt, self.tables[slot, :rows], path_start, frame)
        return replace(env, op=("run", traj, name, data)), slot

    # -- outputs ------------------------------------------------------------------------------
    def _snapshot(self, now_ns: int, p: np.ndarray) -> None:
        sc = self._scal
        sc[T_T] = now_ns * 1e-9
        d = self.x_w - self.xd_w
        sc[T_ERR] = float(np.sqrt(d @ d))
        sc[T_WAKE_US] = self.window_wake_max_ns * 1e-3
        sc[T_WORK_US] = self.window_work_max_ns * 1e-3
        sc[T_WINDOW] = self.window_cycles
        sc[T_TRAJ_T] = (now_ns - self.t0_ns) * 1e-9 if self.trajectory is not None else np.nan
        sc[T_CYCLE] = self.cycle
        sc[T_OVERRUNS] = self.overruns
        sc[T_STATE] = int(self.state)
        sc[T_CTRL] = CONTROLLER_CODES[self.controller_name]
        sc[T_FAULTS] = int(self.faults)
        e2e = self.window_mocap_to_can_ns
        sc[T_MOCAP_MS] = e2e * 1e-6 if e2e >= 0 else np.nan
        self.tele_shm.write((sc, self.x_w, self.xd_w, self.q, p, self.valves.measured_bar))
        self._new_window()

    def _publish_state(self) -> None:
        """What commands change: state, faults, controller, whether a trajectory runs."""
        st = self.status
        st[S_STATE] = int(self.state)
        st[S_FAULTS] = int(self.faults)
        st[S_CTRL] = CONTROLLER_CODES[self.controller_name]
        st[S_TRAJ] = self.trajectory is not None
        st[S_QUEUED] = self.queued is not None

    def _handed_over(self) -> None:
        st = self.status
        st[S_SLOT] = self._queued_slot
        st[S_RUNS] += 1
        self._publish_state()

    def publish_status(self, beat_ns: int, counters: bool = True) -> None:
        if counters:  # before the cycle cell: a reader that sees cycle k sees these of k or later
            if self.fast_cycle is not None:
                self.fast_cycle.pull(self)  # the frames it sent, counted
            cells, values = self.valve_cells, self.valves.counters
            for i, name in enumerate(COUNTER_NAMES):  # the cells' order; a bus may count fewer
                cells[i] = values.get(name, 0)
        self._publish_state()
        st = self.status
        st[S_CYCLE] = self.cycle
        st[S_OVERRUNS] = self.overruns
        st[S_E2E] = self.e2e_count
        st[S_TORN] = self.shm_mocap.torn
        if self.fast_cycle is not None:
            st[S_FAST] = self.fast_cycle.cycles
        st[S_BEAT] = beat_ns

    def tick(self, now: int, wake: int) -> int:
        end = super().tick(now, wake)
        self._watch_companion(end)
        # The transport counters (two dozen) at the telemetry rate, from the first cycle on.
        self.publish_status(end, counters=self.cycle % self.tele_every == 1)
        if self.gc_every and self.cycle % self.gc_every == 0:
            gc.collect(0)
        if self.fast_cycle is not None and not self._fast_made:
            self.fast_cycle.push(self)  # the state of the cycle the loop made itself
        return end

    def _watch_companion(self, now_ns: int) -> None:
        if self.companion_dead:
            if self.cycle >= self._exit_at:
                self.exiting = True
            return
        dead = self.ppid is not None and os.getppid() != self.ppid
        beat = int(self.companion[C_BEAT])
        late = beat != 0 and now_ns - beat > self.companion_timeout_ns
        if not (dead or late):
            self.companion_lost = False  # beating again: a later silence is news again
            return
        if self.companion_lost and not dead:
            return
        self.companion_lost = True
        if dead:
            self.companion_dead = True
            self._exit_at = self.cycle + EXIT_AFTER_CYCLES
            why = "the companion process died"
        else:
            why = f"the companion process has not answered for {(now_ns - beat) * 1e-9:.3f} s"
        self.status[S_LOST_CYCLE] = self.cycle
        self.fault(Fault.COMPANION_LOST, f"{why} (limit {self.companion_timeout_ns * 1e-9} s)"
                                         ": venting")

    def vent(self) -> None:
        if self.companion_dead:  # the node's watchdog, as for a dead daemon (module docstring)
            return
        if self.fast_cycle is not None:
            self.fast_cycle.pull(self)
            self._fast_made = False
        super().vent()


def _wait(conn, timeout_s: float):
    if not conn.poll(timeout_s):
        raise TimeoutError(f"no message within {timeout_s} s")
    return conn.recv()


def core_main(cfg: DaemonConfig, conn, in_thread: bool = False, can_bus=None) -> int:
    """The core's life: build, hand over the sizes, attach, wait for "go", run, report."""
    stop_box: list[_Stop] = []
    early: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        if stop_box:
            stop_box[0].signalled = True
        else:
            early.append(signum)

    if not in_thread:
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    try:
        controller, estimator, valves = build_parts(cfg, can_bus)
    except Exception as e:
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return 1
    seg = None
    try:
        lim = cfg.limits
        rows = int(lim.trajectory_duration_max_s / TABLE_DT_S) + TABLE_MARGIN_ROWS
        shape = CoreShape(controller.n, controller.n_chambers, controller.r, rows,
                          max(RECORD_RING_MIN, cfg.recording.queue_len))
        conn.send(("shape", shape))
        msg = conn.recv()
        if msg[0] != "segment":
            return 0
        seg = Segment(build_layout(shape), msg[1])
        blank = blank_record(shape.cycle_layout())[()]
        loop = CoreLoop(cfg, views=seg.v, valves=valves, controller=controller,
                        estimator=estimator, blank=blank,
                        ppid=None if in_thread else os.getppid())
        stop = _Stop(loop, seg.v["companion"])
        stop_box.append(stop)
        stop.signalled = bool(early)
        conn.send(("ready", os.getpid()))
        if conn.recv()[0] != "go":
            return 0
        lc = cfg.loop
        notes = [f"CAN frames: {valves.frame_io_note}", loop.fast_note,
                 *apply_realtime(sched_fifo=lc.sched_fifo, priority=lc.priority, cpu=lc.cpu,
                                 mlockall=lc.mlockall)]
        conn.send(("rt", notes))
        if lc.freeze_gc:
            gc.collect()
            gc.freeze()  # start-up objects leave the collector's view
            gc.disable()
            if not in_thread:  # in a thread, the companion's telemetry thread collects
                loop.gc_every = max(1, int(GC_EVERY_S * lc.rate_hz))
        try:
            loop.run(stop, make_sleeper(lc.idle, loop.period_ns))
        finally:
            if lc.freeze_gc:
                gc.enable()
            loop.publish_status(time.monotonic_ns())
            loop.status[S_CPU_PPM] = int(loop.cpu_share * 1e6)
            loop.status[S_DONE] = 1
        return 0
    except (EOFError, OSError, BrokenPipeError):  # the companion went away during start-up
        return 1
    finally:
        try:
            valves.close()
        finally:
            if seg is not None:
                seg.close()


PR_SET_NAME = 15
CORE_COMM = b"softarmd-core"  # what ps, top and /proc/PID/comm show for the core


def process_entry(cfg: DaemonConfig, conn) -> None:
    """Target of the spawned core process."""
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").prctl(
            PR_SET_NAME, ctypes.c_char_p(CORE_COMM), 0, 0, 0)
    except (OSError, AttributeError):
        pass
    os._exit(core_main(cfg, conn))
