"""Emulated valve-manifold node: the firmware side of docs/protocol.md on any python-can bus.

It decodes and encodes with cantools' generic codec straight from the DBC (not the
driver's compiled path), so every driver <-> node test also cross-checks the compiled
codecs against the DBC. Time is whatever monotonic `now_ns` the caller passes: the
frames drained by one `step` are taken as arriving at that instant, so call `step` at
least once per control period (the virtual plant does it every tick).

Rules (see docs/protocol.md, "Safety rules"): each setpoint stream (one per bank, plus
the gripper) must deliver frames with a good CRC, an alive counter advancing by exactly
1 mod 16, reserved bits 0 and every value within its channel limit, and must not go
quiet for more than `watchdog_s`. Any violation vents all outputs (0 bar); the node
becomes ACTIVE again once every stream has delivered `recovery_frames` consecutive valid
frames.
"""

from __future__ import annotations

import math
import random

import can
import numpy as np
from cantools.database.can import Message as DbcMessage

from drivers import protocol
from drivers.bus_errors import CAN_ERR_BUSERROR, CAN_ERR_PROT
from drivers.crc8 import frame_crc
from drivers.protocol import (
    CHANNELS_PER_BANK,
    COUNTER_MODULO,
    FAULT_FOR_REASON,
    FRAME_DLC,
    PROTOCOL_VERSION,
    RAW_FEEDBACK_MAX,
    RAW_SENSOR_INVALID,
    Fault,
    NodeState,
    VentReason,
    encode_reference,
)

COUNTER_NAMES: tuple[str, ...] = (
    "rx_frames", "rx_errors", "rx_backlog", "error_frames", "unknown_frames",
    "foreign_node_frames",  # frames with this node's own TX IDs: a duplicate node ID
    "rejected_frames", "malformed_frames", "crc_errors", "counter_errors", "limit_errors",
    "timeouts", "vent_requests", "vent_events", "recoveries", "tx_ok", "tx_errors",
)

_REASON_COUNTER = {
    VentReason.MALFORMED: "malformed_frames",
    VentReason.CRC: "crc_errors",
    VentReason.COUNTER: "counter_errors",
    VentReason.LIMIT: "limit_errors",
}
_FAULT_SIGNALS = tuple(
    (f, "Fault" + "".join(w.capitalize() for w in f.name.split("_"))) for f in Fault
)


class _SetpointStream:
    """One setpoint ID (a bank or the gripper) and its safety bookkeeping."""

    def __init__(self, can_id: int, msg_def: DbcMessage, value_names: tuple[str, ...],
                 limits: tuple[int, ...], start: int, count: int) -> None:
        self.can_id = can_id
        self.msg_def = msg_def
        self.value_names = value_names
        self.limits = limits  # raw limit per value; 0 for channels not connected
        self.start = start
        self.count = count
        self.raw = [0] * len(value_names)
        self.last_counter = -1  # counter of the last CRC-valid frame; -1 = no reference
        self.streak = 0  # consecutive valid frames
        self.last_valid_ns = 0
        self.fresh = False  # a valid frame arrived within the watchdog time


class ValveNode:
    def __init__(
        self,
        bus: can.BusABC,
        n_chambers: int = 6,
        node_id: int = 1,
        limit_bar: float = protocol.PRESSURE_LIMIT_BAR,
        watchdog_s: float = protocol.DEFAULT_WATCHDOG_S,
        *,
        recovery_frames: int = protocol.RECOVERY_FRAMES,
        max_frames_per_step: int = 1024,
    ) -> None:
        db = protocol.load_database()
        lay = protocol.layout()
        self.limit_bar = protocol.check_limit_bar(limit_bar)
        if not isinstance(watchdog_s, int | float) or not 0 < watchdog_s < math.inf:
            raise ValueError(f"watchdog_s must be a positive number, got {watchdog_s!r}")
        if not isinstance(recovery_frames, int) or recovery_frames < 1:
            raise ValueError(f"recovery_frames must be an int >= 1, got {recovery_frames!r}")
        self.ids = protocol.node_ids(node_id, n_chambers)
        self.n_chambers = n_chambers
        self.node_id = node_id
        self.watchdog_ns = round(watchdog_s * 1e9)
        self.recovery_frames = recovery_frames
        self._max_frames = max_frames_per_step
        self._bus = bus
        self._scale_bar = lay.pressure_scale_bar
        limit_raw = protocol.limit_raw(self.limit_bar)

        self._streams: dict[int, _SetpointStream] = {}
        bank_names = tuple(f"P{k}" for k in range(CHANNELS_PER_BANK))
        for b, can_id in enumerate(self.ids.setpoint):
            start = b * CHANNELS_PER_BANK
            count = min(CHANNELS_PER_BANK, n_chambers - start)
            limits = tuple(limit_raw if k < count else 0 for k in range(CHANNELS_PER_BANK))
            msg_def = db.get_message_by_name(protocol.SETPOINT_NAME.format(b))
            self._streams[can_id] = _SetpointStream(can_id, msg_def, bank_names, limits,
                                                    start, count)
        self._banks = list(self._streams.values())
        self._gripper = _SetpointStream(
            self.ids.gripper_setpoint, db.get_message_by_name(protocol.GRIPPER_SETPOINT_NAME),
            ("Gripper",), (limit_raw,), 0, 1)
        self._streams[self.ids.gripper_setpoint] = self._gripper

        self._fb_defs = [db.get_message_by_name(protocol.FEEDBACK_NAME.format(b))
                         for b in range(len(self.ids.feedback))]
        self._grip_fb_def = db.get_message_by_name(protocol.GRIPPER_FEEDBACK_NAME)
        self._status_def = db.get_message_by_name(protocol.STATUS_NAME)
        self._own_tx_ids = frozenset((*self.ids.feedback, self.ids.gripper_feedback,
                                      self.ids.status))
        self._tx_counter = dict.fromkeys(self._own_tx_ids, 0)
        self._feedback_period_ns = round(lay.feedback_period_s * 1e9)
        self._status_period_ns = round(lay.status_period_s * 1e9)
        self._next_feedback_ns: int | None = None
        self._next_status_ns: int | None = None
        block = protocol.base_id(node_id)
        self._block = range(block, block + protocol.NODE_BLOCK_SIZE)
        self._rng = random.Random(0x5EED + node_id)  # deterministic garbage

        self.setpoints_bar = np.zeros(n_chambers)  # what the valves are told, after vent logic
        self.gripper_setpoint_bar = 0.0
        self.state = NodeState.INIT
        self.vent_reason = VentReason.BOOT
        self.faults = Fault(0)
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        # Fault injection.
        self.silent = False  # send nothing (receiving and the watchdog go on)
        self.silent_feedback = False  # NodeStatus goes on, pressure feedback frames stop
        self.inject_error_frames = False  # each send_feedback also sends junk

    # ---- receive side ---------------------------------------------------------------

    def step(self, now_ns: int) -> None:
        """Process all received frames (non-blocking), run the watchdog, set outputs."""
        counters = self.counters
        for _ in range(self._max_frames):
            try:
                msg = self._bus.recv(0.0)
            except Exception:  # a broken bus looks like silence: the watchdog vents
                counters["rx_errors"] += 1
                break
            if msg is None:
                break
            counters["rx_frames"] += 1
            try:
                self._handle(msg, now_ns)
            except Exception:  # never let one odd frame stop the node; it still vents
                counters["malformed_frames"] += 1
                self._trip(VentReason.MALFORMED)
        else:
            counters["rx_backlog"] += 1
        self._watchdog(now_ns)
        self._apply_outputs()

    def _handle(self, msg: can.Message, now_ns: int) -> None:
        if msg.is_error_frame:
            self.counters["error_frames"] += 1
            return
        stream = None if msg.is_extended_id else self._streams.get(msg.arbitration_id)
        if stream is None:
            if not msg.is_extended_id and msg.arbitration_id in self._own_tx_ids:
                self.counters["foreign_node_frames"] += 1
            else:
                self.counters["unknown_frames"] += 1
            return
        data = bytes(msg.data)
        if msg.is_remote_frame or msg.is_fd or msg.dlc != FRAME_DLC or len(data) != FRAME_DLC:
            self._reject(stream, VentReason.MALFORMED)
            return
        if frame_crc(stream.can_id, data) != data[7]:
            self._reject(stream, VentReason.CRC)
            return
        sig = stream.msg_def.decode(data, decode_choices=False, scaling=False)
        counter = sig["AliveCounter"]
        last = stream.last_counter
        in_sequence = last < 0 or counter == (last + 1) % COUNTER_MODULO
        stream.last_counter = counter
        if not in_sequence:  # a repeat (stuck) or a skip: no repeat is tolerated
            self._reject(stream, VentReason.COUNTER)
            return
        if sig["ReservedFlags"] or sig.get("Reserved", 0):
            self._reject(stream, VentReason.MALFORMED)
            return
        raws = [sig[name] for name in stream.value_names]
        if any(r > lim for r, lim in zip(raws, stream.limits, strict=True)):
            self._reject(stream, VentReason.LIMIT)
            return
        stream.last_valid_ns = now_ns
        stream.fresh = True
        if sig["VentRequest"]:
            self.counters["vent_requests"] += 1
            stream.streak = 0
            self._trip(VentReason.HOST_REQUEST)
            return
        stream.raw[:] = raws
        stream.streak += 1
        if self.state != NodeState.ACTIVE and all(
            s.streak >= self.recovery_frames for s in self._streams.values()
        ):
            self.state = NodeState.ACTIVE
            self.faults = Fault(0)
            self.counters["recoveries"] += 1

    def _reject(self, stream: _SetpointStream, reason: VentReason) -> None:
        self.counters["rejected_frames"] += 1
        self.counters[_REASON_COUNTER[reason]] += 1
        stream.streak = 0
        self._trip(reason)

    def _trip(self, reason: VentReason) -> None:
        self.faults |= FAULT_FOR_REASON[reason]
        if self.state != NodeState.VENTED:
            if self.state == NodeState.ACTIVE:
                self.counters["vent_events"] += 1
            self.state = NodeState.VENTED
            self.vent_reason = reason

    def _watchdog(self, now_ns: int) -> None:
        for s in self._streams.values():
            if s.fresh and now_ns - s.last_valid_ns > self.watchdog_ns:
                s.fresh = False
                s.streak = 0
                s.last_counter = -1  # a restarted host may resume with any counter
                self.counters["timeouts"] += 1
                self._trip(VentReason.TIMEOUT)

    def _apply_outputs(self) -> None:
        scale = self._scale_bar
        if self.state == NodeState.ACTIVE:
            out = self.setpoints_bar
            for s in self._banks:
                for i in range(s.count):
                    out[s.start + i] = s.raw[i] * scale
            self.gripper_setpoint_bar = self._gripper.raw[0] * scale
        else:
            self.setpoints_bar[:] = 0.0
            self.gripper_setpoint_bar = 0.0

    # ---- transmit side --------------------------------------------------------------

    def send_feedback(self, measured_bar: np.ndarray, now_ns: int,
                      gripper_bar: float | None = None) -> int:
        """Send feedback (100 Hz) and heartbeat (20 Hz) frames that are due; returns count.

        `measured_bar` comes from the plant's valve model. `gripper_bar=None` reports the
        commanded gripper pressure (an ideal gripper valve). Non-finite values are sent
        as "sensor invalid" (raw 255).
        """
        measured = np.asarray(measured_bar, dtype=float)
        if measured.shape != (self.n_chambers,):
            raise ValueError(f"measured_bar has shape {measured.shape}, expected "
                             f"({self.n_chambers},)")
        if self.silent:
            return 0
        sent = 0
        if self._due("_next_feedback_ns", self._feedback_period_ns, now_ns) and \
                not self.silent_feedback:
            vented = int(self.state != NodeState.ACTIVE)
            for b, can_id in enumerate(self.ids.feedback):
                start = b * CHANNELS_PER_BANK
                chunk = measured[start:start + CHANNELS_PER_BANK]
                raw = {f"P{k}": self._measured_raw(chunk[k]) if k < len(chunk) else 0
                       for k in range(CHANNELS_PER_BANK)}
                sent += self._send(self._fb_defs[b], can_id,
                                   {**raw, "Vented": vented, "ReservedFlags": 0})
            grip = self.gripper_setpoint_bar if gripper_bar is None else gripper_bar
            sent += self._send(self._grip_fb_def, self.ids.gripper_feedback,
                               {"Gripper": self._measured_raw(grip), "Reserved": 0,
                                "Vented": vented, "ReservedFlags": 0})
        if self._due("_next_status_ns", self._status_period_ns, now_ns):
            sent += self._send(self._status_def, self.ids.status, self._status_signals())
        if self.inject_error_frames:
            sent += self._send_junk()
        return sent

    def _due(self, attr: str, period_ns: int, now_ns: int) -> bool:
        due = getattr(self, attr)
        if due is not None and now_ns < due:
            return False
        # Keep the nominal rate; after a long gap restart the schedule from now.
        nxt = now_ns + period_ns if due is None or now_ns - due >= period_ns else due + period_ns
        setattr(self, attr, nxt)
        return True

    def _measured_raw(self, value: float) -> int:
        v = float(value)
        if not math.isfinite(v):
            return RAW_SENSOR_INVALID
        return min(max(round(v / self._scale_bar), 0), RAW_FEEDBACK_MAX)

    def _status_signals(self) -> dict[str, int]:
        c = self.counters
        sig = {
            "NodeState": int(self.state), "VentReason": int(self.vent_reason),
            "FaultReserved": 0,
            "RejectedCount": c["rejected_frames"] % 256, "CrcErrorCount": c["crc_errors"] % 256,
            "CounterErrorCount": c["counter_errors"] % 256,
            "LimitErrorCount": c["limit_errors"] % 256, "ProtocolVersion": PROTOCOL_VERSION,
        }
        for flag, name in _FAULT_SIGNALS:
            sig[name] = int(bool(self.faults & flag))
        return sig

    def _send(self, msg_def: DbcMessage, can_id: int, signals: dict[str, int]) -> int:
        counter = self._tx_counter[can_id]
        data = encode_reference(msg_def, {**signals, "AliveCounter": counter}, can_id)
        if self._transmit(can.Message(arbitration_id=can_id, is_extended_id=False, data=data)):
            self._tx_counter[can_id] = (counter + 1) % COUNTER_MODULO
            return 1
        return 0

    def _transmit(self, msg: can.Message) -> bool:
        try:
            self._bus.send(msg, timeout=0.0)
        except Exception:  # a node with a broken transmitter just goes quiet
            self.counters["tx_errors"] += 1
            return False
        self.counters["tx_ok"] += 1
        return True

    def _send_junk(self) -> int:
        rng = self._rng
        err = can.Message(is_error_frame=True, arbitration_id=CAN_ERR_PROT | CAN_ERR_BUSERROR,
                          data=bytes(FRAME_DLC))
        can_id = rng.randrange(0x800 - protocol.NODE_BLOCK_SIZE)
        if can_id >= self._block.start:  # skip this node's own block
            can_id += protocol.NODE_BLOCK_SIZE
        junk = can.Message(arbitration_id=can_id, is_extended_id=False,
                           data=rng.randbytes(rng.randrange(FRAME_DLC + 1)))
        return int(self._transmit(err)) + int(self._transmit(junk))
