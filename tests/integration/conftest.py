"""Fixtures for the `vcan`-marked suite: a usable SocketCAN vcan0 or a skip saying how to get one.

The suite runs either on the host's vcan0 or inside a qemu guest booted by `.ci/vcan/run`
(which sets SOFTARM_VCAN_GUEST=1). Under that software emulation Python is ~20x slower, so
tests must wait on events with the generous `io_timeout_s`, never assert on wall-clock time.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

VCAN_CHANNEL = "vcan0"

ENABLE_HINT = (
    "run the vcan suite with `.ci/vcan/run` (uses the host's vcan0, else boots a qemu guest), "
    "or create vcan0 as root: `modprobe vcan && ip link add dev vcan0 type vcan && "
    "ip link set up vcan0`"
)

# Seconds to wait for one expected I/O event (a frame, a sample, a reply).
_IO_TIMEOUT_HOST_S = 10.0
_IO_TIMEOUT_GUEST_S = 120.0


def in_vcan_guest() -> bool:
    """True inside the emulated guest, where wall-clock assertions are meaningless."""
    return os.environ.get("SOFTARM_VCAN_GUEST", "") == "1"


def vcan_unusable_reason(channel: str = VCAN_CHANNEL) -> str | None:
    """Why a SocketCAN raw socket on `channel` cannot be used here, or None if it can."""
    import socket

    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        import can

        bus = can.Bus(interface="socketcan", channel=channel)
    except (OSError, can.CanError) as exc:
        return f"cannot open SocketCAN {channel}: {exc}"
    bus.shutdown()
    return None


@pytest.fixture(scope="session")
def vcan_guest() -> bool:
    """Whether the suite runs in the slow emulated guest."""
    return in_vcan_guest()


@pytest.fixture(scope="session")
def io_timeout_s() -> float:
    """Upper bound in seconds to wait for one expected event; large in the emulated guest."""
    return _IO_TIMEOUT_GUEST_S if in_vcan_guest() else _IO_TIMEOUT_HOST_S


@pytest.fixture(scope="session")
def vcan_channel() -> Iterator[str]:
    """The SocketCAN channel name ("vcan0") when usable in this process, else a skip."""
    reason = vcan_unusable_reason(VCAN_CHANNEL)
    if reason is not None:
        pytest.skip(f"{reason}; {ENABLE_HINT}")
    yield VCAN_CHANNEL
