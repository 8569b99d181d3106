"""VirtualPlant: the arm's hardware emulated on the real interfaces, in real time.

- CAN: the valve node (`sim_bus.valve_node.ValveNode`, docs/protocol.md: watchdog, venting,
  recovery, feedback at 100 Hz, heartbeat at 20 Hz) on the configured python-can bus;
- valves: the node's outputs drive `ValveBank` (dead time, first-order lag); the chamber
  pressures drive the arm and are what the node's feedback frames report;
- arm: the configured `plant` ("pcc": `ArmPlant`, one RK4 step per tick; "rod": `RodPlant`),
  with the true parameters (`true_params(payload)`), used only through the `Plant` protocol;
- mocap: `MocapModel` (rate, noise, latency, dropouts) captures base and segment tips in the
  world frame (base pose from the daemon's arm.base_to_world) and `MocapPublisher` puts them
  on Zenoh once their latency has elapsed, stamped with the CLOCK_REALTIME of the capture.

Timing: one thread steps on absolute CLOCK_MONOTONIC deadlines every `timing.step_s` (of the
plant's own clock, `timing.clock_ppm` off the host's); a late
wake runs every step that is due (catch-up; steps more than one period late count as
overruns) and beyond `timing.max_catchup_s` skips ahead (counted as a resync). Mocap keeps its
own schedule on the same clock. Fault commands from other threads are queued and applied by
the loop between two steps, so a step never sees half a fault; callers wait until applied.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import can
import numpy as np
import zenoh

from drivers import protocol
from drivers.bus_errors import CAN_ERR_BUSERROR, CAN_ERR_PROT
from drivers.protocol import NodeState, VentReason
from drivers.valve_driver import open_bus
from sim_bus.config import SimConfig, as_sim_config
from sim_bus.faults import (
    CanNoise,
    Clear,
    FaultCommand,
    FaultServer,
    MocapDropout,
    MocapFreeze,
    NodeSilence,
    Payload,
    Status,
)
from sim_bus.mocap_publisher import MocapPublisher
from sim_bus.plant import MocapModel, Plant, ValveBank, make_plant, true_params
from sim_bus.plant.mocap import MocapFrame
from sim_bus.valve_node import ValveNode
from softarmd.daemon.config import CanConfig, DaemonConfig, ZenohConfig
from softarmd.estimate.rotations import matrix_from_quat, quat_from_matrix
from softarmd.wire.commands import Reply
from softarmd.wire.keys import WireKeys
from softarmd.wire.session import open_session

_FAULT_TYPES = (MocapDropout, MocapFreeze, NodeSilence, CanNoise, Payload, Clear, Status)
_MAX_DISCARD = 4096  # frames thrown away per step by a silenced node (bounds the step)
PUBLICATIONS_KEPT = 1 << 17  # frames (18 min at 120 Hz)
_INJECT_QUEUE = 1024  # noise frames queued for the node's own receive path
_CPU_EVERY = 100  # steps between CPU-time samples of the loop thread


def open_can_bus(cfg: CanConfig) -> can.BusABC:
    """The bus named by the configuration (interface and channel only from there)."""
    return open_bus(cfg.interface, cfg.channel, cfg.bitrate)


def open_sim_session(cfg: ZenohConfig) -> zenoh.Session:
    """The plant's Zenoh session: explicit endpoints only (both lists replace the file's)."""
    return open_session(cfg.config, listen=list(cfg.listen), connect=list(cfg.connect),
                        mode=cfg.mode, overrides={"scouting/delay": 0})


class _NodeBus:
    """The valve node's view of the bus.

    Noise the plant puts on the bus is also queued here, because on a real bus every node
    sees every frame (python-can does not loop a bus's own frames back). While the node is
    silenced it receives nothing: frames are read and thrown away so none is stale later.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.silenced = False
        self.ignored_frames = 0
        self.injected: deque[can.Message] = deque(maxlen=_INJECT_QUEUE)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.silenced:
            self.injected.clear()
            for _ in range(_MAX_DISCARD):
                if self.bus.recv(0.0) is None:
                    break
                self.ignored_frames += 1
            return None
        if self.injected:
            return self.injected.popleft()
        return self.bus.recv(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)


@dataclass(frozen=True)
class NodeView:
    """The emulated valve node as the firmware sees itself."""

    state: NodeState
    vent_reason: VentReason
    faults: protocol.Fault
    setpoints_bar: np.ndarray
    silent: bool
    counters: dict[str, int]


@dataclass(frozen=True)
class PlantSnapshot:
    """One consistent copy of the plant state, taken between two steps."""

    t_s: float  # time since start() on the step clock (monotonic deadlines) [s]
    q: np.ndarray  # (2n,) bending vectors (u_i, v_i) [rad]
    dq: np.ndarray
    pressures_bar: np.ndarray  # chamber pressures (what feedback frames report)
    setpoints_bar: np.ndarray  # the node's outputs to the valves (0 while vented)
    payload_kg: float
    node_state: NodeState
    vent_reason: VentReason
    last_rx_t_s: float  # t_s of the last step in which the node received a frame (-1: none)


def _noise_frames(node_id: int) -> tuple[can.Message, list[can.Message]]:
    """An error frame and standard-ID frames nobody on the arm's bus owns (not the node's
    block), deterministic so runs repeat."""
    err = can.Message(is_error_frame=True, arbitration_id=CAN_ERR_PROT | CAN_ERR_BUSERROR,
                      dlc=protocol.FRAME_DLC, data=bytes(protocol.FRAME_DLC))
    block = range(protocol.base_id(node_id), protocol.base_id(node_id) + protocol.NODE_BLOCK_SIZE)
    junk = []
    for i, can_id in enumerate(range(0x011, 0x7F0, 0x3B)):
        if can_id in block:
            continue
        n = i % (protocol.FRAME_DLC + 1)
        junk.append(can.Message(arbitration_id=can_id, is_extended_id=False,
                                data=bytes((i * 37 + k) & 0xFF for k in range(n))))
    return err, junk


class VirtualPlant:
    """Valve node on CAN + valves + arm + mocap on Zenoh, stepped in real time by a thread.

    ``config`` is a SimConfig or the daemon's DaemonConfig (`SimConfig.from_daemon`).
    ``can_bus`` / ``zenoh_session`` given by the caller are used and left open on close();
    otherwise they are opened from the configuration and closed on close().
    Raises can.CanInitializationError or softarmd.wire.SessionError when a transport cannot
    be opened (nothing is left open then).
    """

    def __init__(self, config: SimConfig | DaemonConfig, *, can_bus: can.BusABC | None = None,
                 zenoh_session: zenoh.Session | None = None) -> None:
        cfg = as_sim_config(config)
        self.config = cfg
        self.nominal = cfg.arm.params()
        payload = cfg.true_payload_kg
        params = (true_params(payload, self.nominal) if cfg.mismatch
                  else replace(self.nominal, payload_mass=payload))
        self.params = params
        self.step_s = cfg.timing.step_s
        # One step of the plant's own clock on the host's (timing.clock_ppm); each integrates
        # step_s of arm time all the same.
        self._tick_ns = round(self.step_s * 1e9 * (1 + cfg.timing.clock_ppm * 1e-6))
        self._max_catchup_ns = round(cfg.timing.max_catchup_s * 1e9)
        self._command_timeout_s = cfg.timing.command_timeout_s
        # The PCC plant integrates one RK4 step per tick; the rod sub-steps on its own.
        self._plant: Plant = make_plant(cfg.plant, params,
                                        dt=self.step_s if cfg.plant == "pcc" else None)
        self._plant.set_payload(payload)
        self.n_chambers = params.n_chambers
        v = cfg.valves
        self._valves = ValveBank(self.n_chambers, tau_s=v.tau_s, dead_time_s=v.dead_time_s,
                                 dt=self.step_s, supply_bar=v.supply_bar)
        base = cfg.arm.base_to_world
        self.base_rotation = matrix_from_quat(np.array(base.quaternion_wxyz, float))
        self.base_position = np.array(base.position, float)
        self._mocap = MocapModel(cfg.mocap, self.base_rotation, self.base_position)
        self.keys = WireKeys(cfg.zenoh.prefix, self.nominal.n)
        self.bodies = self.keys.bodies

        # Fault state, written only by the loop thread (or by callers while it is not running).
        self._mocap_mask = np.ones(len(self.bodies), dtype=bool)
        self._dropped: frozenset[str] = frozenset()
        self._freeze_next = False
        self._last_frame: MocapFrame | None = None
        self._error_hz = self._unknown_hz = 0.0
        self._error_acc = self._unknown_acc = 0.0
        self._err_msg, self._junk = _noise_frames(cfg.can.node_id)
        self._junk_i = 0
        self._schedule = cfg.faults
        self._sched_i = 0

        # Loop bookkeeping.
        self._ticks = 0
        self._overruns = 0
        self._resyncs = 0
        self._skipped_steps = 0
        self._max_late_ns = 0
        self._captures = 0
        self._published = 0
        # Per published frame: its source stamp and the wall clock it was handed to the
        # publisher at (the daemon's end-to-end latency counts from there): the last ones.
        self._publications = np.zeros((PUBLICATIONS_KEPT, 2), dtype=np.int64)
        self._suppressed = 0
        self._publish_errors = 0
        self._noise_sent = 0
        self._noise_errors = 0
        self._cpu_ns = 0
        self._proc0_ns = 0
        self._t0_ns = 0
        self._t_end_ns: int | None = None
        self._last_rx = 0
        self._last_rx_t_s = -1.0
        self._last_state: NodeState | None = None
        self._transitions: deque[tuple[float, NodeState, VentReason]] = deque(maxlen=256)
        self.error: BaseException | None = None  # what stopped the loop, if not stop()

        # Snapshot for other threads (the lock guards copies only, never I/O).
        self._snap_lock = threading.Lock()
        nq = self._plant.nq
        self._snap_q, self._snap_dq = np.zeros(nq), np.zeros(nq)
        self._snap_p, self._snap_sp = np.zeros(self.n_chambers), np.zeros(self.n_chambers)
        self._snap_frames = self._plant.frames_base()
        self._snap_t_s = 0.0

        self._apply_lock = threading.Lock()
        self._pending: deque[tuple[FaultCommand, list[Any], threading.Event]] = deque()
        self._running = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

        self._owns_bus = can_bus is None
        self._owns_session = zenoh_session is None
        self._bus: can.BusABC | None = None
        self._session: zenoh.Session | None = None
        self._publisher: MocapPublisher | None = None
        self._server: FaultServer | None = None
        try:
            self._bus = open_can_bus(cfg.can) if can_bus is None else can_bus
            self._node_bus = _NodeBus(self._bus)
            self._node = ValveNode(self._node_bus, n_chambers=self.n_chambers,  # type: ignore[arg-type]
                                   node_id=cfg.can.node_id, limit_bar=cfg.node.limit_bar,
                                   watchdog_s=cfg.node.watchdog_s)
            # The node's state as of the last step, so a reader that sees a state change also
            # sees its entry in node_transitions() (the node object changes mid-step).
            self._snap_state, self._snap_reason = self._node.state, self._node.vent_reason
            self._session = open_sim_session(cfg.zenoh) if zenoh_session is None \
                else zenoh_session
            self._publisher = MocapPublisher(self._session, self.keys,
                                             frames=cfg.mocap.wire == "frame")
            self._server = FaultServer(self._session, cfg.zenoh.prefix, self._on_fault)
        except BaseException:
            self._close_transports()
            raise

    # ---- lifetime -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the real-time thread (once; a stopped plant is not restarted)."""
        if self._closed or self._stop.is_set():
            raise RuntimeError("VirtualPlant: stopped or closed plants cannot be restarted")
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="softarm-sim", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop stepping and vent the valves (chambers exhausted). Idempotent."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout_s)
        if t is None or not t.is_alive():
            self._vent()

    def close(self) -> None:
        """stop(), then close what this plant opened (bus, session). Idempotent."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        self._close_transports()

    def _close_transports(self) -> None:
        for obj in (self._server, self._publisher):
            if obj is not None:
                obj.close()
        self._server = self._publisher = None
        if self._session is not None and self._owns_session:
            try:
                self._session.close()
            except Exception:
                pass
        self._session = None
        if self._bus is not None and self._owns_bus:
            self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> VirtualPlant:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    # ---- fault injection ------------------------------------------------------------------

    def inject(self, cmd: FaultCommand) -> dict[str, Any]:
        """Apply a fault command between two steps; returns the fault state afterwards.

        Raises ValueError when the command does not fit this plant (unknown body) and
        TypeError for something that is not a fault command.
        """
        if not isinstance(cmd, _FAULT_TYPES):
            raise TypeError(f"expected a fault command from sim_bus.faults, got "
                            f"{type(cmd).__name__}")
        self._check_fits(cmd)
        if threading.current_thread() is self._thread:
            return self._apply(cmd)
        box: list[Any] = [None, None]
        done = threading.Event()
        with self._apply_lock:
            if not self._running:
                return self._apply(cmd)
            self._pending.append((cmd, box, done))
        if not done.wait(self._command_timeout_s):
            raise TimeoutError(f"{cmd.name}: the plant loop did not apply it within "
                               f"{self._command_timeout_s:g} s (timing.command_timeout_s)")
        if box[1] is not None:
            raise box[1]
        return box[0]

    def set_payload(self, kg: float) -> None:
        """True tip payload [kg], in [0, 1]; the daemon's model is not told."""
        self.inject(Payload(kg))

    def set_mocap_dropout(self, on: bool, bodies: Sequence[str] = ()) -> None:
        """Stop (on) or resume publishing `bodies` (default: all)."""
        self.inject(MocapDropout(on, tuple(bodies)))

    def set_mocap_frozen(self, on: bool) -> None:
        """Republish the last published pose with new timestamps while on."""
        self.inject(MocapFreeze(on))

    def set_node_silent(self, on: bool) -> None:
        """Valve node sends nothing and ignores every frame while on (its watchdog vents)."""
        self.inject(NodeSilence(on))

    def set_can_noise(self, error_frames_hz: float = 0.0, unknown_frames_hz: float = 0.0) -> None:
        """Error frames and frames on unknown IDs at these rates; 0 turns them off."""
        self.inject(CanNoise(error_frames_hz, unknown_frames_hz))

    def clear_faults(self) -> None:
        """End mocap dropout/freeze, node silence and CAN noise (the payload stays)."""
        self.inject(Clear())

    def _check_fits(self, cmd: FaultCommand) -> None:
        if isinstance(cmd, MocapDropout):
            for b in cmd.bodies:
                if b not in self.bodies:
                    raise ValueError(f"mocap_dropout.bodies: unknown body {b!r}; expected one "
                                     f"of {', '.join(self.bodies)}")

    def _on_fault(self, cmd: FaultCommand) -> Reply:
        try:
            data = self.inject(cmd)
        except (ValueError, TimeoutError) as e:
            return Reply(False, str(e))
        return Reply(True, "", self.status() if isinstance(cmd, Status) else data)

    def _apply(self, cmd: FaultCommand) -> dict[str, Any]:
        """Runs in the loop thread (or while it is not running)."""
        if isinstance(cmd, MocapDropout):
            names = cmd.bodies or self.bodies
            dropped = self._dropped | set(names) if cmd.on else self._dropped - set(names)
            self._dropped = frozenset(dropped)
            self._mocap_mask = np.array([b not in dropped for b in self.bodies])
        elif isinstance(cmd, MocapFreeze):
            self._freeze(cmd.on)
        elif isinstance(cmd, NodeSilence):
            self._node_bus.silenced = cmd.on
            self._node.silent = cmd.on
        elif isinstance(cmd, CanNoise):
            self._error_hz, self._unknown_hz = cmd.error_frames_hz, cmd.unknown_frames_hz
            self._error_acc = self._unknown_acc = 0.0
        elif isinstance(cmd, Payload):
            self._plant.set_payload(cmd.kg)
        elif isinstance(cmd, Clear):
            self._dropped = frozenset()
            self._mocap_mask = np.ones(len(self.bodies), dtype=bool)
            self._freeze(False)
            self._node_bus.silenced = self._node.silent = False
            self._error_hz = self._unknown_hz = 0.0
        return self.fault_state()

    def _freeze(self, on: bool) -> None:
        last = self._last_frame
        if on and last is not None:
            self._mocap.frozen = MocapFrame(0, 0, last.positions.copy(), last.quats_wxyz.copy())
            self._freeze_next = False
        else:
            self._mocap.frozen = None
            self._freeze_next = on  # nothing published yet: freeze on the first frame

    def fault_state(self) -> dict[str, Any]:
        """Active faults (JSON-ready)."""
        return {
            "mocap_dropout": sorted(self._dropped),
            "mocap_freeze": self._mocap.frozen is not None or self._freeze_next,
            "node_silence": self._node.silent,
            "can_noise": {"error_frames_hz": self._error_hz,
                          "unknown_frames_hz": self._unknown_hz},
            "payload_kg": self._plant.payload_kg,
        }

    def _apply_pending(self) -> None:
        with self._apply_lock:
            while self._pending:
                cmd, box, done = self._pending.popleft()
                try:
                    box[0] = self._apply(cmd)
                except Exception as e:  # reported to the caller, never kills the loop
                    box[1] = e
                done.set()

    # ---- the real-time loop ----------------------------------------------------------------

    def _run(self) -> None:
        step = self._tick_ns
        with self._apply_lock:
            self._running = True
        cpu0 = time.thread_time_ns()
        self._proc0_ns = time.process_time_ns()
        t0 = self._t0_ns = time.monotonic_ns()
        deadline = t0
        try:
            while not self._stop.is_set():
                now = time.monotonic_ns()
                if now < deadline:
                    time.sleep((deadline - now) * 1e-9)
                    continue
                late = now - deadline
                if late > self._max_late_ns:
                    self._max_late_ns = late
                if late > self._max_catchup_ns:  # suspended or starved: skip, do not replay
                    skip = late // step
                    deadline += skip * step
                    self._skipped_steps += skip
                    self._resyncs += 1
                while deadline <= now:
                    if now - deadline >= step:
                        self._overruns += 1
                    self._tick(deadline)
                    deadline += step
                    if self._ticks % _CPU_EVERY == 0:
                        self._cpu_ns = time.thread_time_ns() - cpu0
        except Exception as e:  # a broken plant must stop, vented, and say why
            self.error = e
        finally:
            self._cpu_ns = time.thread_time_ns() - cpu0
            self._t_end_ns = time.monotonic_ns()
            with self._apply_lock:
                self._running = False
            self._apply_pending()  # anyone still waiting gets an answer
            self._vent()

    def _tick(self, t_ns: int) -> None:
        # Time on the deadline clock, like every stamp the node and mocap make: after a
        # resync it includes the skipped interval (the arm itself did not move then).
        t_s = (t_ns - self._t0_ns) * 1e-9
        if self._pending:
            self._apply_pending()
        sched = self._schedule
        while self._sched_i < len(sched) and sched[self._sched_i].at_s <= t_s + 1e-12:
            self._apply(sched[self._sched_i].fault)
            self._sched_i += 1
        if self._error_hz or self._unknown_hz:
            self._emit_noise()
        # A capture at t_ns sees the arm as it is at t_ns, where the last step left it (not
        # after this tick's step, which integrates the interval that follows). This thread is
        # the snapshot's only writer: it reads it without the lock.
        mocap = self._mocap
        if mocap.due(t_ns):
            self._captures += 1
            mocap.capture(t_ns, self._snap_frames)
        node = self._node
        node.step(t_ns)
        p = self._valves.step(node.setpoints_bar)
        self._plant.step(p, self.step_s)
        frames = self._plant.frames_base()
        node.send_feedback(p, t_ns)
        # Published last, right before this thread sleeps: its Zenoh and CAN threads run at
        # its priority (the publication log has the instant). It yields to them after each
        # publication: a loop catching up after a stall sleeps only once it has, and without
        # the yield its frames waited for that (mocap gaps of 40+ ms on a loaded 2-CPU host,
        # where a mocap system keeps publishing).
        for frame in mocap.deliver(t_ns):
            self._publish(frame)
        self._ticks += 1
        rx = node.counters["rx_frames"]
        if rx != self._last_rx:
            self._last_rx = rx
            self._last_rx_t_s = t_s
        if node.state is not self._last_state:
            self._last_state = node.state
            self._transitions.append((t_s, node.state, node.vent_reason))
        with self._snap_lock:
            np.copyto(self._snap_q, self._plant.q)
            np.copyto(self._snap_dq, self._plant.dq)
            np.copyto(self._snap_frames, frames)
            np.copyto(self._snap_p, p)
            np.copyto(self._snap_sp, node.setpoints_bar)
            self._snap_state, self._snap_reason = node.state, node.vent_reason
            self._snap_t_s = t_s + self.step_s

    def _publish(self, frame: MocapFrame) -> None:
        if self._freeze_next:
            self._mocap.frozen = frame
            self._freeze_next = False
        self._last_frame = frame
        mask = self._mocap_mask
        if not mask.any():
            self._suppressed += 1
            return
        # The capture instant on the wall clock: now, minus how long ago (monotonic) it was.
        t_wall_ns = time.time_ns() - (time.monotonic_ns() - frame.t_capture_ns)
        row = self._publications[self._published % PUBLICATIONS_KEPT]
        row[0], row[1] = t_wall_ns, time.time_ns()
        try:
            self._publisher.publish(frame.positions, frame.quats_wxyz, t_wall_ns,
                                    None if mask.all() else mask)
            self._published += 1
            os.sched_yield()
        except Exception:  # a session going away must not stop the arm
            self._publish_errors += 1

    def _emit_noise(self) -> None:
        self._error_acc += self._error_hz * self.step_s
        while self._error_acc >= 1.0:
            self._error_acc -= 1.0
            self._send_noise(self._err_msg)
        self._unknown_acc += self._unknown_hz * self.step_s
        while self._unknown_acc >= 1.0:
            self._unknown_acc -= 1.0
            self._send_noise(self._junk[self._junk_i])
            self._junk_i = (self._junk_i + 1) % len(self._junk)

    def _send_noise(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg, timeout=0.0)
            self._noise_sent += 1
        except Exception:  # e.g. an interface that refuses error frames: counted
            self._noise_errors += 1
        self._node_bus.injected.append(msg)

    def _vent(self) -> None:
        """Exhaust every chamber: what the valves do when the node powers down."""
        self._valves.vent()
        self._valves.pressure_bar[:] = 0.0
        self._node.setpoints_bar[:] = 0.0
        with self._snap_lock:
            self._snap_p[:] = 0.0
            self._snap_sp[:] = 0.0
            self._snap_state, self._snap_reason = self._node.state, self._node.vent_reason

    # ---- state accessors (any thread) --------------------------------------------------------

    def snapshot(self) -> PlantSnapshot:
        with self._snap_lock:
            return PlantSnapshot(self._snap_t_s, self._snap_q.copy(), self._snap_dq.copy(),
                                 self._snap_p.copy(), self._snap_sp.copy(),
                                 self._plant.payload_kg, self._snap_state, self._snap_reason,
                                 self._last_rx_t_s)

    def true_q(self) -> np.ndarray:
        """(2n,) true bending vectors (u_i, v_i) = theta_i (cos phi_i, sin phi_i) [rad]."""
        with self._snap_lock:
            return self._snap_q.copy()

    def chamber_pressures_bar(self) -> np.ndarray:
        with self._snap_lock:
            return self._snap_p.copy()

    def body_poses_world(self) -> tuple[np.ndarray, np.ndarray]:
        """True (noise-free) world poses of base, seg1..segN: positions (nb, 3) m, quats (nb, 4)."""
        with self._snap_lock:
            F = self._snap_frames.copy()
        nb = len(self.bodies)
        pos = F[:, :3, 3] @ self.base_rotation.T + self.base_position
        quat = np.array([quat_from_matrix(self.base_rotation @ F[b, :3, :3]) for b in range(nb)])
        return pos, quat

    def tip_position_world(self) -> np.ndarray:
        """True position of the last segment's tip in the world frame [m]."""
        return self.body_poses_world()[0][-1]

    @property
    def payload_kg(self) -> float:
        return self._plant.payload_kg

    def node_state(self) -> NodeView:
        node = self._node
        with self._snap_lock:
            sp, state, reason = self._snap_sp.copy(), self._snap_state, self._snap_reason
        return NodeView(state, reason, node.faults, sp, node.silent,
                        dict(node.counters))

    def node_transitions(self) -> list[tuple[float, NodeState, VentReason]]:
        """(t_s, new state, vent reason) of each node state change (last 256), oldest first."""
        return list(self._transitions)

    def publication_log(self) -> np.ndarray:
        """(k, 2) int64, oldest first: each published frame's source stamp and the wall
        clock (ns) at which it was handed to the publisher."""
        n = self._published
        if n <= PUBLICATIONS_KEPT:
            return self._publications[:n].copy()
        k = n % PUBLICATIONS_KEPT
        return np.concatenate((self._publications[k:], self._publications[:k]))

    def stats(self) -> dict[str, Any]:
        """Timing and traffic figures (JSON-ready)."""
        end = self._t_end_ns if self._t_end_ns is not None else time.monotonic_ns()
        wall_s = (end - self._t0_ns) * 1e-9 if self._t0_ns else 0.0
        proc_s = (time.process_time_ns() - self._proc0_ns) * 1e-9 if self._t0_ns else 0.0
        return {
            "ticks": self._ticks,
            "step_s": self.step_s,
            "sim_time_s": self._ticks * self.step_s,
            "wall_time_s": wall_s,
            "overruns": self._overruns,
            "max_late_ms": self._max_late_ns * 1e-6,
            "resyncs": self._resyncs,
            "skipped_steps": self._skipped_steps,
            "loop_cpu_share": self._cpu_ns * 1e-9 / wall_s if wall_s > 0 else 0.0,
            "process_cpu_share": proc_s / wall_s if wall_s > 0 else 0.0,
            "mocap_captures": self._captures,
            "mocap_frames_published": self._published,
            "mocap_frames_suppressed": self._suppressed,
            "mocap_publish_errors": self._publish_errors,
            "can_noise_sent": self._noise_sent,
            "can_noise_errors": self._noise_errors,
            "node_ignored_frames": self._node_bus.ignored_frames,
            # Highest chamber pressure ever reached: above 1.2 bar the chambers would burst.
            "peak_pressure_bar": self._valves.peak_bar,
        }

    def status(self) -> dict[str, Any]:
        """Everything a `status` fault query replies (JSON-ready)."""
        snap = self.snapshot()
        node = self._node
        return {
            "t_s": snap.t_s,
            "running": self.running,
            "error": None if self.error is None else f"{type(self.error).__name__}: {self.error}",
            "tip_world_m": self.tip_position_world().tolist(),
            "q_uv": snap.q.tolist(),
            "pressures_bar": snap.pressures_bar.tolist(),
            "setpoints_bar": snap.setpoints_bar.tolist(),  # the node's outputs to the valves
            "payload_kg": snap.payload_kg,
            "node": {"state": node.state.name, "vent_reason": node.vent_reason.name,
                     "faults": int(node.faults), "silent": node.silent},
            "faults": self.fault_state(),
            "stats": self.stats(),
        }
