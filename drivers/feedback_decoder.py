"""Compiled decoding of the node's frames (feedback, gripper feedback, status).

Same reasoning as `setpoint_encoder`: the layout is byte-aligned and checked against
the DBC at start-up by `protocol.layout()`; tests check equality with cantools decode.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from drivers.crc8 import TABLE, XOR_OUT
from drivers.protocol import RAW_SENSOR_INVALID, NodeState, VentReason

_NAN = math.nan
_N_STATES = len(NodeState)
_N_REASONS = len(VentReason)


def crc_ok(data: bytes | bytearray, crc_seed: int) -> bool:
    """True if byte 7 is the CRC of bytes 0..6 for the ID whose seed is `crc_seed`."""
    t = TABLE
    c = t[crc_seed ^ data[0]]
    c = t[c ^ data[1]]
    c = t[c ^ data[2]]
    c = t[c ^ data[3]]
    c = t[c ^ data[4]]
    c = t[c ^ data[5]]
    c = t[c ^ data[6]]
    return (c ^ XOR_OUT) == data[7]


def pressures_into(
    data: bytes | bytearray, out: np.ndarray, start: int, count: int, scale_bar: float
) -> None:
    """out[start:start+count] = measured pressures of bytes 0..count-1 (255 -> NaN)."""
    for i in range(count):
        raw = data[i]
        out[start + i] = _NAN if raw == RAW_SENSOR_INVALID else raw * scale_bar


def pressure(raw: int, scale_bar: float) -> float:
    return _NAN if raw == RAW_SENSOR_INVALID else raw * scale_bar


class StatusFields(NamedTuple):
    state: NodeState
    vent_reason: VentReason
    faults: int  # Fault bits (byte 1)
    rejected: int  # node's wrapping counters, mod 256
    crc_errors: int
    counter_errors: int
    limit_errors: int
    alive_counter: int
    version: int


def decode_status(data: bytes | bytearray) -> StatusFields | None:
    """Fields of a NodeStatus frame whose CRC was checked; None if a field is out of range."""
    state = data[0] & 0x0F
    reason = data[0] >> 4
    if state >= _N_STATES or reason >= _N_REASONS:
        return None
    return StatusFields(
        NodeState(state), VentReason(reason), data[1], data[2], data[3], data[4], data[5],
        data[6] & 0x0F, data[6] >> 4,
    )
