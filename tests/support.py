"""Small helpers shared by the test modules (bounded waits, free loopback ports)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

WAIT_S = 5.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    """Poll `pred` until it holds or `timeout_s` passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def assert_setpoint_frames_within(frames, limit: float, n_banks: int, context: object) -> None:
    """One cycle's setpoint frames and the vent after it (2 x (banks + gripper) can.Messages):
    each decodes with the DBC to pressures in [0, limit], limit <= 1.2 bar, with a valid CRC."""
    from drivers import protocol

    db = protocol.load_database()
    assert len(frames) == 2 * (n_banks + 1)
    for f in frames:
        decoded = db.get_message_by_frame_id(f.arbitration_id).decode(f.data)
        pressures = [v for k, v in decoded.items() if k == "Gripper" or k.startswith("P")]
        assert all(0.0 <= v <= limit <= 1.2 for v in pressures), (decoded, context)
        assert protocol.frame_crc(f.arbitration_id, f.data) == f.data[7]
