"""ValveDriver on python-can virtual buses (and a scripted bus for failures)."""

from __future__ import annotations

import errno
import itertools
import math
import os
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from support import assert_setpoint_frames_within

from drivers import protocol
from drivers.bus_errors import CAN_ERR_ACK, CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_CRTL
from drivers.protocol import Fault, NodeState, VentReason, encode_reference
from drivers.valve_driver import MAX_FRAMES_PER_POLL, ValveBusConfig, ValveDriver

_seq = itertools.count()
DB = protocol.load_database()


def channel() -> str:
    return f"test-valve-driver-{os.getpid()}-{next(_seq)}"


@contextmanager
def rig(**cfg_kwargs: object) -> Iterator[tuple[ValveDriver, can.BusABC]]:
    """A driver that opens its own virtual bus from config, plus a peer bus (the node side)."""
    ch = channel()
    peer = can.Bus(interface="virtual", channel=ch)
    driver = ValveDriver(ValveBusConfig(interface="virtual", channel=ch, **cfg_kwargs))
    try:
        yield driver, peer
    finally:
        driver.close()
        peer.shutdown()


def drain(bus: can.BusABC, limit: int = 10_000) -> list[can.Message]:
    out = []
    for _ in range(limit):
        msg = bus.recv(0.0)
        if msg is None:
            break
        out.append(msg)
    return out


def feedback_frame(bank: int, raw: list[int], counter: int, node_id: int = 1,
                   vented: int = 0) -> can.Message:
    can_id = protocol.node_ids(node_id, 48).feedback[bank]
    data = encode_reference(DB.get_message_by_name(protocol.FEEDBACK_NAME.format(bank)),
                            {**{f"P{k}": r for k, r in enumerate(raw)}, "AliveCounter": counter,
                             "Vented": vented, "ReservedFlags": 0}, can_id)
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=data)


def status_frame(state: int = 2, reason: int = 1, faults: int = 0, counter: int = 0,
                 version: int = protocol.PROTOCOL_VERSION, counts: tuple = (0, 0, 0, 0),
                 node_id: int = 1) -> can.Message:
    can_id = protocol.node_ids(node_id, 6).status
    bits = {f"Fault{''.join(w.capitalize() for w in f.name.split('_'))}": int(bool(faults & f))
            for f in Fault}
    sig = {"NodeState": state, "VentReason": reason, **bits, "FaultReserved": 0,
           "RejectedCount": counts[0], "CrcErrorCount": counts[1],
           "CounterErrorCount": counts[2], "LimitErrorCount": counts[3],
           "AliveCounter": counter, "ProtocolVersion": version}
    data = encode_reference(DB.get_message_by_name(protocol.STATUS_NAME), sig, can_id,
                            strict=False)
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=data)


class ScriptedBus(can.BusABC):
    """A bus whose send raises a chosen exception and whose receive side is a list."""

    def __init__(self) -> None:
        super().__init__(channel="scripted")
        self.fail_with: BaseException | None = None
        self.recv_fails_with: BaseException | None = None
        self.sent: list[bytes] = []
        self.rx: deque[can.Message] = deque()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_with is not None:
            raise self.fail_with
        self.sent.append(bytes(msg.data))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.recv_fails_with is not None:
            raise self.recv_fails_with
        return (self.rx.popleft() if self.rx else None), False


# ---- configuration ------------------------------------------------------------------

@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"interface": ""}, "interface"),
        ({"channel": ""}, "channel"),
        ({"n_chambers": 0}, "n_chambers"),
        ({"n_chambers": 49}, "n_chambers"),
        ({"node_id": 47}, "node_id"),
        ({"limit_bar": 1.3}, "limit_bar"),
        ({"limit_bar": math.nan}, "limit_bar"),
        ({"heartbeat_timeout_s": 0.0}, "heartbeat_timeout_s"),
        ({"heartbeat_timeout_s": math.inf}, "heartbeat_timeout_s"),
        ({"bitrate": 0}, "bitrate"),
        ({"gripper_every": 0}, "gripper_every"),
        ({"gripper_every": 256}, "gripper_every"),
        ({"gripper_every": 2.0}, "gripper_every"),
    ],
)
def test_bad_config_is_refused_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ValveBusConfig(**kwargs)


def test_unknown_interface_gives_a_clear_error() -> None:
    with pytest.raises(can.CanInitializationError, match="no-such-interface"):
        ValveDriver(ValveBusConfig(interface="no-such-interface", channel="x"))


# ---- transmit -----------------------------------------------------------------------

def test_write_sends_one_frame_per_bank_and_the_gripper_with_advancing_counters() -> None:
    with rig(n_chambers=7) as (driver, peer):
        p = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
        driver.write(p, gripper_bar=0.9)
        driver.write(p, gripper_bar=0.9)
        frames = drain(peer)
        assert [f.arbitration_id for f in frames] == [0x220, 0x221, 0x228] * 2
        assert all(f.dlc == 8 and not f.is_extended_id for f in frames)
        b0 = DB.get_message_by_frame_id(0x220).decode(frames[0].data)
        b1 = DB.get_message_by_frame_id(0x221).decode(frames[1].data)
        g = DB.get_message_by_frame_id(0x228).decode(frames[2].data)
        assert [b0[f"P{k}"] for k in range(6)] == pytest.approx(p[:6].tolist())
        assert [b1[f"P{k}"] for k in range(6)] == pytest.approx([0.7, 0, 0, 0, 0, 0])
        assert g["Gripper"] == pytest.approx(0.9)
        assert [f.data[6] & 0xF for f in frames] == [0, 0, 0, 1, 1, 1]
        assert driver.counters["tx_ok"] == 6


def test_write_clamps_and_zeroes_bad_values() -> None:
    with rig(limit_bar=1.0) as (driver, peer):
        driver.write(np.array([np.nan, np.inf, -np.inf, -0.5, 3.0, 0.995]), gripper_bar=np.nan)
        bank, grip = drain(peer)
        assert list(bank.data[:6]) == [0, 0, 0, 0, 200, 199]
        assert grip.data[0] == 0


def test_counter_wraps_mod_16() -> None:
    with rig() as (driver, peer):
        for _ in range(18):
            driver.write(np.zeros(6))
        counters = [f.data[6] & 0xF for f in drain(peer) if f.arbitration_id == 0x220]
        assert counters == [*range(16), 0, 1]


@settings(max_examples=150, deadline=None)
@given(
    data=st.data(),
    n=st.integers(1, 13),
    limit=st.floats(0.0, 1.2),
    dtype=st.sampled_from([np.float64, np.float32, np.float16]),
)
def test_every_frame_on_the_bus_decodes_to_pressures_in_0_to_limit(
    data: st.DataObject, n: int, limit: float, dtype: type
) -> None:
    values = data.draw(hnp.arrays(dtype, n, elements=st.floats(
        allow_nan=True, allow_infinity=True, width=np.finfo(dtype).bits)))
    gripper = data.draw(st.floats(allow_nan=True, allow_infinity=True))
    with rig(n_chambers=n, limit_bar=limit) as (driver, peer):
        driver.write(values, gripper_bar=gripper)
        driver.vent()
        frames = drain(peer)
    assert_setpoint_frames_within(frames, limit, protocol.n_banks(n), values)


@pytest.mark.parametrize(
    "bad",
    [np.zeros(5), np.zeros((6, 1)), [0.0] * 5, 3.0, np.array(["a"] * 6),
     np.array([0.1, None, 0, 0, 0, 0], dtype=object), np.zeros(6, dtype=complex)],
)
def test_bad_pressure_input_raises_value_error_and_sends_nothing(bad: object) -> None:
    with rig() as (driver, peer):
        with pytest.raises(ValueError, match=r"pressures_bar|real numbers"):
            driver.write(bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="real numbers"):
            driver.write(np.zeros(6), gripper_bar="full")  # type: ignore[arg-type]
        assert drain(peer) == []
        assert driver.counters["tx_ok"] == 0


def test_write_accepts_a_plain_list() -> None:
    with rig() as (driver, peer):
        driver.write([0.5] * 6)
        assert list(drain(peer)[0].data[:6]) == [100] * 6


def test_vent_sends_vent_requests_with_zero_values() -> None:
    with rig(n_chambers=12) as (driver, peer):
        driver.write(np.full(12, 0.8))
        driver.vent()
        frames = drain(peer)[3:]
        assert [f.arbitration_id for f in frames] == [0x220, 0x221, 0x228]
        for f in frames:
            decoded = DB.get_message_by_frame_id(f.arbitration_id).decode(f.data)
            assert decoded["VentRequest"] == 1
            assert decoded["AliveCounter"] == 1
            assert list(f.data[:6]) == [0] * 6


@pytest.mark.parametrize(
    ("exc", "counter"),
    [
        (can.CanOperationError("Transmit buffer full"), "tx_queue_full"),
        (can.CanOperationError("Failed to transmit: No buffer space", errno.ENOBUFS),
         "tx_queue_full"),
        (can.CanOperationError("Could not send message to one or more recipients"),
         "tx_queue_full"),
        (can.CanTimeoutError("timed out"), "tx_queue_full"),
        (can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN),
         "tx_bus_down"),
        (OSError(errno.EIO, "I/O error"), "tx_errors"),
        (RuntimeError("driver bug"), "tx_errors"),
    ],
)
def test_send_failures_are_counted_not_raised_and_do_not_skip_the_counter(
    exc: BaseException, counter: str
) -> None:
    bus = ScriptedBus()
    driver = ValveDriver(ValveBusConfig(), bus=bus)
    bus.fail_with = exc
    driver.write(np.full(6, 0.5))
    driver.vent()
    assert driver.counters[counter] == 4
    assert driver.counters["tx_ok"] == 0
    assert driver.last_error is exc
    bus.fail_with = None
    driver.write(np.full(6, 0.5))
    assert [d[6] & 0xF for d in bus.sent] == [0, 0]  # first frame actually sent: counter 0
    driver.close()
    bus.shutdown()


def _gripper_sent(bus: ScriptedBus, driver: ValveDriver, writes: int, **kw: float) -> list[int]:
    """For each of `writes` writes: how many gripper frames it sent (banks: one each)."""
    out = []
    for _ in range(writes):
        before = len(bus.sent)
        driver.write(np.full(6, 0.5), **kw)
        out.append(len(bus.sent) - before - 1)
    return out


def test_an_unchanged_gripper_setpoint_goes_out_every_nth_write_once_the_node_is_active(
) -> None:
    bus = ScriptedBus()
    driver = ValveDriver(ValveBusConfig(gripper_every=5), bus=bus)
    # Vented (as at start-up, until feedback says otherwise): every write.
    assert _gripper_sent(bus, driver, 6) == [1] * 6
    driver.node_reports_vented = False  # what a feedback frame of an active node sets
    assert _gripper_sent(bus, driver, 12) == [0, 0, 0, 0, 1] * 2 + [0, 0]
    # A new value goes out in the write that carries it, and the count starts again.
    assert _gripper_sent(bus, driver, 6, gripper_bar=0.3) == [1, 0, 0, 0, 0, 1]
    assert _gripper_sent(bus, driver, 1, gripper_bar=math.nan) == [1]
    assert _gripper_sent(bus, driver, 2, gripper_bar=math.nan) == [1, 1]  # NaN never equal
    # After a vent, the node needs RECOVERY_FRAMES frames on every stream: every write.
    driver.vent()
    assert _gripper_sent(bus, driver, protocol.RECOVERY_FRAMES + 5) == \
        [1] * protocol.RECOVERY_FRAMES + [0, 0, 0, 0, 1]
    counters = [d[6] & 0xF for d in bus.sent]
    assert counters[-1] == (counters[-7] + 1) % 16  # gripper counter: +1 per frame sent
    driver.close()
    bus.shutdown()


def test_a_failed_gripper_send_is_retried_at_the_next_write() -> None:
    bus = ScriptedBus()
    driver = ValveDriver(ValveBusConfig(gripper_every=5), bus=bus)
    driver.node_reports_vented = False
    assert _gripper_sent(bus, driver, 5) == [1, 0, 0, 0, 0]
    bus.fail_with = can.CanOperationError("Transmit buffer full")
    driver.write(np.full(6, 0.5))  # due: both sends fail
    bus.fail_with = None
    assert _gripper_sent(bus, driver, 6) == [1, 0, 0, 0, 0, 1]
    assert driver.counters["tx_queue_full"] == 2
    driver.close()
    bus.shutdown()


def test_write_after_close_is_counted_not_raised() -> None:
    with rig() as (driver, _peer):
        driver.close()
        driver.write(np.zeros(6))
        driver.poll(0)
        assert driver.counters["tx_ok"] == 0
        assert driver.counters["tx_errors"] + driver.counters["tx_bus_down"] == 2
        assert driver.counters["rx_errors"] == 1


# ---- receive ------------------------------------------------------------------------

def test_poll_updates_measured_pressures_in_place() -> None:
    with rig(n_chambers=8) as (driver, peer):
        buf = driver.measured_bar
        assert buf.shape == (8,) and np.all(np.isnan(buf))
        assert driver.feedback_age_s(0) == math.inf
        peer.send(feedback_frame(0, [100, 40, 240, 0, 255, 60], 0))
        driver.poll(1_000_000_000)
        assert driver.feedback_age_s(2_000_000_000) == math.inf  # bank 1 not heard yet
        peer.send(feedback_frame(1, [20, 10, 0, 0, 0, 0], 0, vented=1))
        driver.poll(1_010_000_000)
        assert driver.measured_bar is buf
        np.testing.assert_allclose(buf[[0, 1, 2, 3, 5, 6, 7]], [0.5, 0.2, 1.2, 0, 0.3, 0.1, 0.05])
        assert math.isnan(buf[4])  # raw 255: sensor invalid
        assert driver.feedback_age_s(1_020_000_000) == pytest.approx(0.020)
        assert driver.node_reports_vented
        assert driver.counters["feedback_frames"] == 2


def test_gripper_feedback_and_sequence_errors() -> None:
    with rig() as (driver, peer):
        can_id = 0x238
        msg_def = DB.get_message_by_frame_id(can_id)
        for counter in (0, 1, 3, 3):
            data = encode_reference(msg_def, {"Gripper": 77, "Reserved": 0,
                                              "AliveCounter": counter, "Vented": 0,
                                              "ReservedFlags": 0}, can_id)
            peer.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=data))
        driver.poll(0)
        assert driver.measured_gripper_bar == pytest.approx(0.385)
        assert driver.counters["sequence_errors"] == 2  # 1 -> 3 skipped, 3 -> 3 repeated


def test_heartbeat_age_state_and_node_counters() -> None:
    with rig(heartbeat_timeout_s=0.2) as (driver, peer):
        assert driver.heartbeat_age_s(123) == math.inf
        assert driver.node_state is None and driver.node_vent_reason is None
        assert driver.node_faults == Fault(0) and driver.node_counters == {}
        assert not driver.node_alive(0)
        peer.send(status_frame(state=1, reason=4, faults=int(Fault.CRC | Fault.TIMEOUT),
                               counts=(5, 3, 1, 1)))
        driver.poll(1_000_000_000)
        assert driver.heartbeat_age_s(1_050_000_000) == pytest.approx(0.05)
        assert driver.node_alive(1_199_000_000)
        assert not driver.node_alive(1_200_000_001)
        assert driver.node_state is NodeState.VENTED
        assert driver.node_vent_reason is VentReason.CRC
        assert driver.node_faults == Fault.CRC | Fault.TIMEOUT
        assert driver.node_counters == {"rejected": 5, "crc_errors": 3, "counter_errors": 1,
                                        "limit_errors": 1}


def test_bad_node_frames_are_counted_and_ignored() -> None:
    with rig() as (driver, peer):
        good = feedback_frame(0, [10] * 6, 0)
        corrupt = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                              data=bytes([11, *good.data[1:]]))
        short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                            data=good.data[:7])
        remote = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                             is_remote_frame=True, dlc=8)
        extended = can.Message(arbitration_id=good.arbitration_id, is_extended_id=True,
                               data=good.data)
        other = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01")
        own = can.Message(arbitration_id=0x220, is_extended_id=False, data=bytes(8))
        for msg in (corrupt, short, remote, extended, other, own,
                    status_frame(state=7), status_frame(version=2)):
            peer.send(msg)
        driver.poll(0)
        c = driver.counters
        assert (c["crc_errors"], c["malformed_frames"], c["unknown_frames"],
                c["foreign_setpoints"], c["version_mismatch"]) == (1, 3, 2, 1, 1)
        assert c["rx_frames"] == 8
        assert np.all(np.isnan(driver.measured_bar))
        assert driver.heartbeat_age_s(0) == math.inf  # neither status frame is a heartbeat


def test_error_frames_are_classified() -> None:
    with rig() as (driver, peer):
        for cls in (CAN_ERR_BUSOFF, CAN_ERR_BUSERROR, CAN_ERR_ACK | CAN_ERR_CRTL, 0):
            peer.send(can.Message(is_error_frame=True, arbitration_id=cls, data=bytes(8)))
        driver.poll(0)
        c = driver.counters
        assert (c["error_frames"], c["bus_off"], c["bus_errors"], c["no_ack"],
                c["controller_errors"]) == (4, 1, 1, 1, 1)


def test_poll_is_bounded_and_reports_backlog() -> None:
    with rig() as (driver, peer):
        for i in range(MAX_FRAMES_PER_POLL + 10):
            peer.send(feedback_frame(0, [i % 200] * 6, i % 16))
        driver.poll(0)
        assert driver.counters["feedback_frames"] == MAX_FRAMES_PER_POLL
        assert driver.counters["rx_backlog"] == 1
        driver.poll(1)
        assert driver.counters["feedback_frames"] == MAX_FRAMES_PER_POLL + 10
        assert driver.counters["sequence_errors"] == 0


def test_receive_failure_is_counted_not_raised() -> None:
    bus = ScriptedBus()
    bus.recv_fails_with = can.CanOperationError("Failed to receive: Network is down")
    with ValveDriver(ValveBusConfig(), bus=bus) as driver:
        driver.poll(0)
        assert driver.counters["rx_errors"] == 1
    bus.shutdown()


frame_strategy = st.builds(
    lambda ext, can_id, data, remote, error, dlc: can.Message(
        arbitration_id=can_id if ext else can_id & 0x7FF, is_extended_id=ext,
        is_remote_frame=remote and not error, is_error_frame=error, data=data,
        dlc=dlc if remote else None, check=False),
    ext=st.booleans(),
    can_id=st.one_of(st.integers(0x200, 0x3FF), st.integers(0, 0x1FFFFFFF)),
    data=st.binary(max_size=8),
    remote=st.booleans(),
    error=st.booleans(),
    dlc=st.integers(0, 15),
)


@settings(max_examples=150, deadline=None)
@given(frames=st.lists(frame_strategy, max_size=40))
def test_random_frames_never_raise_out_of_poll_and_each_is_counted_once(
    frames: list[can.Message],
) -> None:
    bus = ScriptedBus()
    bus.rx.extend(frames)
    driver = ValveDriver(ValveBusConfig(n_chambers=6), bus=bus)
    driver.poll(0)
    c = driver.counters
    buckets = ("error_frames", "unknown_frames", "foreign_setpoints", "malformed_frames",
               "crc_errors", "version_mismatch", "heartbeats", "feedback_frames")
    assert c["rx_frames"] == len(frames)
    assert sum(c[b] for b in buckets) == len(frames)
    finite = driver.measured_bar[np.isfinite(driver.measured_bar)]
    assert np.all((finite >= 0) & (finite <= 1.27))
    driver.close()
    bus.shutdown()


def test_close_leaves_an_injected_bus_open_and_closes_its_own() -> None:
    ch = channel()
    bus = can.Bus(interface="virtual", channel=ch)
    peer = can.Bus(interface="virtual", channel=ch)
    with ValveDriver(ValveBusConfig(channel=ch), bus=bus):
        pass
    bus.send(can.Message(arbitration_id=1, is_extended_id=False))  # still open
    assert peer.recv(0.0) is not None
    own = ValveDriver(ValveBusConfig(channel=ch))
    own.close()
    own.close()  # idempotent
    with pytest.raises(can.CanOperationError):
        own._bus.send(can.Message(arbitration_id=1, is_extended_id=False))
    bus.shutdown()
    peer.shutdown()


def test_a_multicast_bus_is_refused_outside_a_private_namespace_however_configured() -> None:
    # The config validator refuses it too; this is the place no built config gets around.
    from drivers.netns import confinement_problem
    from drivers.valve_driver import open_bus

    if confinement_problem() is None:
        pytest.skip("runs inside a private network namespace")
    with pytest.raises(can.CanInitializationError, match="private network namespace"):
        open_bus("udp_multicast", "239.74.163.2")
    with pytest.raises(can.CanInitializationError, match="private network namespace"):
        ValveDriver(ValveBusConfig(interface="udp_multicast", channel="239.74.163.2"))
