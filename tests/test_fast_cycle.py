"""The core's quiet cycle in C (softarmd/daemon/fast_cycle.{c,py}) against the interpreter's.

The setpoint frames it encodes and sends are the driver's own, byte for byte, for any
pressures (NaN and inf included), gripper values and vents between writes, and never above
the wire limit; a core that makes its quiet cycles in C records the same cycles and sends the
same frames as one that makes all of them in Python, from the same inputs.
"""

from __future__ import annotations

import ctypes
import os
import socket
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import given, settings
from hypothesis import strategies as st
from support import driver_on, seqpacket, udp_pair

from drivers import frame_io as fio
from drivers import protocol
from drivers.valve_driver import ValveBusConfig, ValveDriver
from softarmd.daemon.fast_cycle import SetpointTx, _library, sockaddr
from softarmd.model.codegen import compiler

pytestmark = pytest.mark.skipif(compiler() is None, reason="needs a C compiler")

LIMIT = 1.2


def _pair(kind: str):
    return seqpacket() if kind == "socketcan" else udp_pair()


@contextmanager
def _driver(kind: str, mp: pytest.MonkeyPatch, n_chambers: int, limit_bar: float = LIMIT
            ) -> Iterator[tuple[ValveDriver, Callable[[], list[tuple[int, bytes]]], socket.socket]]:
    """A driver on `kind`'s raw I/O, the (can_id, data) of the frames its peer received, and
    the peer."""
    with driver_on(kind, mp, n_chambers=n_chambers, gripper_every=3,
                   limit_bar=limit_bar) as (drv, frames, peer, _):
        yield drv, lambda: [(m.arbitration_id, bytes(m.data)) for m in frames()], peer


pressure = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                     st.floats(min_value=-0.1, max_value=1.5),
                     st.sampled_from([0.0, -0.0, 1.2, 1.2000000001, 0.0025, 0.0075, 5e-324]))
# One step: a write (pressures, gripper value, the node's Vented flag) or a vent.
steps = st.lists(st.one_of(
    st.tuples(st.just("write"), st.lists(pressure, min_size=12, max_size=12),
              st.one_of(st.just(0.0), pressure), st.booleans()),
    st.just(("vent",))), min_size=1, max_size=25)


@pytest.mark.parametrize("kind", ["udp_multicast", "socketcan"])
@settings(max_examples=150, deadline=None)
@given(seq=steps, n_chambers=st.sampled_from([3, 6, 7, 12]), limit=st.sampled_from([0.5, LIMIT]))
def test_the_compiled_write_sends_the_drivers_frames_and_never_above_the_limit(
        kind: str, seq: list, n_chambers: int, limit: float) -> None:
    with pytest.MonkeyPatch.context() as mp, ExitStack() as stack:
        py, py_frames, _ = stack.enter_context(_driver(kind, mp, n_chambers, limit))
        cd, c_frames, _ = stack.enter_context(_driver(kind, mp, n_chambers, limit))
        tx = SetpointTx(cd)
        db = protocol.load_database()
        for step in seq:
            if step[0] == "vent":
                py.vent()
                tx.pull()
                cd.vent()
                tx.push()
            else:
                _, values, grip, vented = step
                p = np.array(values[:n_chambers])
                py.node_reports_vented = cd.node_reports_vented = vented
                tx.push()  # the Vented flag, as the core's push after a poll brings it
                py.write(p, grip)
                assert tx.write(p, grip)
            want, got = py_frames(), c_frames()
            assert got == want, step
            for can_id, data in got:
                decoded = db.get_message_by_frame_id(can_id).decode(data)
                assert all(0.0 <= v <= limit <= LIMIT for k, v in decoded.items()
                           if k == "Gripper" or k.startswith("P")), decoded
                assert protocol.frame_crc(can_id, data) == data[7]
        tx.pull()
        assert cd.tx_state() == py.tx_state() or _same_nan(cd.tx_state(), py.tx_state())
        assert cd.counters["tx_ok"] == py.counters["tx_ok"] > 0


def _same_nan(a: tuple, b: tuple) -> bool:
    return a[:3] == b[:3] and np.isnan(a[3]) and np.isnan(b[3])


def test_a_failed_send_is_counted_as_the_driver_counts_its_own(monkeypatch) -> None:
    with ExitStack() as stack:
        py, _, py_peer = stack.enter_context(_driver("socketcan", monkeypatch, 6))
        cd, _, c_peer = stack.enter_context(_driver("socketcan", monkeypatch, 6))
        tx = SetpointTx(cd)
        py_peer.close()
        c_peer.close()  # every send now fails (EPIPE)
        py.write(np.full(6, 0.5))
        assert not tx.write(np.full(6, 0.5))
        tx.pull()
        assert cd.counters == py.counters and py.counters["tx_errors"] == 2  # bank, gripper
        assert isinstance(cd.last_error, OSError) and cd.last_error.errno == py.last_error.errno
        assert cd.tx_state()[0] == py.tx_state()[0] == [0, 0]  # no frame left: no counter moved


def test_only_an_ipv4_destination_and_a_raw_path_are_taken() -> None:
    assert sockaddr(("239.74.163.3", 43113))[:2] == socket.AF_INET.to_bytes(2, "little")
    assert sockaddr(("ff15::1", 43113, 0, 0)) is None
    drv = ValveDriver(ValveBusConfig(channel=f"fc-msg-{os.getpid()}"))
    try:
        with pytest.raises(ValueError, match="Message API"):
            SetpointTx(drv)
    finally:
        drv.close()
    assert _library() is not None


# ---- the core's cycle, fast and not ---------------------------------------------------------

class PeerBus:
    """The node's side of a raw socket pair as a python-can bus (ValveNode's send/recv),
    logging every setpoint frame it receives."""

    def __init__(self, kind: str, peer: socket.socket, driver_addr: tuple | None) -> None:
        self.kind, self.peer, self.addr = kind, peer, driver_addr
        self.log: list[tuple[int, bytes]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.kind == "socketcan":
            self.peer.send(build_can_frame(msg))
        else:
            self.peer.sendto(pack_message(msg), self.addr)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        try:
            w = self.peer.recv(4096, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        if self.kind == "socketcan":
            can_id, dlc, _, data = dissect_can_frame(w)
            msg = can.Message(arbitration_id=can_id, is_extended_id=False, dlc=dlc, data=data)
        else:
            msg = unpack_message(w, check=True)
        self.log.append((msg.arbitration_id, bytes(msg.data)))
        return msg


@contextmanager
def _core(mp: pytest.MonkeyPatch, fast: bool | None, tag: str, kind: str = "udp_multicast",
          cfg=None):
    from sim_bus.valve_node import ValveNode
    from softarmd.daemon.config import DaemonConfig
    from softarmd.daemon.core import CoreLoop, CoreShape, build_layout, build_parts
    from softarmd.daemon.shm import Segment
    from softarmd.recording.layout import blank_record

    cfg = cfg or DaemonConfig.default()
    with _pair(kind) as (ours, peer):
        io = fio.SocketcanIO(ours) if kind == "socketcan" else \
            fio.UdpMulticastIO(ours, peer.getsockname())
        with mp.context() as m:
            m.setattr("drivers.valve_driver.frame_io", lambda bus: io)
            controller, estimator, valves = build_parts(
                cfg, can.Bus(interface="virtual", channel=f"fc-core-{tag}-{os.getpid()}"))
        shape = CoreShape(controller.n, controller.n_chambers, controller.r, 4096, 4096)
        seg = Segment(build_layout(shape))
        try:
            loop = CoreLoop(cfg, views=seg.v, valves=valves, controller=controller,
                            estimator=estimator, blank=blank_record(shape.cycle_layout())[()],
                            ppid=None, fast=fast)
            node = ValveNode(PeerBus(kind, peer, None if kind == "socketcan"
                                     else ours.getsockname()), n_chambers=6)
            yield loop, node
        finally:
            valves._bus.shutdown()
            seg.unlink()


def _pose(k: int, rng: np.random.Generator, loop) -> tuple[np.ndarray, np.ndarray]:
    """Base and segment tips of a gently bending arm, with mocap noise."""
    from softarmd.estimate.rotations import quat_from_rotvec, quat_multiply

    nb = loop.n_bodies
    base_q = tuple(loop.cfg.arm.base_to_world.quaternion_wxyz)
    quat = np.zeros((nb, 4))
    pos = np.zeros((nb, 3))
    for b in range(nb):
        bend = 0.2 * b * np.array([np.sin(0.01 * k), np.cos(0.013 * k), 0.0])
        quat[b] = quat_multiply(base_q, quat_from_rotvec(bend + rng.normal(0, 1e-3, 3)))
        pos[b] = loop.p_wb + loop.R_wb @ np.array([0.02 * b, 0.0, 0.13 * b])
        pos[b] += rng.normal(0, 2e-4, 3)
    return pos, quat


def _junk(k: int, ids) -> can.Message | None:
    """Now and then a frame the driver must count, not take: a feedback frame with a bad CRC,
    an unknown ID, a status frame of another protocol version, an extended ID."""
    data = bytearray(8)
    if k % 37 == 5:
        return can.Message(arbitration_id=ids.feedback[0], is_extended_id=False, data=data)
    if k % 53 == 7:
        return can.Message(arbitration_id=0x123, is_extended_id=False, data=data)
    if k % 71 == 9:
        data[6] = 0x70  # version 7
        data[7] = protocol.frame_crc(ids.status, data)
        return can.Message(arbitration_id=ids.status, is_extended_id=False, data=data)
    if k % 97 == 11:
        return can.Message(arbitration_id=ids.feedback[0], is_extended_id=True, data=data)
    return None


def _drive(loop, node, cycles: int, stuck_from: int | None = None,
           junk: bool = False, poison_at: int | None = None,
           hooks: dict | None = None) -> list[np.void]:
    """The same inputs every run: mocap every 4th cycle, the node stepped and reporting,
    arm at cycle 40, a circle at 60, from `stuck_from` on the node reporting 1.2 bar whatever
    it is told, and with `junk` frames the driver counts and drops; returns the records."""
    from softarmd.daemon.ops import Envelope
    from softarmd.trajectory import circle

    rng = np.random.default_rng(7)
    period = loop.period_ns
    mono0, wall0 = 10**12, 1_700_000_000 * 10**9
    clock = [mono0]
    loop.clock = lambda: clock[0]
    loop.wall_clock = lambda: clock[0] - mono0 + wall0
    loop.transition(loop.state.IDLE, "test")
    nb = loop.n_bodies
    seq = 0
    records: list[np.void] = []
    traj = circle("low")
    for k in range(cycles):
        now = mono0 + k * period
        clock[0] = now
        writing = None
        if k % 4 == 0:
            pos, quat = _pose(k, rng, loop)
            seq += 1
            stamp = now - mono0 + wall0 - 4_000_000
            frame = (pos, quat, np.full(nb, stamp), np.full(nb, seq), np.full(nb, now))
            if junk and k % 92 == 8:  # a writer caught mid-write when the cycle reads
                writing = loop.shm_mocap.lock.write_steps(frame)
                next(writing)
            elif junk and k % 36 == 12:  # one body of a later capture: a partial frame
                frame[2][-1] += 1_000_000
                loop.shm_mocap.lock.write(frame)
            else:
                loop.shm_mocap.lock.write(frame)
        node.step(now)
        measured = np.clip(node.setpoints_bar * 0.98, 0, None)
        if stuck_from is not None and k >= stuck_from:
            measured = np.full(6, 1.2)
        node.send_feedback(measured, now)
        if junk and (msg := _junk(k, node.ids)) is not None:
            node._bus.send(msg)
        if k == 40:
            loop.submit_envelope(Envelope(("arm",)))
        if k == 60:
            loop.submit_envelope(Envelope(("run", traj, traj.name, {})))
        if k == poison_at:  # the adapted parameters turn NaN: the law's output is not finite
            loop.controller.a_hat[:] = np.nan
        if hooks and k in hooks:
            hooks[k]()
        loop.tick(now, 0)
        if writing is not None:
            for _ in writing:  # the write completes after the cycle
                pass
        loop.recorder.ring.drain(lambda r: records.append(r.copy()))
    return records


@pytest.mark.parametrize(("kind", "stuck_from", "junk"), [
    ("udp_multicast", None, False), ("udp_multicast", 300, False),
    ("udp_multicast", None, True), ("socketcan", None, True)])
def test_a_core_with_the_fast_cycle_records_and_sends_what_the_interpreter_does(
        monkeypatch, kind: str, stuck_from: int | None, junk: bool) -> None:
    """Tracking all along; a node whose pressures stick from cycle 300 on (the tracking
    misses counted in C cycles, then the fault and its vented cycles); frames among the
    node's that the driver counts and drops (left to the interpreter's poll)."""
    runs = {}
    for fast in (False, True):
        with _core(monkeypatch, fast, str(fast), kind) as (loop, node):
            assert (loop.fast_cycle is not None) == fast, loop.fast_note
            records = _drive(loop, node, 800, stuck_from, junk)
            loop.publish_status(0)  # the transport counters, as the status cells get them
            k = loop.e2e_count
            latencies = (loop.e2e_ns[:k].copy(), loop.rx_to_can_ns[:k].copy(),
                         loop.e2e_src_ns[:k].copy())
            kept = (loop.mocap.state(), loop.estimator.sample_state(), loop.shm_mocap.last_seq,
                    loop.shm_mocap.torn, loop.valves.rx_state(), loop.valves.tx_state(),
                    loop.valves.node_reports_vented, loop.valves.node_state, loop.tracking_bad)
            runs[fast] = (records, node._bus.log, loop.state.name,
                          loop.fast_cycle.cycles if fast else 0, dict(loop.valves.counters),
                          latencies, kept)
    (r0, log0, st0, _, c0, lat0, kept0) = runs[False]
    (r1, log1, st1, fast_cycles, c1, lat1, kept1) = runs[True]
    assert repr(kept1) == repr(kept0)  # what the loop keeps between cycles (repr: NaN equal)
    answered = len(lat0[0])  # every complete frame, once
    assert answered == 200 if not junk else 150 < answered < 200
    for a, b in zip(lat0, lat1, strict=True):
        np.testing.assert_array_equal(a, b)
    assert st0 == st1 == ("RUNNING" if stuck_from is None else "FAULT")
    assert fast_cycles > (700 if junk else 790)  # most of the 800 cycles made in C
    if junk:
        assert c0["crc_errors"] > 0 and c0["unknown_frames"] > 0 and c0["version_mismatch"] > 0
        partial, torn = kept0[0][3], kept0[3]
        assert partial > 0 and torn > 0
    assert log1 == log0 and len(log0) > 800
    assert c1 == c0
    assert len(r1) == len(r0) == 800
    for a, b in zip(r0, r1, strict=True):
        for name in a.dtype.names:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{name} at {a['cycle']}")
    states = {int(r["state"]) for r in r1}
    assert states == ({1, 2, 3} if stuck_from is None else {1, 2, 3, 4})  # all compared
    p = np.array([r["pressure_cmd_bar"] for r in r1])
    assert p.max() > 0.0 and np.all(p <= LIMIT)


def test_a_non_finite_law_output_in_a_fast_cycle_faults_and_sends_only_zero(monkeypatch) -> None:
    from softarmd.daemon.faults import Fault

    with _core(monkeypatch, True, "nan") as (loop, node):
        records = _drive(loop, node, 400, poison_at=300)
        fast_before = loop.fast_cycle.cycles
        assert loop.state.name == "FAULT" and loop.faults & Fault.NON_FINITE
        first = next(r for r in records if r["fault_mask"])
        assert first["cycle"] == 300  # the cycle the law turned non-finite
        sent = [p for p in records if p["cycle"] >= 300]
        assert all(np.all(r["pressure_cmd_bar"] == 0.0) for r in sent)
        # what reached the node from then on: every setpoint 0
        db = protocol.load_database()
        tail = node._bus.log[-50:]
        for can_id, data in tail:
            decoded = db.get_message_by_frame_id(can_id).decode(data)
            assert all(v == 0.0 for k, v in decoded.items() if k == "Gripper" or k.startswith("P"))
        assert fast_before > 300  # the FAULT cycles ran in C too


def test_the_configuration_turns_the_compiled_cycle_off_and_the_note_says_so(monkeypatch) -> None:
    from softarmd.daemon.config import DaemonConfig

    off = DaemonConfig.default().with_overrides({"loop": {"compiled_cycle": False}})
    with _core(monkeypatch, None, "cfg-off", cfg=off) as (loop, _):
        assert loop.fast_cycle is None and "compiled_cycle = false" in loop.fast_note
    with _core(monkeypatch, None, "cfg-on") as (loop, _):
        assert loop.fast_cycle is not None and "compiled (fast_cycle.c)" in loop.fast_note


def test_an_exception_in_the_fast_cycles_call_faults_and_vents(monkeypatch) -> None:
    from softarmd.daemon.faults import Fault

    def broken(*args) -> int:
        raise ctypes.ArgumentError("argument 2: wrong type")

    with _core(monkeypatch, True, "exc") as (loop, node):
        states = []
        records = _drive(loop, node, 212, hooks={
            199: lambda: states.append(loop.state.name),
            200: lambda: monkeypatch.setattr(loop, "_fc_call", broken)})
        assert states == ["RUNNING"]
        assert loop.state.name == "FAULT" and loop.faults & Fault.EXCEPTION
        assert records[200]["fault_mask"] & Fault.EXCEPTION  # the cycle it first raised in
        assert all(np.all(r["pressure_cmd_bar"] == 0.0) for r in records[200:])
        assert node.setpoints_bar.max() == 0.0
