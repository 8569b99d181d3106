"""CRC-8/AUTOSAR ("CRC8H2F", polynomial 0x2F) with a per-CAN-ID data-ID.

Parameters (Rocksoft model): width 8, poly 0x2F, init 0xFF, refin false, refout false,
xorout 0xFF, check("123456789") = 0xDF. Chosen over SAE J1850's 0x1D because 0x2F keeps
Hamming distance 4 up to 119 data bits (Koopman's tables): on our 9-byte input (2 data-ID
bytes + 7 payload bytes) every 1-, 2- and 3-bit error is detected.

The data-ID is the 11-bit CAN identifier fed as two bytes (high, low) before the
payload: a frame copied onto another ID (another bank, another node, a feedback
frame replayed as a setpoint) fails its check.
"""

from __future__ import annotations

from collections.abc import Iterable

POLY = 0x2F
INIT = 0xFF
XOR_OUT = 0xFF


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


TABLE: tuple[int, ...] = _make_table()


def crc8_autosar(data: Iterable[int], register: int = INIT) -> int:
    """Plain CRC-8/AUTOSAR of `data` (final XOR applied)."""
    for byte in data:
        register = TABLE[register ^ byte]
    return register ^ XOR_OUT


def data_id_seed(can_id: int) -> int:
    """CRC register after the data-ID bytes; precomputed once per ID for the fast path."""
    if not 0 <= can_id <= 0x7FF:
        raise ValueError(f"can_id {can_id:#x} is not an 11-bit standard identifier")
    return TABLE[TABLE[INIT ^ (can_id >> 8)] ^ (can_id & 0xFF)]


def frame_crc(can_id: int, payload: bytes | bytearray) -> int:
    """CRC byte of a protocol frame: data-ID then payload bytes 0..6 (byte 7 ignored)."""
    if len(payload) < 7:
        raise ValueError(f"payload has {len(payload)} bytes, the CRC covers bytes 0..6")
    register = data_id_seed(can_id)
    for i in range(7):
        register = TABLE[register ^ payload[i]]
    return register ^ XOR_OUT
