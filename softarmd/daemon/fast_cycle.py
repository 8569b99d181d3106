"""The real-time core's cycle in one foreign call (fast_cycle.c), where nothing unusual
happened since the last one.

Most cycles of the core bring nothing but what the loop expects: the node's feedback and
heartbeat frames (100 and 20 Hz), a mocap frame (120 Hz, one every 4 cycles at 500 Hz), or
nothing at all. The interpreter's part of such a cycle (reading the inputs, checking the
limits, encoding and sending) cost most of its time. `softarm_fast_cycle` makes it in C:

  read    the node's frames that `ValveDriver._handle` takes without a complaint (good CRC and
          fields, the records or raw frames the driver expects), decoded as it decodes them;
          the mocap seqlock as `ShmMocapSource` reads it, a complete new frame as
          `MocapInput.read` takes it and given to the estimator as `add_sample` gives it
          (FC_ANSWERED: the loop notes its latencies after the send)
  update  every limit of `ControlLoop._check_limits`, the trajectory's end, the estimator's
          preparation and the compiled cycle step (law, commit)
  write   the setpoint frames encoded into their wire buffers and sent, `ValveDriver.write`'s
          rules, and the pressure-tracking test

A command, any other datagram (left queued), a limit out of bounds or the trajectory's end
return FC_SLOW, with nothing done or with the frames read so far (FC_CHANGED), and the loop
makes the cycle in Python as always: the driver's poll reads on where the C code stopped.

The C code reads the loop's state from structs the loop fills in after every cycle it made
itself (`push`); the state the C code changes (the streams' alive counters, the gripper's
schedule, the node's last frames and counters, the estimator's last instant) stays in those
structs until the loop needs it (`pull`, before any cycle, vent or counter report of its
own). Where a sample still waits in the estimator (only after a cycle that raised midway) the
C code leaves the cycle to the loop. What it cannot report itself (a failed send, a
non-finite law output, a pressure-tracking miss) it returns as bits, which the loop turns
into counters, faults and events. tests/test_fast_cycle.py holds a core with it to one
without, cycle by cycle.

Only for the raw socket paths of drivers/frame_io.py (SocketCAN raw frames, udp_multicast
records over IPv4) and with a C compiler; every other bus, and the core in a thread, keep the
interpreter's cycle.
"""

from __future__ import annotations

import ctypes
import os
import socket
import struct
from pathlib import Path
from typing import TYPE_CHECKING

import can
import numpy as np

from drivers.crc8 import TABLE as CRC_TABLE
from drivers.frame_io import SocketcanIO, UdpMulticastIO
from drivers.protocol import MAX_BANKS
from drivers.valve_driver import ValveDriver
from softarmd.daemon.loop import NODE_GRACE_CYCLES
from softarmd.daemon.mocap_input import FROZEN_FRAMES
from softarmd.daemon.states import State
from softarmd.model.codegen import c_function

if TYPE_CHECKING:
    from softarmd.daemon.core import CoreLoop

_SOURCE = Path(__file__).with_name("fast_cycle.c")
FC_SLOW, FC_DONE, FC_TX_FAILED, FC_NONFINITE, FC_TRACK_BAD, FC_TRACK_RESET = 0, 1, 2, 4, 8, 16
FC_CHANGED = 64  # frames were read: the struct holds newer state than the driver
FC_ANSWERED = 128  # a new mocap frame went to the estimator: the loop notes its latencies
MAX_RX, MAX_BODIES = 10, 16
RX_COUNTERS = ("rx_frames", "feedback_frames", "heartbeats", "sequence_errors")
FC_UDP, FC_SOCKETCAN = 1, 2
MAX_STREAMS = MAX_BANKS + 1  # the banks and the gripper
SHORT_SEND = -1  # a SocketCAN send that took less than a frame
_ll, _d, _p = ctypes.c_longlong, ctypes.c_double, ctypes.c_void_p


class Stream(ctypes.Structure):
    _fields_ = [("buf", _p), ("len", _ll), ("data", _ll), ("seed", _ll), ("start", _ll),
                ("count", _ll), ("counter", _ll), ("err", _ll)]


class Tx(ctypes.Structure):
    _fields_ = [("kind", _ll), ("fd", _ll), ("dest", ctypes.c_uint8 * 128), ("dest_len", _ll),
                ("limit_bar", _d), ("scale_bar", _d), ("limit_raw", _ll), ("n_banks", _ll),
                ("s", Stream * MAX_STREAMS), ("grip_every", _ll), ("grip_wait", _ll),
                ("grip_burst", _ll), ("grip_sent", _d), ("node_vented", _ll), ("sent_ok", _ll),
                ("crc", ctypes.c_uint8 * 256)]


class RxStream(ctypes.Structure):
    _fields_ = [("can_id", _ll), ("kind", _ll), ("seed", _ll), ("bank", _ll), ("start", _ll),
                ("count", _ll), ("last_counter", _ll), ("record", _p), ("record_len", _ll),
                ("stamp_at", _ll), ("data_at", _ll)]


class Rx(ctypes.Structure):
    _fields_ = [("n", _ll), ("s", RxStream * MAX_RX), ("measured_bar", _p),
                ("measured_gripper_bar", _d), ("scale_bar", _d), ("feedback_ns", _ll * MAX_BANKS),
                ("n_banks", _ll), ("heartbeat_ns", _ll), ("status", ctypes.c_uint8 * 8),
                ("status_new", _ll), ("n_states", _ll), ("n_reasons", _ll), ("version", _ll),
                *((name, _ll) for name in RX_COUNTERS), ("max_frames", _ll),
                ("buf", ctypes.c_uint8 * 4096)]


class Mocap(ctypes.Structure):
    _fields_ = [("frame", _p), ("frame_len", _ll), ("retries", _ll), ("scratch", _p),
                ("good", _p), ("off_pos", _ll), ("off_quat", _ll), ("off_t", _ll),
                ("off_seq", _ll), ("off_rx", _ll), ("nb", _ll), ("torn", _ll), ("pos", _p),
                ("quat", _p), ("t_ns", _p), ("seq", _p), ("rx", _p), ("last_frame_t_ns", _ll),
                ("last_frame_rx_ns", _ll), ("frames", _ll), ("partial", _ll),
                ("identical", _ll), ("frozen_frames", _ll),
                ("prev_pose", ctypes.c_uint8 * (MAX_BODIES * 7 * 8)),
                ("prev_len", _ll), ("est_quat", _p), ("est_tip_w", _p), ("tip_samples", _ll),
                ("last_source_ns", _ll), ("max_gap_s", _d)]


class Cycle(ctypes.Structure):
    _fields_ = [("step", _p), ("step_arg", _p), ("tx", ctypes.POINTER(Tx)),
                ("rx", ctypes.POINTER(Rx)), ("mocap", ctypes.POINTER(Mocap)),
                ("cmd_head", _p), ("cmd_tail", _p), ("mocap_seq", _p), ("mocap_last_seq", _ll),
                ("ok", _ll), ("state", _ll), ("grace_cycle", _ll), ("stale_s", _d),
                ("heartbeat_s", _d), ("tol_bar", _d), ("t0_ns", _ll), ("duration_s", _d),
                ("est_samples", _ll), ("t_uv", _ll), ("t_tip", _ll), ("est_ctl", _p),
                ("est_at", _ll),
                ("est_pending", _ll), ("est_held", _ll),
                ("p_cmd", _p), ("zero", _p), ("worst", _p), ("tracking_bad", _ll),
                ("live", _ll), ("took_frame", _ll), ("cycles", _ll)]


def _library():
    fast = c_function("fast_cycle", _SOURCE, "softarm_fast_cycle",
                      (_p, _ll, _ll, _ll), ctypes.c_int)
    if fast is None:
        return None
    tx = c_function("fast_cycle", _SOURCE, "softarm_tx_write", (_p, _p, _d), ctypes.c_int)
    sizes = c_function("fast_cycle", _SOURCE, "softarm_fast_cycle_sizes", (_p,), None)
    got = (_ll * 4)()
    sizes(got)
    want = (ctypes.sizeof(Cycle), ctypes.sizeof(Tx), ctypes.sizeof(Rx), ctypes.sizeof(Mocap))
    if tuple(got) != want:  # a field added on one side only: never call it
        raise ValueError(f"fast_cycle.c's structs are {tuple(got)} bytes, their mirrors "
                           f"{want}")
    return fast, tx


def sockaddr(destination: tuple) -> bytes | None:
    """The `struct sockaddr_in` of an IPv4 (host, port); None for any other address."""
    if len(destination) != 2:
        return None
    try:
        addr = socket.inet_aton(destination[0])
    except (OSError, TypeError):
        return None
    return struct.pack("=H", socket.AF_INET) + struct.pack(">H", destination[1]) + addr + \
        bytes(8)


def why_not_raw(drv: ValveDriver) -> str | None:
    """Why C code cannot send this driver's frames, or None."""
    io = drv.raw_io
    if io is None:
        return f"the bus goes through python-can's Message API ({drv.frame_io})"
    if isinstance(io, UdpMulticastIO) and sockaddr(io.destination) is None:
        return f"the udp_multicast destination {io.destination!r} is not IPv4"
    if len(drv.tx_plan()) > MAX_STREAMS:
        return f"more than {MAX_STREAMS - 1} banks"
    return None


class SetpointTx:
    """The driver's setpoint streams as fast_cycle.c sends them (`softarm_tx_write`), with
    the state they carry taken from the driver (`push`) and given back (`pull`)."""

    def __init__(self, drv: ValveDriver) -> None:
        if (why := why_not_raw(drv)) is not None:
            raise ValueError(f"no raw setpoint path: {why}")
        lib = _library()
        if lib is None:
            raise ValueError("no C compiler")
        self._write = lib[1]
        self.drv = drv
        io = drv.raw_io
        t = self.t = Tx()
        self._ptr = ctypes.addressof(t)
        t.fd = io.sock.fileno()
        if isinstance(io, UdpMulticastIO):
            t.kind = FC_UDP
            addr = sockaddr(io.destination)
            t.dest[:len(addr)] = addr
            t.dest_len = len(addr)
        else:
            assert isinstance(io, SocketcanIO)
            t.kind = FC_SOCKETCAN
        t.limit_bar, t.limit_raw, t.scale_bar = drv.setpoint_limits
        t.crc[:] = CRC_TABLE
        plan = drv.tx_plan()
        t.n_banks = len(plan) - 1
        self._keep = []  # the wire buffers' ctypes views: alive as long as the struct
        for s, (frame, start, count, seed) in zip(t.s, plan, strict=False):
            view = (ctypes.c_char * len(frame.buf)).from_buffer(frame.buf)
            self._keep.append(view)
            s.buf, s.len, s.data = ctypes.addressof(view), len(frame.buf), frame.at
            s.seed, s.start, s.count = seed, start, count
        t.grip_every = drv.cfg.gripper_every
        self.n_streams = len(plan)
        self.live = False  # the struct holds newer stream state than the driver
        self.push()

    @property
    def address(self) -> int:
        return self._ptr

    def push(self) -> None:
        """The driver's stream state into the struct (after the driver wrote or vented), the
        struct's own first where it is newer."""
        self.pull()
        counters, wait, burst, sent = self.drv.tx_state()
        t = self.t
        for s, k in zip(t.s, counters, strict=False):
            s.counter = k
        t.grip_wait, t.grip_burst, t.grip_sent = wait, burst, sent
        t.node_vented = self.drv.node_reports_vented
        self.live = False

    def pull(self) -> None:
        """The struct's stream state back into the driver, and the frames it sent counted."""
        if not self.live:
            return
        t = self.t
        self.drv.set_tx_state([t.s[i].counter for i in range(self.n_streams)], t.grip_wait,
                              t.grip_burst, t.grip_sent, t.sent_ok)
        t.sent_ok = 0
        self.live = False

    def count_failures(self) -> None:
        """The failed sends of the last write, counted by the driver as its own."""
        t = self.t
        for i in range(self.n_streams):
            err = t.s[i].err
            if err == SHORT_SEND:
                self.drv.count_tx_failure(can.CanOperationError("Transmit buffer full"))
            elif err:
                self.drv.count_tx_failure(OSError(err, os.strerror(err)))

    def write(self, pressures_bar: np.ndarray, gripper_bar: float = 0.0) -> bool:
        """`ValveDriver.write` in C, from Python (the tests; the core's cycle calls
        softarm_tx_write from C). False if a send failed (counted)."""
        p = np.ascontiguousarray(pressures_bar, dtype=np.float64)
        if p.shape != (self.drv.cfg.n_chambers,):
            raise ValueError(f"pressures_bar has shape {p.shape}")
        self.live = True
        ok = bool(self._write(self._ptr, p.ctypes.data, gripper_bar))
        if not ok:
            self.count_failures()
        return ok


class FeedbackRx:
    """The node's frames the driver expects, as fast_cycle.c reads them: a bank's or the
    gripper's feedback and NodeStatus whose CRC and fields are good (`ValveDriver._handle`'s
    rules); any other datagram stays queued for the driver's own poll. The state they change
    is taken from the driver (`push`) and given back (`pull`)."""

    def __init__(self, drv: ValveDriver) -> None:
        from drivers.protocol import PROTOCOL_VERSION, NodeState, VentReason
        from drivers.valve_driver import MAX_FRAMES_PER_POLL

        self.drv = drv
        io = drv.raw_io
        r = self.r = Rx()
        plan = drv.rx_plan()
        if len(plan) > MAX_RX:
            raise ValueError(f"more than {MAX_RX} expected streams")
        records = {} if not isinstance(io, UdpMulticastIO) else \
            {can_id: rest for can_id, *rest in io.expected_records()}
        self._keep = []
        for s, (can_id, kind, seed, bank, start, count) in zip(r.s, plan, strict=False):
            s.can_id, s.kind, s.seed, s.bank, s.start, s.count = (can_id, kind, seed, bank,
                                                                  start, count)
            if isinstance(io, UdpMulticastIO):
                if can_id not in records:  # python-can's record of it has its own layout
                    raise ValueError(f"no record layout for frames on {can_id:#x}")
                record, stamp_at, data_at = records[can_id]
                buf = ctypes.create_string_buffer(record, len(record))
                self._keep.append(buf)
                s.record, s.record_len = ctypes.addressof(buf), len(record)
                s.stamp_at, s.data_at = stamp_at, data_at
        r.n = len(plan)
        self._measured = drv.measured_bar  # written in place by the C code
        r.measured_bar = self._measured.ctypes.data
        r.scale_bar = drv.setpoint_limits[2]
        r.n_banks = len(drv.rx_state()[1])
        r.n_states, r.n_reasons, r.version = len(NodeState), len(VentReason), PROTOCOL_VERSION
        r.max_frames = MAX_FRAMES_PER_POLL
        self.live = False
        self.push()

    def push(self) -> None:
        self.pull()
        last, feedback, heartbeat, gripper = self.drv.rx_state()
        r = self.r
        for s, k in zip(r.s, last, strict=False):
            s.last_counter = k
        r.feedback_ns[:len(feedback)] = feedback
        r.heartbeat_ns, r.measured_gripper_bar = heartbeat, gripper
        self.live = False

    def pull(self, vented: bool | None = None) -> None:
        """Back into the driver; `vented`: the node's Vented flag as the C code left it."""
        if not self.live:
            return
        r = self.r
        counted = {name: getattr(r, name) for name in RX_COUNTERS}
        for name in RX_COUNTERS:
            setattr(r, name, 0)
        status = bytes(r.status) if r.status_new else None
        r.status_new = 0
        self.drv.set_rx_state([r.s[i].last_counter for i in range(r.n)],
                              list(r.feedback_ns[:r.n_banks]), r.heartbeat_ns,
                              r.measured_gripper_bar,
                              self.drv.node_reports_vented if vented is None else vented,
                              status, counted)
        self.live = False


class FastCycle:
    """`softarm_fast_cycle` on a CoreLoop's buffers and state (module docstring)."""

    def __init__(self, loop: CoreLoop) -> None:
        lib = _library()
        step = loop._step
        if lib is None:
            raise ValueError("no C compiler")
        if not step.compiled:
            raise ValueError("the cycle step is not compiled")
        self._fn = lib[0]
        self.tx = SetpointTx(loop.valves)
        self.rx = FeedbackRx(loop.valves)
        c = self.c = Cycle()
        self._ptr = ctypes.addressof(c)
        c.step = ctypes.cast(step._fn, _p).value
        c.step_arg = step._ptr
        c.tx = ctypes.pointer(self.tx.t)
        c.rx = ctypes.pointer(self.rx.r)
        self.m = self._mocap_struct(loop)
        c.mocap = ctypes.pointer(self.m)
        c.cmd_head, c.cmd_tail = loop.cmd.head.ctypes.data, loop.cmd.tail.ctypes.data
        c.mocap_seq = loop.shm_mocap.lock.seq.ctypes.data
        c.stale_s, c.heartbeat_s, c.tol_bar = loop.stale_s, loop.heartbeat_s, loop.tol_bar
        c.est_ctl = loop.estimator.control_inputs.ctypes.data
        c.p_cmd, c.zero = loop.p_cmd.ctypes.data, loop.zero.ctypes.data
        c.worst = step.worst.ctypes.data
        self._keep = (loop.cmd.head, loop.cmd.tail, loop.shm_mocap.lock.seq, loop.p_cmd,
                      loop.zero, step.worst, loop.estimator.control_inputs)
        self.push(loop)

    @staticmethod
    def _mocap_struct(loop: CoreLoop) -> Mocap:
        from softarmd.estimate.filter import MAX_GAP_S

        src, mocap = loop.shm_mocap, loop.mocap
        m = Mocap()
        lock = src.lock
        frame = lock.frame
        base = frame.ctypes.data
        scratch, good = src.buffers
        nb = loop.n_bodies
        if nb > MAX_BODIES:
            raise ValueError(f"more than {MAX_BODIES} mocap bodies")
        m.frame, m.frame_len, m.retries = base, frame.nbytes, lock.retries
        m.scratch, m.good = scratch.ctypes.data, good.ctypes.data
        m.off_pos, m.off_quat, m.off_t, m.off_seq, m.off_rx = (
            a.ctypes.data - base for a in lock.arrays)
        m.nb = nb
        outs = (mocap.pos, mocap.quat, mocap.t_ns, mocap.seq, mocap.rx_mono)
        for a, want in zip(outs, lock.arrays, strict=True):
            if a.dtype != want.dtype or a.shape != want.shape or not a.flags.c_contiguous:
                raise ValueError("the mocap input's arrays are not laid out as the frame's")
        m.pos, m.quat, m.t_ns, m.seq, m.rx = (a.ctypes.data for a in outs)
        quat, tip_w = loop.estimator.sample_inputs
        if quat.size != 4 * nb or tip_w.size != 3:
            raise ValueError("the estimator's inputs do not fit the mocap frame")
        m.est_quat, m.est_tip_w = quat.ctypes.data, tip_w.ctypes.data
        m.max_gap_s = MAX_GAP_S
        m.frozen_frames = FROZEN_FRAMES
        return m

    @property
    def call(self):
        """`call(address, now_ns, wall_ns, cycle)`: the C function itself, for the loop's
        cycle (no Python frame between): FC_SLOW (with FC_CHANGED: frames read first), or
        FC_DONE and its bits; FC_ANSWERED: a new mocap frame went to the estimator."""
        return self._fn

    @property
    def address(self) -> int:
        return self._ptr

    @property
    def cycles(self) -> int:
        """Cycles made in C."""
        return self.c.cycles

    def pull(self, loop: CoreLoop) -> None:
        """What the C cycles changed, back into the loop's objects."""
        c = self.c
        if not c.live:
            return
        c.live = 0
        self.tx.live = self.rx.live = True
        self.rx.pull(bool(self.tx.t.node_vented))  # the C code keeps the flag with the tx's
        self.tx.pull()
        m = self.m
        loop.shm_mocap.last_seq = c.mocap_last_seq
        loop.shm_mocap.torn = m.torn
        loop.mocap.set_state(m.last_frame_t_ns, m.last_frame_rx_ns, m.frames, m.partial,
                             m.identical, bytes(m.prev_pose[:m.prev_len]))

        def opt(v: int) -> int | None:
            return None if v < 0 else v

        loop.estimator.set_sample_state(c.est_samples, m.tip_samples, opt(c.t_uv), opt(c.t_tip),
                                        opt(m.last_source_ns), opt(c.est_at),
                                        bool(c.est_pending), bool(c.est_held))

    def push(self, loop: CoreLoop) -> None:
        """The loop's state into the struct: after every cycle the loop made itself, and
        whenever its state changed outside a cycle."""
        self.pull(loop)
        self.rx.push()
        self.tx.push()
        c = self.c
        st = loop.state
        c.state = int(st)
        c.grace_cycle = loop.state_since_cycle + NODE_GRACE_CYCLES
        self._push_mocap(loop)
        traj = loop.trajectory
        c.t0_ns = loop.t0_ns
        c.duration_s = traj.duration_s if traj is not None else 0.0
        c.tracking_bad = loop.tracking_bad
        step = loop._step
        running_ok = (traj is not None and step.trajectory is traj
                      and step.law_name == loop.controller.law)
        c.ok = st != State.INIT and (st != State.RUNNING or running_ok)

    def _push_mocap(self, loop: CoreLoop) -> None:
        """The frame held, the mocap input's counts and the estimator's samples."""
        c, m = self.c, self.m
        c.mocap_last_seq = loop.shm_mocap.last_seq
        m.torn = loop.shm_mocap.torn
        t_ns, rx_ns, frames, partial, identical, prev = loop.mocap.state()
        m.last_frame_t_ns, m.last_frame_rx_ns, m.frames = t_ns, rx_ns, frames
        m.partial, m.identical = partial, identical
        m.prev_len = len(prev)
        if prev:
            ctypes.memmove(m.prev_pose, prev, len(prev))
        samples, tips, t_uv, t_tip, last, at, pending, held = loop.estimator.sample_state()
        c.est_samples, m.tip_samples = samples, tips
        c.t_uv = -1 if t_uv is None else t_uv
        c.t_tip = -1 if t_tip is None else t_tip
        m.last_source_ns = -1 if last is None else last
        c.est_at = -1 if at is None else at
        c.est_pending, c.est_held = pending, held

    @property
    def answered(self) -> tuple[int, int]:
        """(source time, receipt) of the frame the last call gave the estimator."""
        m = self.m
        return m.last_frame_t_ns, m.last_frame_rx_ns
