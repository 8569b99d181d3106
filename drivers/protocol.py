"""Valve-manifold CAN protocol: the DBC that defines every frame, IDs, enums and timing.

`valve_manifold.dbc` is the single source of truth for the frame layout. It lists the
IDs of node 1; node n uses the same offsets from its own base ID. `layout()` loads the
DBC once (start-up) and checks that it still has the byte-aligned layout the compiled
per-cycle codecs (`setpoint_encoder`, `feedback_decoder`) pack and unpack, so an edit
of the DBC that those codecs do not follow fails loudly at start-up instead of on the
wire. docs/protocol.md is the prose description of the same contract.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.crc8 import frame_crc

if TYPE_CHECKING:  # cantools is imported when the DBC is first loaded, not with the constants
    from cantools.database.can import Database, Message

DBC_PATH = Path(__file__).with_name("valve_manifold.dbc")
DBC_NODE_ID = 1  # the node whose IDs the DBC lists
PROTOCOL_VERSION = 1
FRAME_DLC = 8
CHANNELS_PER_BANK = 6
MAX_BANKS = 8
MAX_CHAMBERS = CHANNELS_PER_BANK * MAX_BANKS
MAX_NODE_ID = 46  # node 47's block would reach 0x7F0..0x7FF, which CAN 2.0A forbids
NODE_BLOCK_SIZE = 0x20  # IDs reserved per node
FIRST_BASE_ID = 0x200
COUNTER_MODULO = 16
RAW_SENSOR_INVALID = 255  # feedback raw value meaning "no valid measurement"
RAW_FEEDBACK_MAX = 254  # largest valid measured raw value (1.27 bar)
RECOVERY_FRAMES = 3  # consecutive valid frames per stream to leave the vented state
DEFAULT_WATCHDOG_S = 0.05
# An unchanged gripper setpoint is refreshed this often, not every cycle (docs/protocol.md 8).
GRIPPER_REFRESH_S = 0.010


def gripper_every(rate_hz: float) -> int:
    """Writes per frame of an unchanged gripper setpoint at `rate_hz` writes per second: one
    per GRIPPER_REFRESH_S at most (ValveBusConfig.gripper_every)."""
    return max(1, min(255, int(GRIPPER_REFRESH_S * rate_hz + 1e-9)))
# The chambers' hard pressure ceiling [bar gauge], defined once, here, because this layer is the
# one that enforces it on the bus: the DBC's setpoint maximum may not exceed it (check_layout),
# the setpoint encoder clamps every frame to that maximum and the node vents on a value above
# its limit (check_limit_bar caps every configured limit).
# softarmd.model.params re-exports it for the model, the controller and the config.
PRESSURE_LIMIT_BAR = 1.2

# Byte 6 of setpoint and feedback frames: counter in bits 0..3, flags above.
COUNTER_MASK = 0x0F
VENT_FLAG = 0x10  # setpoint: VentRequest; feedback: Vented
RESERVED_FLAGS_MASK = 0xE0

SETPOINT_NAME = "ValveSetpoint_Bank{}"
GRIPPER_SETPOINT_NAME = "GripperSetpoint"
FEEDBACK_NAME = "ValveFeedback_Bank{}"
GRIPPER_FEEDBACK_NAME = "GripperFeedback"
STATUS_NAME = "NodeStatus"


class ProtocolError(RuntimeError):
    """The DBC does not describe the layout the compiled codecs implement."""


class NodeState(enum.IntEnum):
    INIT = 0  # powered up, no valid setpoint stream yet; outputs vented
    VENTED = 1  # a safety rule tripped (or the host asked); outputs vented
    ACTIVE = 2  # outputs follow the setpoints
    FAULT = 3  # node hardware fault (firmware only); outputs vented


class VentReason(enum.IntEnum):
    NONE = 0
    BOOT = 1
    TIMEOUT = 2
    COUNTER = 3
    CRC = 4
    LIMIT = 5
    MALFORMED = 6
    HOST_REQUEST = 7
    HARDWARE = 8


class Fault(enum.IntFlag):
    """NodeStatus byte 1: every rule that tripped since the node last became ACTIVE."""

    TIMEOUT = 0x01
    COUNTER = 0x02
    CRC = 0x04
    LIMIT = 0x08
    MALFORMED = 0x10
    HOST_REQUEST = 0x20
    HARDWARE = 0x40


FAULT_FOR_REASON: dict[VentReason, Fault] = {
    VentReason.TIMEOUT: Fault.TIMEOUT,
    VentReason.COUNTER: Fault.COUNTER,
    VentReason.CRC: Fault.CRC,
    VentReason.LIMIT: Fault.LIMIT,
    VentReason.MALFORMED: Fault.MALFORMED,
    VentReason.HOST_REQUEST: Fault.HOST_REQUEST,
    VentReason.HARDWARE: Fault.HARDWARE,
}


def base_id(node_id: int) -> int:
    """First CAN ID of a node's block: 0x200 + 0x20 * node_id."""
    if not isinstance(node_id, int) or not 0 <= node_id <= MAX_NODE_ID:
        raise ValueError(f"node_id must be an int in 0..{MAX_NODE_ID}, got {node_id!r}")
    return FIRST_BASE_ID + NODE_BLOCK_SIZE * node_id


def n_banks(n_chambers: int) -> int:
    """Setpoint/feedback banks needed for `n_chambers` (6 chambers per bank)."""
    if not isinstance(n_chambers, int) or not 1 <= n_chambers <= MAX_CHAMBERS:
        raise ValueError(f"n_chambers must be an int in 1..{MAX_CHAMBERS}, got {n_chambers!r}")
    return -(-n_chambers // CHANNELS_PER_BANK)


def limit_raw(limit_bar: float) -> int:
    """Largest raw value whose pressure does not exceed `limit_bar` (checked first)."""
    lay = layout()
    scale = lay.pressure_scale_bar
    raw = min(math.floor(check_limit_bar(limit_bar) / scale + 1e-9), lay.wire_limit_raw)
    while raw > 0 and raw * scale > limit_bar:  # the epsilon above may round up by one
        raw -= 1
    return raw


def check_limit_bar(limit_bar: float) -> float:
    """The configurable pressure limit: finite, >= 0 and never above the wire limit."""
    wire = layout().wire_limit_bar
    if not isinstance(limit_bar, int | float) or not math.isfinite(limit_bar):
        raise ValueError(f"limit_bar must be a finite number, got {limit_bar!r}")
    if not 0.0 <= limit_bar <= wire:
        raise ValueError(f"limit_bar must be in [0, {wire}] bar, got {limit_bar}")
    return float(limit_bar)


# Expected signals (name, start bit, length) per frame kind: what the compiled codecs assume.
_TAIL_SETPOINT = (("AliveCounter", 48, 4), ("VentRequest", 52, 1), ("ReservedFlags", 53, 3),
                  ("Crc", 56, 8))
_TAIL_FEEDBACK = (("AliveCounter", 48, 4), ("Vented", 52, 1), ("ReservedFlags", 53, 3),
                  ("Crc", 56, 8))
_BANK = tuple((f"P{k}", 8 * k, 8) for k in range(CHANNELS_PER_BANK))
_GRIPPER = (("Gripper", 0, 8), ("Reserved", 8, 40))
_STATUS = (
    ("NodeState", 0, 4), ("VentReason", 4, 4),
    *((f"Fault{''.join(w.capitalize() for w in f.name.split('_'))}", 8 + f.bit_length() - 1, 1)
      for f in Fault),
    ("FaultReserved", 15, 1),
    ("RejectedCount", 16, 8), ("CrcErrorCount", 24, 8), ("CounterErrorCount", 32, 8),
    ("LimitErrorCount", 40, 8), ("AliveCounter", 48, 4), ("ProtocolVersion", 52, 4),
    ("Crc", 56, 8),
)


@dataclass(frozen=True)
class Layout:
    """What the compiled codecs need from the DBC, read once."""

    pressure_scale_bar: float  # bar per raw bit, same for every pressure signal
    wire_limit_bar: float  # setpoint signal maximum: the hard wire limit
    wire_limit_raw: int
    setpoint_offsets: tuple[int, ...]  # ID offset from the node base, per bank
    gripper_setpoint_offset: int
    feedback_offsets: tuple[int, ...]
    gripper_feedback_offset: int
    status_offset: int
    setpoint_period_s: float
    feedback_period_s: float
    status_period_s: float


def _camel(name: str) -> str:
    return "".join(w.capitalize() for w in name.split("_"))


def _check_message(msg: Message, expected: tuple[tuple[str, int, int], ...]) -> None:
    if msg.length != FRAME_DLC or msg.is_extended_frame or msg.is_fd:
        raise ProtocolError(f"{msg.name}: expected a classic 8-byte standard-ID frame")
    got = {s.name: s for s in msg.signals}
    if set(got) != {name for name, _, _ in expected}:
        raise ProtocolError(
            f"{msg.name}: signals {sorted(got)} differ from the compiled layout "
            f"{sorted(name for name, _, _ in expected)}"
        )
    for name, start, length in expected:
        sig = got[name]
        if (sig.start, sig.length, sig.byte_order, sig.is_signed, sig.is_float) != (
            start, length, "little_endian", False, False
        ):
            raise ProtocolError(
                f"{msg.name}.{name}: DBC has start {sig.start} length {sig.length} "
                f"{sig.byte_order} signed={sig.is_signed}; compiled codec expects start "
                f"{start} length {length} little_endian unsigned"
            )
    if msg.cycle_time is None or msg.cycle_time <= 0:
        raise ProtocolError(f"{msg.name}: GenMsgCycleTime missing")


def _check_choices(msg: Message, signal: str, enum_type: type[enum.IntEnum]) -> None:
    choices = msg.get_signal_by_name(signal).choices or {}
    got = {int(k): str(v) for k, v in choices.items()}
    want = {int(m): _camel(m.name) for m in enum_type}
    if got != want:
        raise ProtocolError(f"{msg.name}.{signal}: value table {got} differs from {want}")


def check_layout(db: Database) -> Layout:
    """Validate `db` against the compiled layout; raise ProtocolError saying what differs."""
    try:
        banks = [db.get_message_by_name(SETPOINT_NAME.format(b)) for b in range(MAX_BANKS)]
        fbs = [db.get_message_by_name(FEEDBACK_NAME.format(b)) for b in range(MAX_BANKS)]
        grip_sp = db.get_message_by_name(GRIPPER_SETPOINT_NAME)
        grip_fb = db.get_message_by_name(GRIPPER_FEEDBACK_NAME)
        status = db.get_message_by_name(STATUS_NAME)
    except KeyError as exc:
        raise ProtocolError(f"DBC lacks message {exc}") from None
    for m in banks:
        _check_message(m, _BANK + _TAIL_SETPOINT)
    for m in fbs:
        _check_message(m, _BANK + _TAIL_FEEDBACK)
    _check_message(grip_sp, _GRIPPER + _TAIL_SETPOINT)
    _check_message(grip_fb, _GRIPPER + _TAIL_FEEDBACK)
    _check_message(status, _STATUS)
    _check_choices(status, "NodeState", NodeState)
    _check_choices(status, "VentReason", VentReason)

    pressure = [s for m in (*banks, *fbs, grip_sp, grip_fb) for s in m.signals
                if s.name == "Gripper" or (s.name[0] == "P" and s.name[1:].isdigit())]
    scales = {(s.scale, s.offset) for s in pressure}
    if len(scales) != 1 or next(iter(scales))[1] != 0:
        raise ProtocolError(f"pressure signals must share one scale and offset 0, got {scales}")
    scale = float(pressure[0].scale)
    limits = {s.maximum for m in (*banks, grip_sp) for s in m.signals
              if s.name == "Gripper" or s.name.startswith("P")}
    if len(limits) != 1:
        raise ProtocolError(f"setpoint signals must share one maximum, got {limits}")
    wire_limit_bar = float(next(iter(limits)))
    if not 0 < wire_limit_bar <= PRESSURE_LIMIT_BAR:
        raise ProtocolError(f"setpoint maximum {wire_limit_bar} bar must be in "
                            f"(0, {PRESSURE_LIMIT_BAR}] bar")
    wire_limit_raw = math.floor(wire_limit_bar / scale + 1e-9)
    if not 0 < wire_limit_raw < RAW_FEEDBACK_MAX:
        raise ProtocolError(f"setpoint maximum {wire_limit_bar} bar does not fit a uint8")

    base = base_id(DBC_NODE_ID)
    ids = [m.frame_id - base for m in (*banks, grip_sp, *fbs, grip_fb, status)]
    if len(set(ids)) != len(ids) or not all(0 <= i < NODE_BLOCK_SIZE for i in ids):
        raise ProtocolError(f"DBC IDs must be distinct and inside node 1's block {base:#x}")
    return Layout(
        pressure_scale_bar=scale,
        wire_limit_bar=wire_limit_bar,
        wire_limit_raw=wire_limit_raw,
        setpoint_offsets=tuple(m.frame_id - base for m in banks),
        gripper_setpoint_offset=grip_sp.frame_id - base,
        feedback_offsets=tuple(m.frame_id - base for m in fbs),
        gripper_feedback_offset=grip_fb.frame_id - base,
        status_offset=status.frame_id - base,
        setpoint_period_s=banks[0].cycle_time / 1000.0,
        feedback_period_s=fbs[0].cycle_time / 1000.0,
        status_period_s=status.cycle_time / 1000.0,
    )


@functools.cache
def load_database() -> Database:
    """The DBC, parsed once per process (cantools parsing takes milliseconds)."""
    import cantools
    from cantools.database.can import Database

    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    if not isinstance(db, Database):
        raise ProtocolError(f"{DBC_PATH} is not a CAN database")
    return db


@functools.cache
def layout() -> Layout:
    return check_layout(load_database())


@dataclass(frozen=True)
class NodeIds:
    """CAN IDs of one node configured for `len(setpoint)` banks."""

    node_id: int
    setpoint: tuple[int, ...]
    gripper_setpoint: int
    feedback: tuple[int, ...]
    gripper_feedback: int
    status: int


def node_ids(node_id: int, n_chambers: int) -> NodeIds:
    lay = layout()
    base = base_id(node_id)
    banks = n_banks(n_chambers)
    return NodeIds(
        node_id=node_id,
        setpoint=tuple(base + o for o in lay.setpoint_offsets[:banks]),
        gripper_setpoint=base + lay.gripper_setpoint_offset,
        feedback=tuple(base + o for o in lay.feedback_offsets[:banks]),
        gripper_feedback=base + lay.gripper_feedback_offset,
        status=base + lay.status_offset,
    )


def encode_reference(msg: Message, raw: dict[str, Any], can_id: int, strict: bool = True) -> bytes:
    """Generic cantools encode of raw signal values, CRC filled in for `can_id`.

    Not for the 2 ms path (see setpoint_encoder); used by the emulated node, the tests
    that validate the compiled codecs and the benchmark. `strict=False` lets tests build
    deliberately invalid frames (raw above the limit).
    """
    data = bytearray(msg.encode({**raw, "Crc": 0}, scaling=False, strict=strict))
    data[7] = frame_crc(can_id, data)
    return bytes(data)
