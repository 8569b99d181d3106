"""Smoke test of real SocketCAN: frames cross vcan0 between two python-can buses intact."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import pytest

pytestmark = pytest.mark.vcan

# Bounds every receive loop: far more frames than any test sends.
_MAX_FRAMES = 64


@pytest.fixture
def bus_pair(vcan_channel: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(tx, rx) buses on the same vcan channel; rx is opened first so it sees every frame."""
    rx = can.Bus(interface="socketcan", channel=vcan_channel)
    tx = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _receive_until(
    rx: can.BusABC, arbitration_id: int, timeout_s: float
) -> tuple[can.Message | None, list[can.Message]]:
    """Receive until a data frame with `arbitration_id` arrives; returns it and what came before."""
    before: list[can.Message] = []
    deadline = time.monotonic() + timeout_s
    for _ in range(_MAX_FRAMES):
        remaining_s = deadline - time.monotonic()
        if remaining_s <= 0:
            break
        msg = rx.recv(timeout=remaining_s)
        if msg is None:
            break
        if (
            msg.arbitration_id == arbitration_id
            and not msg.is_error_frame
            and not msg.is_remote_frame
        ):
            return msg, before
        before.append(msg)
    return None, before


def test_round_trip_standard_and_extended_ids(
    bus_pair, vcan_channel: str, io_timeout_s: float
) -> None:
    tx, rx = bus_pair
    sent = [
        can.Message(arbitration_id=0x123, data=bytes([1, 2, 3, 4]), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE0, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x0F0, data=b"", is_extended_id=False),
    ]
    for msg in sent:
        tx.send(msg, timeout=io_timeout_s)

    for want in sent:
        got, before = _receive_until(rx, want.arbitration_id, io_timeout_s)
        assert got is not None, f"frame 0x{want.arbitration_id:X} not received on vcan"
        assert before == [], f"unexpected frames before 0x{want.arbitration_id:X}: {before}"
        assert got.is_extended_id == want.is_extended_id
        assert bytes(got.data) == bytes(want.data)
        assert got.dlc == len(want.data)
        assert got.channel == vcan_channel


def test_error_remote_and_unknown_frames_do_not_break_reception(
    bus_pair, io_timeout_s: float
) -> None:
    tx, rx = bus_pair
    noise = [
        # Error frame: id carries error class bits (0x40 = bus-off), data carries details.
        can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)),
        can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4),
        # Ids no node on this bus knows: receivers must pass them through, not choke.
        can.Message(arbitration_id=0x7FF, data=b"\xff" * 8, is_extended_id=False),
        can.Message(arbitration_id=0x1FFFFFFF, data=b"\x00", is_extended_id=True),
    ]
    sentinel = can.Message(arbitration_id=0x555, data=b"\xaa\x55", is_extended_id=False)
    for msg in [*noise, sentinel]:
        tx.send(msg, timeout=io_timeout_s)

    got, before = _receive_until(rx, sentinel.arbitration_id, io_timeout_s)
    assert got is not None, f"sentinel lost after noise frames; received only {before}"
    assert bytes(got.data) == bytes(sentinel.data)

    remote = [m for m in before if m.is_remote_frame]
    assert len(remote) == 1 and remote[0].arbitration_id == 0x321 and remote[0].dlc == 4
    data = [m for m in before if not (m.is_remote_frame or m.is_error_frame)]
    unknown = sorted(m.arbitration_id for m in data)
    assert unknown == [0x7FF, 0x1FFFFFFF]
    # The kernel may refuse to forward user-sent error frames; if one arrives, it is flagged.
    for err in (m for m in before if m.is_error_frame):
        assert err.arbitration_id == 0x40

    # Reception still works after the noise.
    tx.send(can.Message(arbitration_id=0x556, data=b"\x01"), timeout=io_timeout_s)
    again, extra = _receive_until(rx, 0x556, io_timeout_s)
    assert again is not None and extra == []
