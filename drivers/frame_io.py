"""The valve driver's frames on the bus, every cycle, with nothing built per frame.

python-can opens, configures and closes every bus (interface names, the network-namespace
check, socket options). Its per-frame `Message` API is another matter on the real-time path:
building, packing and logging a `Message` per frame, and a `select` before every send and
receive, cost more than the rest of a control cycle on a small host (one cycle's write + poll
on udp_multicast: 133 us median through the Message API, 49 us this way, back to back; 192 and
89 us after a 1.8 ms sleep: benchmarks/bench_frame_io.py). So for the two interfaces this
project runs on, the driver then reads and writes python-can's own socket with frames laid out
once:

- socketcan: `struct can_frame` (16 bytes, <linux/can.h>), laid out as python-can builds it;
- udp_multicast: python-can's msgpack record of the frame, packed once by python-can itself,
  of which only the 8 data bytes change. Its timestamp field, which python-can's receivers
  replace with their own receive time, carries a tag of this driver, so the echo of its own
  frames (udp_multicast loops every datagram back to its sender) is dropped, as SocketCAN
  never delivers them: by a classic BPF filter on the socket, so the kernel never queues
  them (two fewer receive calls a cycle), and by the same check in `recv` where the kernel
  takes no filter. A record of a frame the driver expects (`expect`) that python-can packed
  as it packs an ordinary 8-byte frame is read off its bytes: it equals python-can's record
  of that frame everywhere but its timestamp and its data, so decoding it would give exactly
  those. Any other record goes through python-can's `unpack_message`.

Every other interface (python-can's in-process `virtual`, vendor drivers) goes through
`bus.send` / `bus.recv` (`MessageIO`). All three give the driver the same per received frame:
(can_id, flags, data); sends raise what the socket or python-can raises, for the driver to
count.
"""

from __future__ import annotations

import ctypes
import os
import select
import socket
import struct

import can
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

try:  # python-can's raw CAN frame layout (Linux)
    from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame
except ImportError:
    build_can_frame = dissect_can_frame = None

FRAME_BYTES = 8  # the protocol's frames are classic CAN, 8 data bytes

# Flags of a received frame.
EXTENDED = 1  # 29-bit identifier
ERROR = 2  # an error frame: can_id holds the error class bits
ODD = 4  # remote, CAN FD, or a DLC that is not its data length
GARBLED = 8  # not a CAN frame at all (an undecodable datagram)
ECHO = 16  # this driver's own frame, back from a bus that loops frames to their sender

# <linux/can.h>
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_MTU, CANFD_MTU = 16, 72

_NOTHING = (0, GARBLED, b"")
_ECHO = (0, ECHO, b"")

# <linux/filter.h>: classic BPF on a UDP socket sees the datagram from its UDP header on.
SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
UDP_HEADER = 8
_LD_LEN, _LD_B, _LD_W, _JEQ, _RET = 0x80, 0x30, 0x20, 0x15, 0x06
_ACCEPT, _DROP = 0xFFFFFFFF, 0


class TxFrame:
    """One outgoing frame's buffer: the encoder writes `data` (8 bytes) in place."""

    __slots__ = ("at", "buf", "can_id", "data", "msg")

    def __init__(self, can_id: int, buf: bytearray, at: int, msg: can.Message | None = None):
        self.can_id = can_id
        self.buf = buf  # what goes on the wire (MessageIO: msg.data)
        self.at = at  # where the data bytes are in buf
        self.data = memoryview(buf)[at:at + FRAME_BYTES]
        self.msg = msg


class MessageIO:
    """python-can's own send/recv: any interface."""

    kind = "python-can"

    def __init__(self, bus: can.BusABC, why: str = "") -> None:
        self.bus = bus
        # Why this bus goes through python-can's Message API (a Message per frame, several
        # times the cost of a raw path): said once, in the daemon's start-up notes.
        self.note = f"{self.kind} Message API ({why or f'no raw path for {type(bus).__name__}'})"

    def tx_frame(self, can_id: int) -> TxFrame:
        # python-can serialises msg.data inside send() (socketcan packs it, virtual copies
        # it), so one Message per ID is reused every cycle.
        msg = can.Message(arbitration_id=can_id, is_extended_id=False,
                          data=bytearray(FRAME_BYTES))
        return TxFrame(can_id, msg.data, 0, msg)

    def send(self, f: TxFrame) -> None:
        self.bus.send(f.msg, timeout=0.0)  # never block the control cycle

    def expect(self, can_id: int) -> None:
        """Nothing to prepare: python-can reads every frame."""

    def recv(self) -> tuple[int, int, bytes | bytearray] | None:
        msg = self.bus.recv(0.0)
        return None if msg is None else message_view(msg)


def message_view(msg: can.Message) -> tuple[int, int, bytes | bytearray]:
    """(can_id, flags, data) of a python-can Message."""
    data = msg.data
    if msg.is_error_frame:
        return msg.arbitration_id, ERROR, data
    flags = EXTENDED if msg.is_extended_id else 0
    if msg.is_remote_frame or msg.is_fd or msg.dlc != len(data):
        flags |= ODD
    return msg.arbitration_id, flags, data


def readiness(sock: socket.socket):
    """`ready(0)`: a non-blocking test that `sock` has a frame (or an error) to read.

    Most cycles find none, and a receive that finds none raises BlockingIOError: that
    exception costs several times the system call after the loop's idle time (python
    benchmarks/bench_frame_io.py). A poll object answers with an empty list instead; a
    closed or failed socket still reports, so the receive that follows raises as before.
    """
    poller = select.poll()
    poller.register(sock.fileno(), select.POLLIN)
    return poller.poll


class SocketcanIO:
    """A bound raw CAN socket (python-can's SocketcanBus.socket)."""

    kind = "socketcan raw"
    note = "socketcan raw frames"

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._rx = bytearray(CANFD_MTU)
        self._view = memoryview(self._rx)
        self._dontwait = socket.MSG_DONTWAIT
        self._ready = readiness(sock)

    def tx_frame(self, can_id: int) -> TxFrame:
        buf = bytearray(build_can_frame(can.Message(arbitration_id=can_id, is_extended_id=False,
                                                    data=bytes(FRAME_BYTES))))
        return TxFrame(can_id, buf, 8)

    def send(self, f: TxFrame) -> None:
        if self.sock.send(f.buf, self._dontwait) != CAN_MTU:
            raise can.CanOperationError("Transmit buffer full")

    def expect(self, can_id: int) -> None:
        """Nothing to prepare: every raw frame is read the same way."""

    def recv(self) -> tuple[int, int, bytes] | None:
        if not self._ready(0):
            return None
        try:
            n = self.sock.recv_into(self._rx, CANFD_MTU, self._dontwait)
        except BlockingIOError:
            return None
        return parse_can_frame(self._view[:n])


def parse_can_frame(frame) -> tuple[int, int, bytes]:
    """(can_id, flags, data) of a raw `struct can_frame` / `canfd_frame`, read by python-can's
    own `dissect_can_frame`."""
    n = len(frame)
    if n != CAN_MTU and n != CANFD_MTU:
        return _NOTHING
    raw_id, dlc, _, data = dissect_can_frame(frame)
    can_id, data = raw_id & CAN_EFF_MASK, bytes(data)
    if raw_id & CAN_ERR_FLAG:
        return can_id, ERROR, data
    flags = EXTENDED if raw_id & CAN_EFF_FLAG else 0
    if raw_id & CAN_RTR_FLAG or n == CANFD_MTU or dlc != len(data):
        flags |= ODD
    return can_id, flags, data


class UdpMulticastIO:
    """python-can's udp_multicast socket, with python-can's msgpack frame records."""

    kind = "udp_multicast raw"
    note = "udp_multicast raw records"

    def __init__(self, sock: socket.socket, destination: tuple, max_bytes: int = 4096) -> None:
        self.sock = sock
        self.destination = destination
        self._rx = bytearray(max_bytes)
        self._view = memoryview(self._rx)
        self._dontwait = socket.MSG_DONTWAIT
        self._ready = readiness(sock)
        # The tag in our records' timestamp: a finite double no other driver picks.
        self.tag = float(int.from_bytes(os.urandom(6), "little") | 1) + os.getpid() * 2.0**-20
        self._tag_bytes = b"\xcb" + struct.pack(">d", self.tag)
        self._echo: dict[int, int] = {}  # record length -> offset of the tag in it
        # record length -> (can_id, its record's fixed parts, where its data is) per ID
        self._expected: dict[int, list[tuple[int, tuple, int]]] = {}
        self.kernel_filter = False  # the kernel drops our echoes before they are queued

    def record(self, can_id: int) -> tuple[bytearray, int, int]:
        """python-can's record of an 8-byte frame on `can_id` with this driver's tag, zero
        data, and where its data and its tag are. ValueError if python-can's layout is not
        the one expected."""
        mark = bytes(range(0xA0, 0xA0 + FRAME_BYTES))  # found once in the packed record
        record = bytearray(pack_message(can.Message(
            timestamp=self.tag, arbitration_id=can_id, is_extended_id=False, data=mark)))
        at = record.find(b"\xc4\x08" + mark) + 2  # msgpack bin 8 of length 8
        tag_at = record.find(self._tag_bytes)
        if at < 2 or tag_at < 0 or record.count(mark) != 1:
            raise ValueError("python-can's udp_multicast record layout is not the one expected")
        record[at:at + FRAME_BYTES] = bytes(FRAME_BYTES)
        return record, at, tag_at

    def expect(self, can_id: int) -> None:
        """Frames on `can_id` (standard, 8 bytes) will be read often: match their records
        against python-can's own record of such a frame."""
        record, at, tag_at = self.record(can_id)
        stamp = tag_at + 1  # the 8 bytes of the timestamp's value (after its 0xcb marker)
        if not stamp + 8 <= at:  # python-can puts the timestamp first
            return
        fixed = ((0, bytes(record[:stamp])), (stamp + 8, bytes(record[stamp + 8:at])),
                 (at + FRAME_BYTES, bytes(record[at + FRAME_BYTES:])))
        self._expected.setdefault(len(record), []).append((can_id, fixed, at))

    def expected_records(self) -> list[tuple[int, bytes, int, int]]:
        """(can_id, its record with zeros where the timestamp's value and the data are, where
        they are) of each expected frame: `recv` reads any datagram equal to it elsewhere as
        that frame."""
        out = []
        for per_length in self._expected.values():
            for can_id, ((_, f0), (a1, f1), (a2, f2)), data_at in per_length:
                out.append((can_id, f0 + bytes(a1 - len(f0)) + f1 + bytes(a2 - a1 - len(f1))
                            + f2, len(f0), data_at))
        return out

    def tx_frame(self, can_id: int) -> TxFrame:
        record, at, tag_at = self.record(can_id)
        self._echo[len(record)] = tag_at
        self.kernel_filter = attach_filter(self.sock, echo_filter(self._echo, self._tag_bytes))
        return TxFrame(can_id, record, at)

    def send(self, f: TxFrame) -> None:
        self.sock.sendto(f.buf, self._dontwait, self.destination)

    def recv(self) -> tuple[int, int, bytes] | None:
        if not self._ready(0):
            return None
        try:
            n = self.sock.recv_into(self._rx, 0, self._dontwait)
        except BlockingIOError:
            return None
        view = self._view
        at = self._echo.get(n)
        if at is not None and view[at:at + 9] == self._tag_bytes:
            return _ECHO  # our own frame back: skipped, as SocketCAN never delivers it
        for can_id, fixed, data_at in self._expected.get(n, ()):
            (a0, f0), (a1, f1), (a2, f2) = fixed
            if view[a0:a0 + len(f0)] == f0 and view[a1:a1 + len(f1)] == f1 and \
                    view[a2:n] == f2:
                return can_id, 0, bytes(view[data_at:data_at + FRAME_BYTES])
        return self.parse(view[:n])

    def parse(self, record) -> tuple[int, int, bytes]:
        """(can_id, flags, data) of one udp_multicast record, read by python-can's own
        `unpack_message`."""
        try:
            return message_view(unpack_message(record))
        except Exception:  # not a record python-can wrote: hostile or garbled
            return _NOTHING


def echo_filter(echo: dict[int, int], tag: bytes) -> list[tuple[int, int, int, int]]:
    """A classic BPF program (code, jt, jf, k) that drops a datagram of one of `echo`'s
    record lengths carrying `tag` at that length's offset, and accepts every other."""
    words = [(_LD_B, tag[0])] + [(_LD_W, int.from_bytes(tag[i:i + 4], "big")) for i in (1, 5)]
    prog: list[tuple[int, int, int, int]] = [(_LD_LEN, 0, 0, 0)]
    per_length = 1 + 2 * len(words)
    n_accept = 1 + per_length * len(echo)  # index of the final accept
    for length, at in echo.items():
        start = len(prog)
        # A still holds the length here: a mismatch goes on to the next length.
        prog.append((_JEQ, 0, per_length - 1, UDP_HEADER + length))
        for i, (load, value) in enumerate(words):
            offset = UDP_HEADER + at + (0 if i == 0 else 1 + 4 * (i - 1))
            prog.append((load, 0, 0, offset))
            here = len(prog)
            last = i == len(words) - 1
            # Matched every part: drop (one past the accept, here + 1 + jt); else accept.
            jt = n_accept - here if last else 0
            prog.append((_JEQ, jt, n_accept - here - 1, value))
        assert len(prog) - start == per_length
    prog += [(_RET, 0, 0, _ACCEPT), (_RET, 0, 0, _DROP)]
    if n_accept + 1 > 0xFF:  # jumps are 8-bit
        raise ValueError(f"too many echo lengths for one filter: {len(echo)}")
    return prog


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8),
                ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(_SockFilter))]


def attach_filter(sock: socket.socket, prog: list[tuple[int, int, int, int]]) -> bool:
    """Attach (or replace) a classic BPF program on `sock`; False where the kernel or the
    platform takes none (the caller keeps its own check either way)."""
    insns = (_SockFilter * len(prog))(*prog)
    fprog = _SockFprog(len(prog), insns)
    try:  # the kernel copies the program: the buffers need not outlive the call
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, bytes(fprog))
    except OSError:
        return False
    return True


def frame_io(bus: can.BusABC) -> MessageIO | SocketcanIO | UdpMulticastIO:
    """The cheapest way to this bus's frames that keeps python-can's semantics."""
    try:
        from can.interfaces.socketcan import SocketcanBus

        if isinstance(bus, SocketcanBus) and bus.channel and build_can_frame is not None \
                and bus.protocol != can.CanProtocol.CAN_FD:
            return SocketcanIO(bus.socket)
    except ImportError:  # not Linux
        pass
    from can.interfaces.udp_multicast import UdpMulticastBus

    if isinstance(bus, UdpMulticastBus):  # FD or not: each record says what it carries
        mc = getattr(bus, "_multicast", None)
        sock = getattr(mc, "_socket", None)
        dest = getattr(mc, "_send_destination", None)
        if not (isinstance(sock, socket.socket) and isinstance(dest, tuple)):
            return MessageIO(bus, "python-can's udp_multicast bus has no socket where this "
                                  "driver looks for one (a python-can version it was not "
                                  "written for)")
        io = UdpMulticastIO(sock, dest)
        try:
            io.record(0)  # python-can's record still has the layout expected
        except ValueError as e:
            return MessageIO(bus, str(e))
        return io
    return MessageIO(bus)
