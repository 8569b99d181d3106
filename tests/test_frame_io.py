"""drivers.frame_io: the driver's own frame I/O on python-can's sockets says exactly what
python-can's Message API says, sends exactly what python-can would, and never lets a value
above the limit onto the wire.

SocketCAN is played by a SOCK_SEQPACKET socket pair (datagrams of 16 bytes, as a raw CAN
socket delivers them; this host kernel has no CAN), udp_multicast by unicast UDP on
127.0.0.1 (the records are the same; only the group differs). The real buses are in the
netns test below and in the vcan suite.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from support import assert_setpoint_frames_within, driver_on, recv_all, seqpacket, udp_pair

from drivers import frame_io as fio
from drivers import protocol
from drivers.valve_driver import ValveBusConfig, ValveDriver

REPO = Path(__file__).resolve().parents[1]
DB = protocol.load_database()
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
SO_DETACH_FILTER = 27  # <asm-generic/socket.h>

messages = st.builds(
    lambda ext, can_id, data, remote, error, fd: can.Message(
        arbitration_id=can_id if ext else can_id & 0x7FF, is_extended_id=ext,
        is_remote_frame=remote and not error and not fd, is_error_frame=error and not fd,
        is_fd=fd, data=data, check=False),
    ext=st.booleans(),
    can_id=st.one_of(st.integers(0x200, 0x3FF), st.integers(0, 0x1FFFFFFF)),
    data=st.binary(max_size=8),
    remote=st.booleans(),
    error=st.booleans(),
    fd=st.booleans(),
)


def message_view(msg: can.Message) -> tuple[int, int, bytes]:
    """What the driver gets for `msg` through python-can's own API (MessageIO)."""
    can_id, flags, data = fio.MessageIO(SimpleNamespace(recv=lambda timeout: msg)).recv()
    return can_id, flags, bytes(data)


# ---- SocketCAN ------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(msg=messages)
def test_a_raw_can_frame_reads_as_python_can_reads_it(msg: can.Message) -> None:
    if msg.is_fd:
        frame = build_can_frame(msg)
        assert len(frame) == fio.CANFD_MTU
        _, flags, _ = fio.parse_can_frame(frame)
        assert flags & fio.ODD  # an FD frame on a classic node's IDs is malformed
        return
    frame = build_can_frame(msg)
    raw_id = msg.arbitration_id | (CAN_EFF_FLAG if msg.is_extended_id else 0) \
        | (CAN_RTR_FLAG if msg.is_remote_frame else 0) | (CAN_ERR_FLAG if msg.is_error_frame else 0)
    frame = raw_id.to_bytes(4, sys.byteorder) + frame[4:]
    can_id, dlc, _, data = dissect_can_frame(frame)
    got = fio.parse_can_frame(frame)
    ref = can.Message(arbitration_id=can_id & fio.CAN_EFF_MASK,
                      is_extended_id=bool(can_id & CAN_EFF_FLAG),
                      is_remote_frame=bool(can_id & CAN_RTR_FLAG),
                      is_error_frame=bool(can_id & CAN_ERR_FLAG), dlc=dlc, data=data,
                      check=False)
    assert got == message_view(ref)


@pytest.mark.parametrize("n", [0, 1, 15, 17, 71, 73])
def test_a_datagram_that_is_no_can_frame_is_garbled(n: int) -> None:
    assert fio.parse_can_frame(bytes(n))[1] == fio.GARBLED


def test_socketcan_frames_are_the_bytes_python_can_builds() -> None:
    with seqpacket() as (ours, peer):
        io = fio.SocketcanIO(ours)
        f = io.tx_frame(0x220)
        f.data[:] = bytes(range(1, 9))
        io.send(f)
        (wire,) = recv_all(peer)
        ref = can.Message(arbitration_id=0x220, is_extended_id=False, data=bytes(range(1, 9)))
        assert wire == build_can_frame(ref)
        assert io.recv() is None  # nothing waiting: None, no exception
        peer.send(build_can_frame(ref))
        assert io.recv() == (0x220, 0, bytes(range(1, 9)))


def test_a_closed_raw_socket_raises_for_the_driver_to_count() -> None:
    with seqpacket() as (ours, _peer):
        io = fio.SocketcanIO(ours)
        f = io.tx_frame(0x220)
        ours.close()
        with pytest.raises(OSError):
            io.send(f)
        with pytest.raises(OSError):
            io.recv()


# ---- udp_multicast ------------------------------------------------------------------------

def test_an_empty_udp_socket_reads_none_a_record_reads_and_a_closed_one_raises() -> None:
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, peer.getsockname())
        assert [io.recv() for _ in range(3)] == [None] * 3  # the readiness poll: no exception
        node = fio.UdpMulticastIO(peer, ours.getsockname())  # another tag: not an echo
        f = node.tx_frame(0x230)
        f.data[:] = bytes(range(8))
        node.send(f)
        assert io.recv() == (0x230, 0, bytes(range(8)))
        assert io.recv() is None
        ours.close()
        with pytest.raises(OSError):
            io.recv()

def test_udp_records_are_python_cans_and_its_receivers_read_the_data() -> None:
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, peer.getsockname())
        f = io.tx_frame(0x228)
        f.data[:] = b"\x01\x02\x03\x04\x05\x06\x07\x08"
        io.send(f)
        (wire,) = recv_all(peer)
        msg = unpack_message(wire, check=True)
        ref = can.Message(timestamp=io.tag, arbitration_id=0x228, is_extended_id=False,
                          data=b"\x01\x02\x03\x04\x05\x06\x07\x08")
        assert wire == pack_message(ref)
        assert msg.equals(ref)


def test_the_kernel_drops_the_drivers_own_udp_frames_and_no_others() -> None:
    with udp_pair() as (ours, other):
        io = fio.UdpMulticastIO(ours, ours.getsockname())  # loops back, as the group does
        twin = fio.UdpMulticastIO(other, ours.getsockname())  # a second driver
        f, g, h = io.tx_frame(0x220), io.tx_frame(0x20), twin.tx_frame(0x220)
        assert io.kernel_filter
        assert len(f.buf) != len(g.buf)  # fixint vs uint16 identifier: two echo lengths
        io.send(f)
        io.send(g)
        twin.send(h)
        assert io.recv() == (0x220, 0, bytes(8))  # the other driver's: a foreign setpoint
        assert io.recv() is None


def test_where_the_kernel_takes_no_filter_the_echoes_are_dropped_on_reading() -> None:
    with udp_pair() as (ours, other):
        io = fio.UdpMulticastIO(ours, ours.getsockname())
        twin = fio.UdpMulticastIO(other, ours.getsockname())
        f, g = io.tx_frame(0x220), twin.tx_frame(0x220)
        ours.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
        io.send(f)
        twin.send(g)
        assert io.recv()[1] == fio.ECHO
        assert io.recv() == (0x220, 0, bytes(8))
        assert io.recv() is None


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(min_size=0, max_size=64), flip=st.integers(0, 63))
def test_the_echo_filter_drops_exactly_the_tagged_records(payload: bytes, flip: int) -> None:
    """Any datagram reaches the driver unless it has an echo length and the driver's tag at
    that length's place; the driver's own record with one byte changed anywhere in its tag
    reaches it too."""
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, ours.getsockname())
        own = bytes(io.tx_frame(0x220).buf)
        at = own.find(io._tag_bytes)
        near = bytearray(own)
        near[at + flip % 9] ^= 0x01 << (flip % 8)  # one bit of the tag (or its marker)
        for wire in (payload, bytes(near), own):
            peer.sendto(wire, ours.getsockname())
        got = recv_all(ours)
        dropped = len(payload) == len(own) and payload[at:at + 9] == io._tag_bytes
        assert got == ([] if dropped else [payload]) + [bytes(near)]


@settings(max_examples=300, deadline=None)
@given(msg=messages)
def test_a_udp_record_reads_as_python_can_reads_it(msg: can.Message) -> None:
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, peer.getsockname())
        wire = pack_message(msg)
        ref = unpack_message(wire)
        peer.sendto(wire, ours.getsockname())
        assert io.recv() == message_view(ref)


EXPECTED = (0x1A0, 0x2A5)  # frames the driver reads often, as the node's feedback and status

# Frames on an expected ID as a node packs them, and ones that only look alike.
expected_like = st.builds(
    lambda can_id, ts, data, ext, dlc, channel: can.Message(
        timestamp=ts, arbitration_id=can_id, is_extended_id=ext, data=data, dlc=dlc,
        channel=channel, check=False),
    can_id=st.sampled_from((*EXPECTED, 0x1A1)),
    ts=st.floats(allow_nan=True, allow_infinity=True),
    data=st.one_of(st.binary(min_size=8, max_size=8), st.binary(max_size=8)),
    ext=st.sampled_from([False, False, False, True]),
    dlc=st.sampled_from([None, None, None, 8, 7]),
    channel=st.sampled_from([None, None, None, "vcan0", 0]),
)


@settings(max_examples=400, deadline=None)
@given(msg=expected_like, flip=st.one_of(st.none(), st.tuples(st.integers(0, 200),
                                                                 st.integers(1, 255))))
def test_an_expected_frames_record_reads_as_python_can_reads_it(msg, flip) -> None:
    """Read off its bytes where it is python-can's ordinary record of the frame: the same
    (can_id, flags, data) as python-can's own decoding, for any timestamp and data, and for a
    record with any one byte changed (python-can's reading, or garbled where it has none)."""
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, peer.getsockname())
        for can_id in EXPECTED:
            io.expect(can_id)
        wire = bytearray(pack_message(msg))
        if flip is not None and flip[0] < len(wire):
            wire[flip[0]] ^= flip[1]
        try:
            want = message_view(unpack_message(bytes(wire)))
        except Exception:
            want = (0, fio.GARBLED, b"")
        peer.sendto(wire, ours.getsockname())
        assert io.recv() == want


def test_the_driver_expects_the_nodes_frames(monkeypatch) -> None:
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, peer.getsockname())
        monkeypatch.setattr("drivers.valve_driver.frame_io", lambda bus: io)
        drv = ValveDriver(ValveBusConfig(channel="expect", n_chambers=6),
                          bus=can.Bus(interface="virtual", channel="expect"))
        try:
            ids = protocol.node_ids(1, 6)
            got = {c for per_length in io._expected.values() for c, _, _ in per_length}
            assert got == {*ids.feedback, ids.gripper_feedback, ids.status}
        finally:
            drv.close()


@given(junk=st.binary(max_size=300))
@settings(max_examples=200, deadline=None)
def test_an_undecodable_datagram_is_garbled_never_raised(junk: bytes) -> None:
    with udp_pair() as (ours, peer):
        io = fio.UdpMulticastIO(ours, peer.getsockname())
        try:
            d = unpack_message(junk)
            ok = isinstance(d.arbitration_id, int)
        except Exception:
            ok = False
        got = io.parse(junk)
        assert ok or got[1] == fio.GARBLED


# ---- the driver on each -----------------------------------------------------------------

@pytest.mark.parametrize("kind", ["socketcan", "udp_multicast"])
@settings(max_examples=60, deadline=None)
@given(data=st.data(), n=st.integers(1, 13), limit=st.floats(0.0, 1.2))
def test_every_raw_frame_decodes_to_pressures_in_0_to_limit(
    kind: str, data: st.DataObject, n: int, limit: float,
) -> None:
    values = data.draw(hnp.arrays(np.float64, n, elements=st.floats(allow_nan=True,
                                                                    allow_infinity=True)))
    gripper = data.draw(st.floats(allow_nan=True, allow_infinity=True))
    with pytest.MonkeyPatch.context() as mp, \
            driver_on(kind, mp, n_chambers=n, limit_bar=limit) as (driver, frames, _, _):
        driver.write(values, gripper_bar=gripper)
        driver.vent()
        sent = frames()
    assert_setpoint_frames_within(sent, limit, protocol.n_banks(n), values)


@pytest.mark.parametrize("kind", ["socketcan", "udp_multicast"])
def test_the_driver_counts_raw_frames_as_on_python_cans_api(
    kind: str, monkeypatch: pytest.MonkeyPatch,
) -> None:
    with driver_on(kind, monkeypatch) as (driver, _, peer, ours):
        fb = DB.get_message_by_name(protocol.FEEDBACK_NAME.format(0))
        can_id = protocol.node_ids(1, 6).feedback[0]
        good = protocol.encode_reference(fb, {**{f"P{k}": 100 for k in range(6)},
                                              "AliveCounter": 0, "Vented": 0,
                                              "ReservedFlags": 0}, can_id)
        msgs = [can.Message(arbitration_id=can_id, is_extended_id=False, data=good),
                can.Message(arbitration_id=can_id, is_extended_id=False, data=good[:7]),
                can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)),
                can.Message(arbitration_id=can_id, is_extended_id=True, data=good)]
        for m in msgs:
            w = build_can_frame(m) if kind == "socketcan" else pack_message(m)
            if kind == "socketcan" and m.is_extended_id:
                w = (m.arbitration_id | CAN_EFF_FLAG).to_bytes(4, sys.byteorder) + w[4:]
            peer.sendto(w, ours.getsockname()) if kind == "udp_multicast" else peer.send(w)
        peer.sendto(b"\x01junk", ours.getsockname()) if kind == "udp_multicast" \
            else peer.send(b"\x01junk")
        driver.poll(0)
        c = driver.counters
        assert (c["rx_frames"], c["feedback_frames"], c["malformed_frames"],
                c["unknown_frames"]) == (5, 1, 2, 2)
        np.testing.assert_allclose(driver.measured_bar, 100 * driver._scale_bar)


def test_python_can_buses_get_the_io_they_can_take() -> None:
    bus = can.Bus(interface="virtual", channel=f"fio-{os.getpid()}")
    io = fio.frame_io(bus)
    assert isinstance(io, fio.MessageIO)
    assert io.note == "python-can Message API (no raw path for VirtualBus)"
    bus.shutdown()


def _udp_bus_shell(sock: object) -> can.BusABC:
    """A UdpMulticastBus as frame_io sees one, without joining a group (no netns here)."""
    from can.interfaces.udp_multicast import UdpMulticastBus

    bus = object.__new__(UdpMulticastBus)
    bus._multicast = SimpleNamespace(_socket=sock, _send_destination=("239.74.163.2", 43113))
    return bus


def test_a_udp_multicast_bus_it_cannot_read_raw_says_why_it_is_on_the_slow_path(
        monkeypatch) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        assert fio.frame_io(_udp_bus_shell(sock)).note == "udp_multicast raw records"
        io = fio.frame_io(_udp_bus_shell(None))
        assert isinstance(io, fio.MessageIO) and "has no socket" in io.note

        def moved(self, can_id):
            raise ValueError("python-can's udp_multicast record layout is not the one expected")

        monkeypatch.setattr(fio.UdpMulticastIO, "record", moved)
        io = fio.frame_io(_udp_bus_shell(sock))
        assert isinstance(io, fio.MessageIO)
        assert io.note.endswith("(python-can's udp_multicast record layout is not the one "
                                "expected)")


_IN_NETNS = r"""
import time, numpy as np
from drivers.valve_driver import ValveBusConfig, ValveDriver, open_bus
G = "239.74.163.2"
d = ValveDriver(ValveBusConfig(interface="udp_multicast", channel=G))
peer = open_bus("udp_multicast", G)
d.write(np.array([0.1, 0.5, 1.3, np.nan, -1.0, 0.9]))
got, t_end = [], time.monotonic() + 5
while len(got) < 2 and time.monotonic() < t_end:
    m = peer.recv(0.1)
    if m is not None:
        got.append(m)
d.poll(0)
print(d.frame_io)
print(" ".join(bytes(m.data).hex() for m in got))
print(d.counters["rx_frames"], d.counters["foreign_setpoints"])
d.close(); peer.shutdown()
"""


def test_in_a_private_namespace_the_driver_takes_the_raw_udp_path() -> None:
    """The real udp_multicast bus: the fast path is the one taken with this python-can, a
    python-can peer reads the frames, and the driver's own echoes are not counted."""
    import shutil

    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("no unshare(1) / ip(8) here")
    argv = ["unshare", "-n"] if os.geteuid() == 0 else ["unshare", "-rn"]
    setup = "ip link set lo up && ip route add 224.0.0.0/4 dev lo &&"
    out = subprocess.run([*argv, "sh", "-c", f"{setup} exec {sys.executable} -c \"$0\"",
                          _IN_NETNS], cwd=REPO, capture_output=True, text=True, timeout=60)
    if "unshare failed" in out.stderr or "Operation not permitted" in out.stderr:
        pytest.skip(f"this host allows no network namespace: {out.stderr.strip()}")
    assert out.returncode == 0, out.stderr
    kind, frames, counts = out.stdout.strip().splitlines()
    assert kind == "udp_multicast raw"
    # 0.1, 0.5, 1.2 (clipped), 0, 0, 0.9 bar on bank 0; the gripper at 0
    bank, _gripper = frames.split()
    decoded = DB.get_message_by_frame_id(protocol.node_ids(1, 6).setpoint[0]).decode(
        bytes.fromhex(bank))
    assert [round(decoded[f"P{k}"], 2) for k in range(6)] == [0.1, 0.5, 1.2, 0.0, 0.0, 0.9]
    assert counts == "0 0"  # its own two frames came back and were dropped as echoes
