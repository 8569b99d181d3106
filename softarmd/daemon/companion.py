"""The companion's side of the real-time core: start it, feed it, drain it, watch it.

`CoreLink` spawns the core (`softarmd.daemon.core`; a thread instead for python-can's
in-process `virtual` bus), lays out the shared segment from the sizes the core sends, and runs
one service thread that beats the companion's heartbeat, collects replies and events, drains
cycle records into the MCAP recorder and notices a core that died. `CoreProxy` is what the
command handler, the telemetry thread and tests see in place of the loop: the same attribute
names, read from the status cells and the telemetry block, and `submit_envelope` for commands.
`SharedMocapSubscriber` writes every accepted pose into the mocap seqlock.
"""

from __future__ import annotations

import itertools
import logging
import math
import multiprocessing
import pickle
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import replace

import numpy as np

from drivers.valve_driver import COUNTER_NAMES
from softarmd.daemon import core as c
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.faults import Fault, fault_names
from softarmd.daemon.loop import CONTROLLER_NAMES
from softarmd.daemon.ops import Envelope
from softarmd.daemon.shm import MsgRing, RecordRing, Segment, Seqlock
from softarmd.daemon.states import State
from softarmd.estimate.rotations import matrix_from_quat
from softarmd.wire.commands import Reply
from softarmd.wire.mocap import MocapSubscriber

log = logging.getLogger("softarmd")
SERVICE_PERIOD_S = 0.005  # replies wait at most this; in thread mode it shares the GIL
RECORD_DRAIN_S = 0.01
ALIVE_CHECK_S = 0.02
CORE_STALL_S = 0.5  # no systemd watchdog ping while the core's last cycle is older
NOT_RUNNING = "the real-time core is not running"


class CoreStartError(RuntimeError):
    """The core could not be built (CAN interface, compiled controller) or did not start."""


def in_process_bus(cfg: DaemonConfig) -> bool:
    """python-can's `virtual` bus connects buses of one process only: the core must be a
    thread there, or it could not reach an in-process plant."""
    return cfg.can.interface == "virtual"


class SharedMocapSubscriber(MocapSubscriber):
    """The subscriber, plus a seqlock write of every body's latest pose after each sample it
    accepted (a frame sample: one write for all its bodies)."""

    def __init__(self, session, keys, *, n_bodies: int, **kw) -> None:
        nb = n_bodies
        self._bufs = (np.zeros((nb, 3)), np.zeros((nb, 4)), np.zeros(nb, np.int64),
                      np.zeros(nb, np.int64), np.zeros(nb, np.int64))
        self._pub_lock = threading.Lock()  # Zenoh callbacks may run in several threads
        self.seqlock: Seqlock | None = None  # attached once the segment exists
        super().__init__(session, keys, **kw)

    def _stored(self) -> None:
        self.publish()

    def publish(self) -> None:
        lock = self.seqlock
        if lock is None:
            return
        b = self._bufs
        with self._pub_lock:
            self.read_into(b[0], b[1], b[2], b[3], out_rx_mono_ns=b[4])
            lock.write(b)


class CoreLink:
    def __init__(self, cfg: DaemonConfig, *, in_thread: bool | None = None,
                 start_timeout_s: float = c.START_TIMEOUT_S) -> None:
        self.cfg = cfg
        self.in_thread = in_process_bus(cfg) if in_thread is None else in_thread
        self.proc = self.thread = None
        self.seg: Segment | None = None
        self.rt_notes: list[str] = []
        self.core_dead = False
        self.exit_description = ""
        self.events: deque[tuple[int, str, str, dict]] = deque(maxlen=4096)
        self.on_event = None  # (kind, message, data) -> None: the recorder's event()
        self.record_sink = None  # cycle record (np.void view) -> None
        self._futures: dict[int, Future] = {}
        self._ids = itertools.count(1)
        self._put_lock = threading.Lock()
        self._stop_service = threading.Event()
        self._stopping = False
        self._went = False
        self._service_thread: threading.Thread | None = None
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        if self.in_thread:
            self.thread = threading.Thread(target=c.core_main, args=(cfg, child, True),
                                           name="softarmd-core", daemon=True)
            self.thread.start()
        else:
            self.proc = ctx.Process(target=c.process_entry, args=(cfg, child),
                                    name="softarmd-core", daemon=True)
            self.proc.start()
            child.close()
        try:
            msg = self._recv(start_timeout_s)
            if msg[0] == "error":
                raise CoreStartError(msg[1])
            self.shape: c.CoreShape = msg[1]
            self.seg = Segment(c.build_layout(self.shape))
            self.conn.send(("segment", self.seg.name))
            msg = self._recv(start_timeout_s)
            self.pid = int(msg[1])
            self.seg.unlink()  # both sides mapped it: nothing to leak from here on
        except BaseException:
            self.close()
            raise
        v = self.seg.v
        self.status, self.companion = v["status"], v["companion"]
        self.valve_cells, self.tables, self.e2e = v["valve"], v["traj"], v["e2e"]
        self.rx_to_can, self.e2e_src = v["rx_to_can"], v["e2e_src"]
        self.cmd, self.out = MsgRing(v, "cmd"), MsgRing(v, "out")
        self.records = RecordRing(v, "rec")
        self.tele = Seqlock(v, "tele", c.TELE_FIELDS)
        self.mocap = Seqlock(v, "mocap", c.MOCAP_FIELDS)
        s = self.shape
        self._tele_bufs = (np.zeros(c.N_TELE), np.full(3, np.nan), np.full(3, np.nan),
                           np.zeros(2 * s.n), np.zeros(s.n_chambers), np.zeros(s.n_chambers))

    def _recv(self, timeout_s: float):
        try:
            if not self.conn.poll(timeout_s):
                raise CoreStartError(f"the real-time core did not start within {timeout_s} s")
            return self.conn.recv()
        except (EOFError, OSError):
            raise CoreStartError(f"the real-time core exited during start-up "
                                 f"({self._describe_exit()})") from None

    def _describe_exit(self) -> str:
        if self.proc is None:
            return "thread ended"
        self.proc.join(1.0)
        code = self.proc.exitcode
        if code is None:
            return "still running"
        return f"signal {-code}" if code < 0 else f"exit code {code}"

    # -- running --------------------------------------------------------------------------
    def start(self) -> None:
        """Beat, then tell the core to run; returns once it has run a cycle (or 10 s)."""
        self.companion[c.C_BEAT] = time.monotonic_ns()
        self._service_thread = threading.Thread(target=self._service, name="softarmd-core-link",
                                                daemon=True)
        self._service_thread.start()
        self._went = True
        self.conn.send(("go",))
        try:
            msg = self._recv(10.0)
            if msg[0] == "rt":
                self.rt_notes = list(msg[1])
        except CoreStartError as e:
            log.error("%s", e)
        t_end = time.monotonic() + 10.0
        while self.status[c.S_CYCLE] == 0 and time.monotonic() < t_end and self.alive():
            time.sleep(0.005)

    def alive(self) -> bool:
        if self.proc is not None:
            return self.proc.is_alive()
        return self.thread is not None and self.thread.is_alive()

    def submit(self, env: Envelope) -> Future:
        fut: Future = Future()
        if self.core_dead or self._stopping:
            fut.set_result(Reply(False, NOT_RUNNING))
            return fut
        if env.op[0] == "run":
            env, refusal = self._stage_table(env)
            if refusal:
                fut.set_result(Reply(False, refusal))
                return fut
        with self._put_lock:
            rid = next(self._ids)
            self._futures[rid] = fut
            if not self.cmd.put(pickle.dumps((rid, env))):
                self._futures.pop(rid, None)
                fut.set_result(Reply(False, "the real-time core's mailbox is full or the "
                                            "command too large; nothing was done"))
        return fut

    def _stage_table(self, env: Envelope) -> tuple[Envelope, str]:
        """Write the finished table into the slot the core is not using; the message names it."""
        traj, name, data = env.op[1:]
        rows = len(traj.table)
        if rows > self.shape.rows_max:
            return env, (f"the trajectory has {rows} rows, more than the core's table holds "
                         f"({self.shape.rows_max})")
        slot = 1 - int(self.status[c.S_SLOT])
        self.tables[slot, :rows] = traj.table
        op = ("run_slot", slot, rows, traj.dt, name, traj.path_start_s, traj.frame, data)
        return replace(env, op=op), ""

    def _service(self) -> None:
        next_rec = next_alive = 0.0
        while not self._stop_service.is_set():
            self.companion[c.C_BEAT] = time.monotonic_ns()
            self.drain_out()
            now = time.monotonic()
            if now >= next_rec:
                next_rec = now + RECORD_DRAIN_S
                self.drain_records()
            if now >= next_alive:
                next_alive = now + ALIVE_CHECK_S
                if not self.alive() and not self._stopping and not self.core_dead:
                    self.drain_out()
                    self._core_died()
            time.sleep(SERVICE_PERIOD_S)

    def drain_out(self) -> None:
        while (msg := self.out.get()) is not None:
            try:
                item = pickle.loads(msg)
            except Exception as e:
                log.debug("undecodable message from the core: %s", e)
                continue
            if item[0] == "reply":
                fut = self._futures.pop(item[1], None)
                if fut is not None and not fut.done():
                    fut.set_result(item[2])
            elif item[0] == "event":
                self._event(*item[1:])

    def _event(self, t_ns: int, kind: str, message: str, data: dict) -> None:
        self.events.append((t_ns, kind, message, data))
        if self.on_event is not None:
            try:
                self.on_event(kind, message, data)
            except Exception as e:  # a broken recorder must not stop the reports
                log.debug("event recording failed: %s", e)

    def drain_records(self) -> None:
        sink = self.record_sink
        if sink is None:
            self.records.tail[0] = self.records.head[0]  # not recording: discard
            return
        self.records.drain(sink)

    def _core_died(self) -> None:
        self.exit_description = self._describe_exit()
        why = (f"the real-time core died ({self.exit_description}); the valve node vents on "
               "its own watchdog")
        st = State(int(self.status[c.S_STATE]))
        faults = fault_names(int(self.status[c.S_FAULTS]) | Fault.CORE_DEAD)
        now = time.monotonic_ns()
        self._event(now, "fault", why, {"fault": ["CORE_DEAD"]})
        if st != State.FAULT:
            self._event(now, "state", f"{st.name} -> FAULT: {why}",
                        {"from": st.name, "to": "FAULT", "why": why, "faults": faults})
        self.core_dead = True  # after the events: whoever sees FAULT also finds why
        for rid in list(self._futures):
            fut = self._futures.pop(rid, None)
            if fut is not None and not fut.done():
                fut.set_result(Reply(False, NOT_RUNNING))

    def read_tele(self) -> tuple[np.ndarray, ...] | None:
        """A consistent copy of the telemetry block in fresh arrays (several companion
        threads read it: telemetry, status replies, run planning), or None."""
        b = tuple(np.empty_like(a) for a in self._tele_bufs)
        return b if self.tele.read_into(b) > 0 else None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the core to vent and stop, wait for it, then drain what it left."""
        self._stopping = True
        if self.seg is not None:
            self.companion[c.C_STOP] = 1
        if not self._went:  # still waiting for "go" on its pipe
            try:
                self.conn.send(("stop",))
            except OSError:
                pass
        if self.proc is not None:
            self.proc.join(timeout_s)
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join(2.0)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(2.0)
        elif self.thread is not None:
            self.thread.join(timeout_s)
        self._stop_service.set()
        if self._service_thread is not None:
            self._service_thread.join(2.0)
        if self.seg is not None:
            self.drain_out()
            self.drain_records()

    def close(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            if self.seg is not None:
                self.companion[c.C_STOP] = 1
            try:
                self.conn.send(("stop",))
            except OSError:
                pass
            self.proc.join(5.0)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(2.0)
        elif self.thread is not None and self.thread.is_alive():
            try:
                self.conn.send(("stop",))
            except OSError:
                pass
            self.thread.join(5.0)
        self.conn.close()
        if self.seg is not None:
            self.seg.close()
            self.seg = None


class _Gains:
    def __init__(self, gains, id_gains) -> None:
        self.gains, self.id_gains = gains, id_gains


class CoreProxy:
    """The loop as the companion sees it (CommandHandler, TelemetryThread, tests)."""

    def __init__(self, cfg: DaemonConfig, link: CoreLink, mocap: MocapSubscriber) -> None:
        self.cfg = cfg
        self.link = link
        self.events = link.events
        gains, id_gains = cfg.controller_gains()
        self.controller = _Gains(gains, id_gains)
        self._mocap = mocap
        b2w = cfg.arm.base_to_world
        self.R_wb = matrix_from_quat(np.asarray(b2w.quaternion_wxyz, float))
        self.p_wb = np.asarray(b2w.position, float)
        self.tele_lock = threading.Lock()  # the telemetry thread's habit; the block is a seqlock
        self._traj_token: object | None = None
        self._runs_seen = -1
        # Accepted runs by the core's run counter while they run: (name, end point, world).
        self._runs: dict[int, tuple[str, np.ndarray]] = {}

    # -- state, as the status cells say it ----------------------------------------------------
    @property
    def state(self) -> State:
        if self.link.core_dead:
            return State.FAULT
        return State(int(self.link.status[c.S_STATE]))

    @property
    def faults(self) -> Fault:
        f = Fault(int(self.link.status[c.S_FAULTS]))
        return f | Fault.CORE_DEAD if self.link.core_dead else f

    @property
    def cycle(self) -> int:
        return int(self.link.status[c.S_CYCLE])

    @property
    def overruns(self) -> int:
        return int(self.link.status[c.S_OVERRUNS])

    @property
    def controller_name(self) -> str:
        return CONTROLLER_NAMES[int(self.link.status[c.S_CTRL])]

    @property
    def started_ns(self) -> int:
        return int(self.link.status[c.S_STARTED])

    @property
    def trajectory(self) -> object | None:
        """A token per accepted run while one is active (its identity keys the status cache)."""
        if self.link.core_dead or not self.link.status[c.S_TRAJ]:
            return None
        runs = int(self.link.status[c.S_RUNS])
        if runs != self._runs_seen:
            self._runs_seen, self._traj_token = runs, object()
        return self._traj_token

    @property
    def trajectory_name(self) -> str | None:
        run = self._runs.get(int(self.link.status[c.S_RUNS]))
        return run[0] if run is not None and self.trajectory is not None else None

    @property
    def queued_name(self) -> str | None:
        if self.link.core_dead or not self.link.status[c.S_QUEUED]:
            return None
        run = self._runs.get(int(self.link.status[c.S_RUNS]) + 1)
        return run[0] if run is not None else None

    @property
    def trajectory_end_w(self) -> np.ndarray | None:
        """Where the running trajectory ends (world frame): a queued run starts there."""
        run = self._runs.get(int(self.link.status[c.S_RUNS]))
        return run[1] if run is not None and self.trajectory is not None else None

    @property
    def x_w(self) -> np.ndarray:
        t = self.link.read_tele()
        return t[1].copy() if t is not None else np.full(3, np.nan)

    @property
    def tele(self) -> dict:
        """The loop's telemetry snapshot, built here (off the core) from the block."""
        t = self.link.read_tele()
        if t is None:
            return {}
        sc, x, xd, q, p, pm = t
        err = float(sc[c.T_ERR])
        traj_t = float(sc[c.T_TRAJ_T])
        e2e = float(sc[c.T_MOCAP_MS])
        active = math.isfinite(traj_t)
        return {
            "t": float(sc[c.T_T]), "state": State(int(sc[c.T_STATE])).name,
            "controller": CONTROLLER_NAMES[int(sc[c.T_CTRL])],
            "tip_error_m": err if math.isfinite(err) else None,
            "x": x.tolist(), "x_d": xd.tolist(), "q": q.tolist(),
            "p_cmd_bar": p.tolist(), "p_meas_bar": pm.tolist(),
            "wake_latency_us": float(sc[c.T_WAKE_US]), "work_time_us": float(sc[c.T_WORK_US]),
            "mocap_to_can_ms": e2e if math.isfinite(e2e) else None,
            "window_cycles": int(sc[c.T_WINDOW]), "overruns": int(sc[c.T_OVERRUNS]),
            "faults": fault_names(int(sc[c.T_FAULTS])), "cycle": int(sc[c.T_CYCLE]),
            "trajectory": self.trajectory_name if active else None,
            "trajectory_t": traj_t if active else None,
        }

    def interface_counters(self) -> dict[str, dict[str, int]]:
        """ControlLoop.interface_counters, from here: the core's valve counters (its cells)
        and the rejections of the subscriber this process runs."""
        return {"valve_counters": dict(zip(COUNTER_NAMES, self.link.valve_cells.tolist(),
                                           strict=True)),
                "mocap_rejected": dict(self._mocap.decoder.rejected)}

    # -- commands -----------------------------------------------------------------------------
    def submit_envelope(self, env: Envelope) -> Future:
        op = env.op
        inner = self.link.submit(env)
        if op[0] not in ("set_gains", "run"):
            return inner
        outer: Future = Future()  # resolved after this side's copy is updated

        def done(f: Future) -> None:
            self._applied(op, f.result())
            outer.set_result(f.result())

        inner.add_done_callback(done)
        return outer

    def _applied(self, op: tuple, reply: Reply) -> None:
        if not reply.ok:
            return
        if op[0] == "set_gains":
            self.controller.gains, self.controller.id_gains = op[1], op[2]
            return
        index = reply.data.pop(c.RUN_INDEX)
        traj = op[1]
        self._runs[index] = (op[2], self.R_wb @ traj.x[-1] + self.p_wb)
        for old in [k for k in self._runs if k < index - 2]:
            del self._runs[old]

    # -- liveness, for the systemd watchdog and the bench ---------------------------------------
    def watchdog_ok(self) -> bool:
        beat = int(self.link.status[c.S_BEAT])
        return (not self.link.core_dead and beat > 0
                and time.monotonic_ns() - beat < CORE_STALL_S * 1e9)

    @property
    def e2e_count(self) -> int:
        return int(self.link.status[c.S_E2E])

    @property
    def e2e_ns(self) -> np.ndarray:
        return self.link.e2e

    @property
    def rx_to_can_ns(self) -> np.ndarray:
        return self.link.rx_to_can

    @property
    def e2e_src_ns(self) -> np.ndarray:
        return self.link.e2e_src

    @property
    def cpu_share(self) -> float:
        return int(self.link.status[c.S_CPU_PPM]) * 1e-6

    @property
    def fast_cycles(self) -> int:
        """Cycles the core made in C (softarmd/daemon/fast_cycle.py)."""
        return int(self.link.status[c.S_FAST])
