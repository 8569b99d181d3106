"""Valve CAN protocol: DBC contract, CRC, and the compiled codecs against cantools."""

from __future__ import annotations

import math
import re
from pathlib import Path

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import protocol
from drivers.crc8 import crc8_autosar, data_id_seed, frame_crc
from drivers.feedback_decoder import crc_ok, decode_status, pressures_into
from drivers.protocol import Fault, NodeState, ProtocolError, VentReason, encode_reference
from drivers.setpoint_encoder import SetpointEncoder

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
any_float = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)


def test_dbc_gives_the_documented_layout() -> None:
    lay = protocol.layout()
    assert lay.pressure_scale_bar == 0.005
    assert lay.wire_limit_bar == 1.2
    assert lay.wire_limit_raw == 240
    assert (lay.setpoint_period_s, lay.feedback_period_s, lay.status_period_s) == (
        0.002, 0.010, 0.050)


def test_node_ids_follow_the_base_formula() -> None:
    one = protocol.node_ids(1, 6)
    assert one.setpoint == (0x220,)
    assert (one.gripper_setpoint, one.feedback, one.gripper_feedback, one.status) == (
        0x228, (0x230,), 0x238, 0x23F)
    two = protocol.node_ids(2, 13)
    assert two.setpoint == (0x240, 0x241, 0x242)
    assert two.feedback == (0x250, 0x251, 0x252)
    assert protocol.node_ids(0, 48).status == 0x21F
    assert protocol.node_ids(46, 48).status == 0x7DF
    db = protocol.load_database()
    assert db.get_message_by_name("NodeStatus").frame_id == one.status


@pytest.mark.parametrize("node_id", [-1, 47, 1.0, "1"])
def test_bad_node_id_is_rejected_with_its_value(node_id: object) -> None:
    with pytest.raises(ValueError, match="node_id"):
        protocol.base_id(node_id)  # type: ignore[arg-type]


@pytest.mark.parametrize(("n", "banks"), [(1, 1), (6, 1), (7, 2), (12, 2), (48, 8)])
def test_bank_count(n: int, banks: int) -> None:
    assert protocol.n_banks(n) == banks


@pytest.mark.parametrize("n", [0, 49, -6, 6.0])
def test_bad_chamber_count_is_rejected(n: object) -> None:
    with pytest.raises(ValueError, match="n_chambers"):
        protocol.n_banks(n)  # type: ignore[arg-type]


def test_crc8_autosar_check_value() -> None:
    assert crc8_autosar(b"123456789") == 0xDF


def test_crc_worked_example_of_the_doc() -> None:
    assert frame_crc(0x220, bytes.fromhex("6428F000143C00")) == 0x10


def test_same_payload_gets_a_different_crc_on_every_id_of_a_page() -> None:
    # IDs sharing the high byte differ in one data-ID byte: a burst CRC-8 always detects.
    payload = bytes.fromhex("6428F000143C00")
    crcs = {frame_crc(can_id, payload) for can_id in range(0x200, 0x300)}
    assert len(crcs) == 256


def test_crc_ok_rejects_every_single_byte_corruption() -> None:
    frame = bytearray(bytes.fromhex("6428F000143C0010"))
    seed = data_id_seed(0x220)
    assert crc_ok(frame, seed)
    assert not crc_ok(frame, data_id_seed(0x221))
    for i in range(8):
        for value in range(256):
            if value == frame[i]:
                continue
            bad = bytearray(frame)
            bad[i] = value
            assert not crc_ok(bad, seed), (i, value)


_FRAME_LINE = re.compile(
    r"^(\d+\.\d{3})\s+(H->N|N->H)\s+0x([0-9A-F]{3})\s+((?:[0-9A-F]{2} ){7}[0-9A-F]{2})")


def test_every_example_frame_in_the_doc_is_valid() -> None:
    frames = [m for line in DOC.read_text().splitlines() if (m := _FRAME_LINE.match(line))]
    assert len(frames) >= 20
    db = protocol.load_database()
    for m in frames:
        can_id, data = int(m.group(3), 16), bytes.fromhex(m.group(4))
        assert frame_crc(can_id, data) == data[7], m.group(0)
        db.get_message_by_frame_id(can_id).decode(data)  # every bit declared, decodable
    first = db.get_message_by_frame_id(0x220).decode(bytes.fromhex(frames[0].group(4)))
    assert [first[f"P{k}"] for k in range(6)] == pytest.approx([0.5, 0.2, 1.2, 0.0, 0.1, 0.3])


@pytest.mark.parametrize(
    ("value", "raw"),
    [
        (math.nan, 0), (math.inf, 0), (-math.inf, 0), (-1.0, 0), (-0.0, 0), (0.0, 0),
        (5e-324, 0), (0.0025, 0), (0.0075, 2), (0.5, 100), (1.2, 240), (1.2000001, 240),
        (5.0, 240), (1e308, 240), (10**400, 240),
    ],
)
def test_setpoint_sanitising_rule(value: float, raw: int) -> None:
    assert SetpointEncoder(1.2).to_raw(value) == raw


def test_lower_configured_limit_clamps_to_it() -> None:
    enc = SetpointEncoder(1.0)
    assert enc.limit_raw == 200
    assert [enc.to_raw(v) for v in (0.999, 1.0, 1.1, math.inf)] == [200, 200, 200, 0]
    assert SetpointEncoder(0.0).to_raw(0.7) == 0
    assert SetpointEncoder(0.0123).limit_raw == 2  # floor: never above the configured limit


@pytest.mark.parametrize("limit", [1.2000001, 1.3, -0.1, math.nan, math.inf, "1.0"])
def test_limit_above_the_wire_limit_or_invalid_is_refused(limit: object) -> None:
    with pytest.raises(ValueError, match="limit_bar"):
        SetpointEncoder(limit)  # type: ignore[arg-type]


def test_non_numeric_setpoint_raises_type_error() -> None:
    with pytest.raises(TypeError):
        SetpointEncoder().encode_into(bytearray(8), ["high"], 0, 1, 0, False, 0)


@settings(max_examples=300, deadline=None)
@given(
    values=st.lists(any_float, min_size=6, max_size=6),
    count=st.integers(0, 6),
    counter=st.integers(0, 15),
    vent=st.booleans(),
    bank=st.integers(0, 7),
    limit=st.floats(0.0, 1.2),
)
def test_compiled_setpoint_encoder_equals_cantools(
    values: list[float], count: int, counter: int, vent: bool, bank: int, limit: float
) -> None:
    db = protocol.load_database()
    msg_def = db.get_message_by_name(protocol.SETPOINT_NAME.format(bank))
    can_id = protocol.node_ids(3, 48).setpoint[bank]
    enc = SetpointEncoder(limit)
    buf = bytearray(8)
    enc.encode_into(buf, values, 0, count, counter, vent, data_id_seed(can_id))
    raw = {f"P{k}": enc.to_raw(values[k]) if k < count else 0 for k in range(6)}
    ref = encode_reference(msg_def, {**raw, "AliveCounter": counter, "VentRequest": int(vent),
                                     "ReservedFlags": 0}, can_id)
    assert bytes(buf) == ref
    decoded = msg_def.decode(bytes(buf))
    assert all(0.0 <= decoded[f"P{k}"] <= min(limit, 1.2) for k in range(6))


@settings(max_examples=200, deadline=None)
@given(raw=st.lists(st.integers(0, 255), min_size=6, max_size=6), counter=st.integers(0, 15),
       vented=st.integers(0, 1), count=st.integers(1, 6))
def test_feedback_decoder_equals_cantools(raw: list[int], counter: int, vented: int,
                                          count: int) -> None:
    db = protocol.load_database()
    msg_def = db.get_message_by_name(protocol.FEEDBACK_NAME.format(0))
    can_id = protocol.node_ids(1, 6).feedback[0]
    data = encode_reference(msg_def, {**{f"P{k}": r for k, r in enumerate(raw)},
                                      "AliveCounter": counter, "Vented": vented,
                                      "ReservedFlags": 0}, can_id)
    assert crc_ok(data, data_id_seed(can_id))
    out = np.full(8, -1.0)
    pressures_into(data, out, 1, count, protocol.layout().pressure_scale_bar)
    ref = msg_def.decode(data, decode_choices=False)
    assert out[0] == -1.0 and np.all(out[1 + count:] == -1.0)  # nothing outside the slice
    for k in range(count):
        if raw[k] == protocol.RAW_SENSOR_INVALID:
            assert math.isnan(out[1 + k])
        else:
            assert out[1 + k] == ref[f"P{k}"]


@settings(max_examples=200, deadline=None)
@given(state=st.sampled_from(NodeState), reason=st.sampled_from(VentReason),
       faults=st.integers(0, 0x7F), counts=st.lists(st.integers(0, 255), min_size=4,
                                                     max_size=4), counter=st.integers(0, 15))
def test_status_decoder_equals_cantools(state: NodeState, reason: VentReason, faults: int,
                                        counts: list[int], counter: int) -> None:
    db = protocol.load_database()
    msg_def = db.get_message_by_name(protocol.STATUS_NAME)
    bits = {f"Fault{''.join(w.capitalize() for w in f.name.split('_'))}": int(bool(faults & f))
            for f in Fault}
    sig = {"NodeState": int(state), "VentReason": int(reason), **bits, "FaultReserved": 0,
           "RejectedCount": counts[0], "CrcErrorCount": counts[1],
           "CounterErrorCount": counts[2], "LimitErrorCount": counts[3],
           "AliveCounter": counter, "ProtocolVersion": protocol.PROTOCOL_VERSION}
    data = encode_reference(msg_def, sig, 0x23F)
    fields = decode_status(data)
    assert fields is not None
    assert (fields.state, fields.vent_reason, fields.faults) == (state, reason, faults)
    assert (fields.rejected, fields.crc_errors, fields.counter_errors,
            fields.limit_errors) == tuple(counts)
    assert (fields.alive_counter, fields.version) == (counter, protocol.PROTOCOL_VERSION)
    assert msg_def.decode(data, decode_choices=False)["NodeState"] == int(state)


def test_status_with_unknown_state_is_not_decoded() -> None:
    assert decode_status(bytes([0x07, 0, 0, 0, 0, 0, 0x10, 0])) is None
    assert decode_status(bytes([0xF2, 0, 0, 0, 0, 0, 0x10, 0])) is None


def _edited(old: str, new: str) -> cantools.database.can.Database:
    text = protocol.DBC_PATH.read_text()
    assert old in text
    return cantools.database.load_string(text.replace(old, new), database_format="dbc")


@pytest.mark.parametrize(
    ("old", "new", "complaint"),
    [
        (' SG_ VentRequest : 52|1@1+', ' SG_ Vent : 52|1@1+', "signals"),
        ('SG_ P0 : 0|8@1+ (0.005,0) [0|1.2]', 'SG_ P0 : 0|8@1+ (0.01,0) [0|1.2]', "scale"),
        ('[0|1.2] "bar"', '[0|1.25] "bar"', "1.2"),
        ('SG_ Crc : 56|8@1+', 'SG_ Crc : 56|8@1-', "signed"),
        (" 575 ", " 1023 ", "block"),  # NodeStatus moved out of node 1's ID block
    ],
)
def test_layout_check_refuses_a_dbc_the_compiled_codec_does_not_follow(
    old: str, new: str, complaint: str
) -> None:
    with pytest.raises(ProtocolError, match=complaint):
        protocol.check_layout(_edited(old, new))


@given(st.floats(min_value=1.0, max_value=1e5))
def test_an_unchanged_gripper_setpoint_is_refreshed_within_its_refresh_time(rate_hz: float
                                                                            ) -> None:
    every = protocol.gripper_every(rate_hz)
    assert 1 <= every <= 255
    assert every == 1 or every / rate_hz <= protocol.GRIPPER_REFRESH_S + 1e-12
    assert [protocol.gripper_every(r) for r in (50, 100, 500, 1000)] == [1, 1, 5, 10]
