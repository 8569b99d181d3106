"""Small helpers shared by the test modules (bounded waits, free loopback ports, socket pairs
standing in for a CAN bus)."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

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


@contextmanager
def seqpacket() -> Iterator[tuple[socket.socket, socket.socket]]:
    """A connected pair standing in for a raw CAN socket and its peer (one frame a packet)."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


@contextmanager
def udp_pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    """Two UDP sockets on 127.0.0.1 standing in for a udp_multicast bus and its peer."""
    a, b = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s in (a, b):
            s.bind(("127.0.0.1", 0))
        yield a, b
    finally:
        a.close()
        b.close()


def recv_all(sock: socket.socket, limit: int = 1000) -> list[bytes]:
    out = []
    for _ in range(limit):
        try:
            out.append(sock.recv(4096, socket.MSG_DONTWAIT))
        except BlockingIOError:
            break
    return out


@contextmanager
def driver_on(kind: str, monkeypatch, **cfg) -> Iterator[tuple]:
    """A ValveDriver whose frames go through `kind`'s raw I/O ("socketcan" on a SEQPACKET
    pair, else udp_multicast records on a UDP pair), and the peer socket's frames (decoded with
    python-can's own functions): (driver, frames(), peer, ours)."""
    import os

    import can
    from can.interfaces.socketcan.socketcan import dissect_can_frame
    from can.interfaces.udp_multicast.utils import unpack_message

    from drivers import frame_io as fio
    from drivers.valve_driver import ValveBusConfig, ValveDriver

    pair = seqpacket() if kind == "socketcan" else udp_pair()
    with pair as (ours, peer):
        io = (fio.SocketcanIO(ours) if kind == "socketcan"
              else fio.UdpMulticastIO(ours, peer.getsockname()))
        monkeypatch.setattr("drivers.valve_driver.frame_io", lambda bus: io)

        def frames() -> list[can.Message]:
            out = []
            for w in recv_all(peer):
                if kind == "socketcan":
                    can_id, dlc, _, data = dissect_can_frame(w)
                    out.append(can.Message(arbitration_id=can_id, is_extended_id=False,
                                           dlc=dlc, data=data))
                else:
                    out.append(unpack_message(w, check=True))
            return out

        driver = ValveDriver(ValveBusConfig(**cfg), bus=can.Bus(interface="virtual",
                                                                channel=f"fio-{os.getpid()}"))
        try:
            yield driver, frames, peer, ours
        finally:
            driver._bus.shutdown()
