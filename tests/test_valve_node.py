"""Emulated valve node: safety rules, recovery, feedback timing, driver <-> node round trips."""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import protocol
from drivers.protocol import Fault, NodeState, VentReason, encode_reference
from drivers.valve_driver import ValveBusConfig, ValveDriver
from sim_bus.valve_node import ValveNode

MS = 1_000_000
_seq = itertools.count()
DB = protocol.load_database()
P = np.array([0.5, 0.2, 1.2, 0.0, 0.1, 0.3])


def channel() -> str:
    return f"test-valve-node-{os.getpid()}-{next(_seq)}"


@dataclass
class Rig:
    driver: ValveDriver
    node: ValveNode
    host: can.BusABC  # raw host-side bus for hand-made frames
    spy: can.BusABC  # sees everything everyone sends

    def cycle(self, t_ns: int, p: np.ndarray = P, gripper: float = 0.4) -> None:
        """One control cycle: host writes, node steps and reports, host polls."""
        self.driver.write(p, gripper)
        self.node.step(t_ns)
        self.node.send_feedback(self.node.setpoints_bar, t_ns)
        self.driver.poll(t_ns)

    def spy_frames(self) -> list[can.Message]:
        out = []
        for _ in range(10_000):
            msg = self.spy.recv(0.0)
            if msg is None:
                return out
            out.append(msg)
        raise AssertionError("the spy bus did not drain")

    def send(self, bank: int | None, raw: list[int], counter: int, *, vent: int = 0,
             reserved: int = 0, grip_reserved: int = 0, bad_crc: bool = False,
             dlc: int = 8) -> None:
        """A hand-made setpoint frame (bank None = gripper), valid unless told otherwise."""
        ids = self.node.ids
        if bank is None:
            can_id = ids.gripper_setpoint
            sig = {"Gripper": raw[0], "Reserved": grip_reserved}
        else:
            can_id = ids.setpoint[bank]
            sig = {f"P{k}": raw[k] for k in range(6)}
        msg_def = DB.get_message_by_frame_id(can_id - 0x20 * (self.node.node_id - 1))
        data = bytearray(encode_reference(
            msg_def, {**sig, "AliveCounter": counter, "VentRequest": vent,
                      "ReservedFlags": reserved}, can_id, strict=False))
        if bad_crc:
            data[7] ^= 0xFF
        self.host.send(can.Message(arbitration_id=can_id, is_extended_id=False,
                                   data=bytes(data[:dlc])))


@contextmanager
def rig(n_chambers: int = 6, node_id: int = 1, gripper_every: int = 1,
        **node_kwargs: object) -> Iterator[Rig]:
    ch = channel()
    node_bus = can.Bus(interface="virtual", channel=ch)
    host = can.Bus(interface="virtual", channel=ch)
    spy = can.Bus(interface="virtual", channel=ch)
    driver = ValveDriver(ValveBusConfig(channel=ch, n_chambers=n_chambers, node_id=node_id,
                                        gripper_every=gripper_every))
    node = ValveNode(node_bus, n_chambers=n_chambers, node_id=node_id, **node_kwargs)
    try:
        yield Rig(driver, node, host, spy)
    finally:
        driver.close()
        for bus in (node_bus, host, spy):
            bus.shutdown()


def activate(r: Rig, t0: int = 0) -> int:
    """Run cycles until ACTIVE (bounded); returns the time of the last cycle."""
    t = t0
    for _ in range(protocol.RECOVERY_FRAMES):
        r.cycle(t)
        t += 2 * MS
    assert r.node.state is NodeState.ACTIVE
    return t - 2 * MS


def valid_frames(r: Rig, counters: range, t: int) -> None:
    """Hand-made valid bank + gripper frames with the given counters, node steps each."""
    for c in counters:
        r.send(0, [100] * 6, c % 16)
        r.send(None, [80], c % 16)
        r.node.step(t)


# ---- start-up and round trip ---------------------------------------------------------

def test_node_starts_in_init_with_outputs_vented() -> None:
    with rig() as r:
        r.node.step(0)
        assert r.node.state is NodeState.INIT
        assert r.node.vent_reason is VentReason.BOOT
        assert np.all(r.node.setpoints_bar == 0) and r.node.gripper_setpoint_bar == 0


def test_round_trip_driver_node_driver() -> None:
    with rig() as r:
        r.cycle(0)
        r.cycle(2 * MS)
        assert r.node.state is NodeState.INIT  # two frames per stream: not yet
        assert np.all(r.node.setpoints_bar == 0)
        r.cycle(4 * MS)
        assert r.node.state is NodeState.ACTIVE
        np.testing.assert_allclose(r.node.setpoints_bar, P)
        assert r.node.gripper_setpoint_bar == pytest.approx(0.4)
        r.cycle(10 * MS)  # feedback due again: now reports the active setpoints
        np.testing.assert_allclose(r.driver.measured_bar, P)
        assert r.driver.measured_gripper_bar == pytest.approx(0.4)
        assert not r.driver.node_reports_vented
        assert r.driver.node_state is NodeState.INIT  # heartbeat of t=0 (20 Hz)
        r.cycle(50 * MS)
        assert r.driver.node_state is NodeState.ACTIVE
        assert r.driver.node_faults == Fault(0)
        assert r.driver.counters["crc_errors"] == r.driver.counters["sequence_errors"] == 0


def test_a_gripper_refreshed_every_fifth_cycle_keeps_the_node_active_and_recovers_as_fast(
) -> None:
    """The daemon's setting at 500 Hz (10 ms, a fifth of the node's watchdog)."""
    with rig(gripper_every=5) as r:
        t = activate(r) + 2 * MS
        for _ in range(200):
            r.cycle(t)
            t += 2 * MS
        ids = r.node.ids
        host_ids = (ids.setpoint[0], ids.gripper_setpoint)
        sent = [m.arbitration_id for m in r.spy_frames() if m.arbitration_id in host_ids]
        assert sent.count(ids.setpoint[0]) == 203
        tail = sent[-120:]  # the last 100 cycles at most: a bank frame each, every fifth +1
        assert tail.count(ids.gripper_setpoint) == 20 and tail.count(ids.setpoint[0]) == 100
        assert r.node.state is NodeState.ACTIVE
        assert r.node.counters["timeouts"] == r.node.counters["rejected_frames"] == 0
        assert r.node.gripper_setpoint_bar == pytest.approx(0.4)
        r.cycle(t, gripper=0.6)  # a new value takes effect in its own cycle
        assert r.node.gripper_setpoint_bar == pytest.approx(0.6)
        r.driver.vent()
        r.node.step(t + MS)
        assert r.node.state is NodeState.VENTED
        for k in range(protocol.RECOVERY_FRAMES):  # the feedback still says active here
            r.cycle(t + (k + 1) * 2 * MS, gripper=0.6)
        assert r.node.state is NodeState.ACTIVE
        assert r.node.counters["timeouts"] == 0


def test_thirteen_chambers_use_three_banks() -> None:
    with rig(n_chambers=13) as r:
        p = np.linspace(0.0, 1.2, 13)
        for k in range(3):
            r.cycle(k * 2 * MS, p)
        assert r.node.state is NodeState.ACTIVE
        np.testing.assert_allclose(r.node.setpoints_bar, p, atol=0.0025)
        np.testing.assert_allclose(r.driver.measured_bar, 0.0)  # t=0 feedback: vented
        r.cycle(10 * MS, p)
        np.testing.assert_allclose(r.driver.measured_bar, p, atol=0.0025)


def test_a_missing_stream_keeps_the_node_vented() -> None:
    with rig() as r:
        for c in range(10):
            r.send(0, [100] * 6, c)  # bank only, never the gripper
            r.node.step(c * 2 * MS)
        assert r.node.state is NodeState.INIT
        assert np.all(r.node.setpoints_bar == 0)


# ---- safety rules ------------------------------------------------------------------

def test_watchdog_vents_once_the_timeout_has_passed_and_not_before() -> None:
    with rig(watchdog_s=0.05) as r:
        t_last = activate(r)
        for t in range(t_last + MS, t_last + 50 * MS + 1, MS):
            r.node.step(t)
            assert r.node.state is NodeState.ACTIVE, t - t_last
        r.node.step(t_last + 50 * MS + 1)
        assert r.node.state is NodeState.VENTED
        assert r.node.vent_reason is VentReason.TIMEOUT
        assert r.node.faults == Fault.TIMEOUT
        assert np.all(r.node.setpoints_bar == 0) and r.node.gripper_setpoint_bar == 0
        r.node.step(t_last + 200 * MS)
        assert r.node.counters["timeouts"] == 2  # once per stream, not once per step


def test_configured_watchdog_time_is_used() -> None:
    with rig(watchdog_s=0.01) as r:
        t_last = activate(r)
        r.node.step(t_last + 10 * MS)
        assert r.node.state is NodeState.ACTIVE
        r.node.step(t_last + 11 * MS)
        assert r.node.state is NodeState.VENTED


@pytest.mark.parametrize(
    ("frame", "reason", "counter"),
    [
        ({"raw": [100] * 6, "counter": 2}, VentReason.COUNTER, "counter_errors"),  # repeat
        ({"raw": [100] * 6, "counter": 4}, VentReason.COUNTER, "counter_errors"),  # skip
        ({"raw": [100] * 6, "counter": 3, "bad_crc": True}, VentReason.CRC, "crc_errors"),
        ({"raw": [241, 0, 0, 0, 0, 0], "counter": 3}, VentReason.LIMIT, "limit_errors"),
        ({"raw": [0, 0, 0, 0, 0, 255], "counter": 3}, VentReason.LIMIT, "limit_errors"),
        ({"raw": [100] * 6, "counter": 3, "reserved": 1}, VentReason.MALFORMED,
         "malformed_frames"),
        ({"raw": [100] * 6, "counter": 3, "dlc": 7}, VentReason.MALFORMED, "malformed_frames"),
    ],
)
def test_each_bad_setpoint_frame_vents(frame: dict, reason: VentReason, counter: str) -> None:
    with rig() as r:
        valid_frames(r, range(3), 0)  # counters 0, 1, 2 -> ACTIVE
        assert r.node.state is NodeState.ACTIVE
        r.send(0, **frame)
        r.node.step(MS)
        assert r.node.state is NodeState.VENTED
        assert r.node.vent_reason is reason
        assert r.node.faults == protocol.FAULT_FOR_REASON[reason]
        assert r.node.counters[counter] == 1
        assert r.node.counters["rejected_frames"] == 1
        assert np.all(r.node.setpoints_bar == 0)


def test_gripper_stream_has_the_same_rules() -> None:
    with rig() as r:
        valid_frames(r, range(3), 0)
        r.send(None, [80], 3, grip_reserved=1)
        r.node.step(MS)
        assert (r.node.state, r.node.vent_reason) == (NodeState.VENTED, VentReason.MALFORMED)
    with rig() as r:
        valid_frames(r, range(3), 0)
        r.send(None, [241], 3)
        r.node.step(MS)
        assert (r.node.state, r.node.vent_reason) == (NodeState.VENTED, VentReason.LIMIT)


def test_lower_node_limit_and_unconnected_channels() -> None:
    with rig(n_chambers=4, limit_bar=1.0) as r:
        r.send(0, [200, 200, 200, 200, 0, 0], 0)  # 1.0 bar: at the limit, fine
        r.node.step(0)
        assert r.node.counters["rejected_frames"] == 0
        r.send(0, [201, 0, 0, 0, 0, 0], 1)
        r.node.step(0)
        assert r.node.counters["limit_errors"] == 1
        r.send(0, [0, 0, 0, 0, 1, 0], 2)  # channel 4 does not exist on this node
        r.node.step(0)
        assert r.node.counters["limit_errors"] == 2


def test_first_reason_is_kept_while_fault_bits_accumulate() -> None:
    with rig() as r:
        valid_frames(r, range(3), 0)
        r.send(0, [100] * 6, 3, bad_crc=True)
        r.send(None, [250], 3)
        r.node.step(MS)
        assert r.node.faults == Fault.CRC | Fault.LIMIT
        assert r.node.vent_reason is VentReason.CRC


def test_recovery_needs_three_consecutive_valid_frames_on_every_stream() -> None:
    with rig() as r:
        valid_frames(r, range(3), 0)
        r.send(0, [100] * 6, 2)  # repeat: vent
        r.node.step(MS)
        assert r.node.state is NodeState.VENTED
        valid_frames(r, range(3, 5), 2 * MS)  # streak 2: not yet
        assert r.node.state is NodeState.VENTED
        r.send(0, [100] * 6, 5, bad_crc=True)  # a bad frame in between resets the streak
        r.send(None, [80], 5)  # (the gripper stream stays in sequence)
        r.node.step(3 * MS)
        # Frame 5 never counted, so 6 is a gap (counter error) and re-synchronises.
        valid_frames(r, range(6, 9), 4 * MS)
        assert r.node.state is NodeState.VENTED
        assert r.node.counters["counter_errors"] == 2
        valid_frames(r, range(9, 10), 5 * MS)  # third consecutive valid frame after 6
        assert r.node.state is NodeState.ACTIVE
        assert r.node.faults == Fault(0)
        assert r.node.vent_reason is VentReason.COUNTER  # kept for the host to see
        np.testing.assert_allclose(r.node.setpoints_bar, 0.5)
        assert r.node.counters["recoveries"] == 2


def test_host_vent_request_vents_and_normal_frames_recover() -> None:
    with rig() as r:
        t = activate(r)
        r.driver.vent()
        r.node.step(t + MS)
        assert r.node.state is NodeState.VENTED
        assert r.node.vent_reason is VentReason.HOST_REQUEST
        assert r.node.counters["rejected_frames"] == 0
        assert np.all(r.node.setpoints_bar == 0)
        r.cycle(t + 2 * MS)
        r.cycle(t + 4 * MS)
        assert r.node.state is NodeState.VENTED
        r.cycle(t + 6 * MS)
        assert r.node.state is NodeState.ACTIVE


def test_after_a_timeout_a_restarted_host_resumes_with_any_counter() -> None:
    with rig() as r:
        t = activate(r)
        for _ in range(5):
            r.driver.write(P, 0.4)  # counters move on to 8
        r.node.step(t + MS)
        r.node.step(t + 100 * MS)
        assert r.node.vent_reason is VentReason.TIMEOUT
        errors = r.node.counters["counter_errors"]
        valid_frames(r, range(3), t + 101 * MS)  # new host starts again at counter 0
        assert r.node.state is NodeState.ACTIVE
        assert r.node.counters["counter_errors"] == errors


# ---- transmit side -------------------------------------------------------------------

def test_feedback_at_100_hz_and_heartbeat_at_20_hz() -> None:
    with rig(n_chambers=12) as r:
        sent = sum(r.node.send_feedback(np.full(12, 0.3), t * MS) for t in range(200))
        frames = [m.arbitration_id for m in iter(lambda: r.spy.recv(0.0), None)]
        assert frames.count(0x230) == frames.count(0x231) == frames.count(0x238) == 20
        assert frames.count(0x23F) == 4
        assert sent == len(frames) == 64


def test_feedback_schedule_restarts_after_a_long_gap() -> None:
    with rig() as r:
        assert r.node.send_feedback(np.zeros(6), 0) == 3  # feedback, gripper, status
        assert r.node.send_feedback(np.zeros(6), 5 * MS) == 0
        assert r.node.send_feedback(np.zeros(6), 1000 * MS) == 3
        assert r.node.send_feedback(np.zeros(6), 1005 * MS) == 0
        assert r.node.send_feedback(np.zeros(6), 1010 * MS) == 2


def test_measured_values_are_encoded_with_invalid_marker() -> None:
    with rig() as r:
        r.node.send_feedback(np.array([np.nan, -0.2, 2.0, np.inf, 0.6, 1.27]), 0,
                             gripper_bar=0.25)
        r.driver.poll(0)
        m = r.driver.measured_bar
        assert math.isnan(m[0]) and math.isnan(m[3])
        np.testing.assert_allclose(m[[1, 2, 4, 5]], [0.0, 1.27, 0.6, 1.27])
        assert r.driver.measured_gripper_bar == pytest.approx(0.25)
        with pytest.raises(ValueError, match="measured_bar"):
            r.node.send_feedback(np.zeros(5), 0)


def test_heartbeat_carries_state_faults_and_counters_to_the_driver() -> None:
    with rig() as r:
        valid_frames(r, range(3), 0)
        r.send(0, [100] * 6, 3, bad_crc=True)
        r.send(0, [100] * 6, 3, bad_crc=True)
        r.node.step(MS)
        r.node.send_feedback(np.zeros(6), MS)
        r.driver.poll(MS)
        assert r.driver.node_state is NodeState.VENTED
        assert r.driver.node_vent_reason is VentReason.CRC
        assert r.driver.node_faults == Fault.CRC
        assert r.driver.node_counters["crc_errors"] == r.driver.node_counters["rejected"] == 2
        assert r.driver.node_reports_vented


def test_silent_node_sends_nothing_but_still_obeys_setpoints() -> None:
    with rig() as r:
        r.node.silent = True
        for k in range(3):
            r.cycle(k * 10 * MS)
        assert r.node.state is NodeState.ACTIVE
        assert r.driver.heartbeat_age_s(30 * MS) == math.inf
        assert r.driver.counters["rx_frames"] == 0
        assert not r.driver.node_alive(30 * MS)


def test_injected_error_frames_and_garbage_are_counted_by_the_driver() -> None:
    with rig() as r:
        r.node.inject_error_frames = True
        for k in range(6):
            r.cycle(k * 2 * MS)
        c = r.driver.counters
        assert c["error_frames"] == c["bus_errors"] == 6
        assert c["unknown_frames"] == 6
        assert r.node.state is NodeState.ACTIVE  # junk never lands in the node's block
        np.testing.assert_allclose(r.driver.measured_bar, P)


def test_another_nodes_frames_are_ignored() -> None:
    ch = channel()
    buses = [can.Bus(interface="virtual", channel=ch) for _ in range(2)]
    node1 = ValveNode(buses[0], node_id=1)
    node2 = ValveNode(buses[1], node_id=2)
    with ValveDriver(ValveBusConfig(channel=ch, node_id=1)) as driver:
        for k in range(3):
            driver.write(P, 0.4)
            node1.step(k * 2 * MS)
            node2.step(k * 2 * MS)
    assert node1.state is NodeState.ACTIVE
    assert node2.state is NodeState.INIT
    assert node2.counters["unknown_frames"] == 6
    assert node2.counters["rejected_frames"] == 0
    for bus in buses:
        bus.shutdown()


def test_duplicate_node_id_is_detected() -> None:
    with rig() as r:
        r.host.send(can.Message(arbitration_id=0x23F, is_extended_id=False, data=bytes(8)))
        r.node.step(0)
        assert r.node.counters["foreign_node_frames"] == 1


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"n_chambers": 0}, "n_chambers"), ({"node_id": 99}, "node_id"),
     ({"limit_bar": 1.5}, "limit_bar"), ({"watchdog_s": 0}, "watchdog_s"),
     ({"recovery_frames": 0}, "recovery_frames")],
)
def test_bad_node_config_is_refused(kwargs: dict, field: str) -> None:
    bus = can.Bus(interface="virtual", channel=channel())
    with pytest.raises(ValueError, match=field):
        ValveNode(bus, **kwargs)
    bus.shutdown()


class _BrokenBus(can.BusABC):
    def __init__(self) -> None:
        super().__init__(channel="broken")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Transmit buffer full")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("Failed to receive")


def test_node_on_a_broken_bus_counts_and_goes_quiet() -> None:
    bus = _BrokenBus()
    node = ValveNode(bus)
    node.step(0)
    assert node.send_feedback(np.zeros(6), 0) == 0
    assert node.counters["rx_errors"] == 1 and node.counters["tx_errors"] == 3
    bus.shutdown()


frame_strategy = st.builds(
    lambda ext, can_id, data, remote, error, dlc: can.Message(
        arbitration_id=can_id if ext else can_id & 0x7FF, is_extended_id=ext,
        is_remote_frame=remote and not error, is_error_frame=error, data=data,
        dlc=dlc if remote else None, check=False),
    ext=st.booleans(),
    can_id=st.one_of(st.sampled_from([0x220, 0x221, 0x228, 0x230, 0x23F]),
                     st.integers(0x200, 0x3FF), st.integers(0, 0x1FFFFFFF)),
    data=st.binary(max_size=8),
    remote=st.booleans(),
    error=st.booleans(),
    dlc=st.integers(0, 15),
)


@settings(max_examples=150, deadline=None)
@given(frames=st.lists(frame_strategy, max_size=40), n_chambers=st.integers(1, 12))
def test_random_frames_never_raise_out_of_step_and_are_counted(
    frames: list[can.Message], n_chambers: int
) -> None:
    with rig(n_chambers=n_chambers) as r:
        for msg in frames:
            r.host.send(msg)
        r.node.step(0)
        r.node.step(100 * MS)  # watchdog over whatever got through
        c = r.node.counters
        assert c["rx_frames"] == len(frames)
        on_streams = len(frames) - c["error_frames"] - c["unknown_frames"] - c[
            "foreign_node_frames"]
        assert 0 <= c["rejected_frames"] <= on_streams
        assert c["rejected_frames"] == (c["malformed_frames"] + c["crc_errors"]
                                        + c["counter_errors"] + c["limit_errors"])
        assert r.node.state is not NodeState.ACTIVE  # vented after 100 ms of silence
        assert np.all(r.node.setpoints_bar == 0)


@pytest.mark.vcan
def test_driver_and_node_over_socketcan_vcan0() -> None:
    """Same protocol over a real SocketCAN vcan0 (run with -m vcan on a host that has it)."""
    node_bus = can.Bus(interface="socketcan", channel="vcan0")
    node = ValveNode(node_bus)
    try:
        with ValveDriver(ValveBusConfig(interface="socketcan", channel="vcan0")) as driver:
            for k in range(20):
                t = k * 2 * MS
                driver.write(P, 0.4)
                for _ in range(100):  # frames cross the kernel: wait for them, bounded
                    node.step(t)
                    if node.counters["rx_frames"] >= 2 * (k + 1):
                        break
                    time.sleep(0.0005)
                node.send_feedback(node.setpoints_bar, t)
                driver.poll(t)
            assert node.state is NodeState.ACTIVE
            np.testing.assert_allclose(node.setpoints_bar, P)
            assert driver.counters["heartbeats"] >= 1
    finally:
        node_bus.shutdown()
