"""Simulated valve node and mocap behind the interfaces the daemon's loop uses, on a simulated
clock: `SimValves` stands where `drivers.valve_driver.ValveDriver` stands, `SimMocap` where
`softarmd.wire.mocap.MocapSubscriber` stands (what `MocapInput` reads).

Nothing here sleeps or reads a real clock; the harness (`sim_loop.py`) passes every instant.
The wire itself is left out, but what it does to the numbers is kept: setpoints go through the
driver's own encoder (NaN/negative -> 0, clipped at the limit, quantized to the DBC's scale),
measured pressures come back quantized at the node's feedback rate with its Vented flag, the
heartbeat at the node's status rate, and the node vents on its own watchdog as the firmware
does (docs/protocol.md). Fault injection: `silent` (node stops reporting), `stuck` (a chamber
holds a pressure whatever it is told), `freeze`/`silent` on the mocap.
"""

from __future__ import annotations

import math

import numpy as np

from drivers import protocol
from drivers.interfaces import copy_pose
from drivers.protocol import RECOVERY_FRAMES, VentReason
from drivers.setpoint_encoder import SetpointEncoder
from sim_bus.plant import MocapModel, ValveBank

NODE_WATCHDOG_S = 0.05  # the node's own setpoint watchdog (docs/protocol.md)


class SimValves:
    """The manifold node and its chambers, as the loop's valve driver reports them."""

    def __init__(self, n_chambers: int, *, period_s: float, tau_s: float = 0.03,
                 dead_time_s: float = 0.01, limit_bar: float = protocol.PRESSURE_LIMIT_BAR,
                 watchdog_s: float = NODE_WATCHDOG_S) -> None:
        lay = protocol.layout()
        self.n = n_chambers
        self.bank = ValveBank(n_chambers, tau_s=tau_s, dead_time_s=dead_time_s, dt=period_s)
        self._encoder = SetpointEncoder(limit_bar)
        self._scale = lay.pressure_scale_bar
        self._fb_period_ns = round(lay.feedback_period_s * 1e9)
        self._hb_period_ns = round(lay.status_period_s * 1e9)
        self._watchdog_ns = round(watchdog_s * 1e9)
        # What the loop reads (ValveDriver's attributes of the same names).
        self.measured_bar = np.full(n_chambers, np.nan)
        self.node_reports_vented = True
        self.node_vent_reason: VentReason | None = VentReason.BOOT
        self.counters: dict[str, int] = {"tx_ok": 0, "vent_requests": 0, "feedback_frames": 0,
                                         "heartbeats": 0, "node_vent_events": 0}
        # Node state.
        self.setpoint_bar = np.zeros(n_chambers)  # what the node applies while active
        self._active = False
        self._valid_frames = 0
        self._last_rx_ns: int | None = None
        self._heartbeat_ns = -1
        self._feedback_ns = -1
        self._next_fb_ns: int | None = None
        self._next_hb_ns: int | None = None
        self.now_ns = 0  # the instant of the current cycle, set by the harness
        # Fault injection.
        self.silent = False  # no feedback, no heartbeat (node or bus gone)
        self.stuck: dict[int, float] = {}  # chamber -> pressure it holds [bar]

    # -- the driver's interface (what ControlLoop calls) ----------------------------------------
    def write(self, pressures_bar: np.ndarray, gripper_bar: float = 0.0) -> None:
        enc, sp = self._encoder, self.setpoint_bar
        for i in range(self.n):
            sp[i] = enc.to_raw(float(pressures_bar[i])) * self._scale
        self.counters["tx_ok"] += 1
        self._last_rx_ns = self.now_ns
        if not self._active:
            self._valid_frames += 1
            if self._valid_frames >= RECOVERY_FRAMES:
                self._active = True
                self.node_vent_reason = VentReason.NONE

    def vent(self) -> None:
        self.counters["vent_requests"] += 1
        self._vent(VentReason.HOST_REQUEST)

    def poll(self, now_ns: int) -> None:
        """Feedback and heartbeat frames that came due by now_ns (at the node's rates)."""
        if self.silent:
            return
        if self._next_fb_ns is None or now_ns >= self._next_fb_ns:
            self._next_fb_ns = now_ns + self._fb_period_ns
            p = self.bank.pressure_bar
            for i in range(self.n):  # the feedback frame's resolution
                self.measured_bar[i] = round(p[i] / self._scale) * self._scale
            self.node_reports_vented = not self._active
            self.counters["feedback_frames"] += 1
            self._feedback_ns = now_ns
        if self._next_hb_ns is None or now_ns >= self._next_hb_ns:
            self._next_hb_ns = now_ns + self._hb_period_ns
            self._heartbeat_ns = now_ns
            self.counters["heartbeats"] += 1

    def heartbeat_age_s(self, now_ns: int) -> float:
        if self._heartbeat_ns < 0:
            return math.inf
        return (now_ns - self._heartbeat_ns) * 1e-9

    def feedback_age_s(self, now_ns: int) -> float:
        if self._feedback_ns < 0:
            return math.inf
        return (now_ns - self._feedback_ns) * 1e-9

    # -- the plant side -------------------------------------------------------------------------
    def advance(self) -> np.ndarray:
        """One control period of the chambers after the cycle's write: the node's watchdog,
        then dead time and lag toward what it applies. Returns the chamber pressures [bar]."""
        if self._active and (self._last_rx_ns is None
                             or self.now_ns - self._last_rx_ns > self._watchdog_ns):
            self._vent(VentReason.TIMEOUT)
        p = self.bank.step(self.setpoint_bar)
        for i, v in self.stuck.items():
            p[i] = v
        return p

    def _vent(self, reason: VentReason) -> None:
        if self._active:
            self.counters["node_vent_events"] += 1
        self._active = False
        self._valid_frames = 0
        self.node_vent_reason = reason
        self.setpoint_bar[:] = 0.0
        self.bank.vent()


class SimMocap:
    """Per-body latest poses as `MocapSubscriber.read_into` gives them, from `MocapModel`
    (sampling rate, noise, latency, dropouts). Source stamps are wall-clock capture instants,
    receive stamps monotonic delivery instants, as on the wire."""

    def __init__(self, model: MocapModel, n_bodies: int, wall_offset_ns: int) -> None:
        self.model = model
        self.wall_offset_ns = wall_offset_ns
        self._pos = np.zeros((n_bodies, 3))
        self._quat = np.zeros((n_bodies, 4))
        self._quat[:, 0] = 1.0
        self._t_ns = np.zeros(n_bodies, dtype=np.int64)
        self._seq = np.full(n_bodies, -1, dtype=np.int64)
        self._rx_mono_ns = np.zeros(n_bodies, dtype=np.int64)
        self._latest = (self._pos, self._quat, self._t_ns, self._seq, self._rx_mono_ns)
        self.frames = 0
        self.last_frame = None  # the latest delivered MocapFrame

    def tick(self, now_ns: int, frames_base) -> None:
        """Capture the plant's bodies if a sample is due, deliver what has arrived by now_ns.
        `frames_base` is called only when a capture is due (it costs a kinematics call)."""
        m = self.model
        if m.due(now_ns):
            m.capture(now_ns, frames_base())
        for fr in m.deliver(now_ns):
            np.copyto(self._pos, fr.positions)
            np.copyto(self._quat, fr.quats_wxyz)
            self._t_ns[:] = fr.t_capture_ns + self.wall_offset_ns
            self._seq[:] = self.frames
            self._rx_mono_ns[:] = fr.t_deliver_ns
            self.frames += 1
            self.last_frame = fr

    def read_into(self, out_pos: np.ndarray, out_quat: np.ndarray, out_t_ns: np.ndarray,
                  out_seq: np.ndarray, *, out_rx_mono_ns: np.ndarray | None = None,
                  out_latency_ns: np.ndarray | None = None) -> None:
        copy_pose(self._latest, out_pos, out_quat, out_t_ns, out_seq, out_rx_mono_ns)
        if out_latency_ns is not None:
            out_latency_ns[:] = self._rx_mono_ns + self.wall_offset_ns - self._t_ns
