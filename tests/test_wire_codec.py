"""Pose codec: round trips, and hostile input rejected with a counted reason, never raising."""

import json
import math
import types

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softarmd.wire.codec import (
    MAX_POSE_BYTES,
    REJECT_REASONS,
    PayloadError,
    PoseDecoder,
    dumps,
    encode_pose,
    encode_pose_frame,
    loads_object,
    to_jsonable,
)

BODIES = ("base", "seg1", "seg2")
T0 = 1_700_000_000_000_000_000  # a CLOCK_REALTIME ns value
RX = T0 + 1_000_000  # received 1 ms after the source timestamp
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def pose_obj(**over):
    obj = {"v": 1, "body": "seg1", "seq": 1, "t_ns": T0, "p_m": [0.01, -0.02, -0.25]}
    obj["q_wxyz"] = [1.0, 0.0, 0.0, 0.0]
    obj.update(over)
    return obj


def raw(obj):
    return json.dumps(obj).encode()


def total(dec):
    return dec.accepted + sum(dec.rejected.values())


def test_round_trip_preserves_values_and_normalises_the_quaternion():
    dec = PoseDecoder(BODIES)
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q = q / np.linalg.norm(q) * 1.004  # slightly off unit, within tolerance
    s = dec.decode(encode_pose("seg2", 7, T0, [0.1, -0.2, 0.3], q), RX, 2)
    assert s is not None
    assert (s.body_index, s.seq, s.t_ns) == (2, 7, T0)
    assert s.p_m == (0.1, -0.2, 0.3)
    assert math.isclose(sum(c * c for c in s.q_wxyz), 1.0, rel_tol=1e-12)
    np.testing.assert_allclose(s.q_wxyz, q / np.linalg.norm(q), rtol=1e-12)
    assert dec.accepted == 1 and sum(dec.rejected.values()) == 0


@SETTINGS
@given(
    p=st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3),
    q=st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
        lambda v: sum(c * c for c in v) > 0.25
    ),
    seq=st.integers(0, 2**63 - 1),
    body=st.sampled_from(BODIES),
)
def test_round_trip_is_exact_for_any_valid_pose(p, q, seq, body):
    n = math.sqrt(sum(c * c for c in q))
    q = [c / n for c in q]
    dec = PoseDecoder(BODIES)
    s = dec.decode(encode_pose(body, seq, T0, p, q), RX)
    assert s is not None, dec.rejected
    assert s.p_m == tuple(p) and s.seq == seq and s.body_index == BODIES.index(body)
    np.testing.assert_allclose(s.q_wxyz, q, atol=1e-12)


def test_rejected_has_every_reason_at_zero_initially():
    assert PoseDecoder(BODIES).rejected == dict.fromkeys(REJECT_REASONS, 0)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "malformed"),
        (b"\xff\xfe\x00", "malformed"),
        (b"{not json", "malformed"),
        (json.dumps(pose_obj()).encode("utf-16"), "malformed"),  # only UTF-8 is valid
        (b"[" * 200 + b"]" * 200, "schema"),
        (b"x" * (MAX_POSE_BYTES + 1), "too_large"),
        (b"[1, 2, 3]", "schema"),
        (b'"pose"', "schema"),
        (b"null", "schema"),
        (raw({k: v for k, v in pose_obj().items() if k != "v"}), "schema"),
        (raw(pose_obj(v=2)), "version"),
        (raw(pose_obj(v="1")), "version"),
        (raw(pose_obj(v=True)), "version"),
        (raw(pose_obj(extra=1)), "schema"),
        (raw({k: v for k, v in pose_obj().items() if k != "q_wxyz"}), "schema"),
        (raw(pose_obj(seq=1.0)), "schema"),
        (raw(pose_obj(seq=True)), "schema"),
        (raw(pose_obj(seq="1")), "schema"),
        (raw(pose_obj(t_ns=float(T0))), "schema"),
        (raw(pose_obj(body=1)), "schema"),
        (raw(pose_obj(p_m=[0, 0])), "schema"),
        (raw(pose_obj(p_m=[0, 0, 0, 0])), "schema"),
        (raw(pose_obj(p_m={"x": 0})), "schema"),
        (raw(pose_obj(p_m=[0, "0", 0])), "schema"),
        (raw(pose_obj(p_m=[0, None, 0])), "schema"),
        (raw(pose_obj(p_m=[0, True, 0])), "schema"),
        (raw(pose_obj(q_wxyz=[1, 0, 0])), "schema"),
        (raw(pose_obj(body="seg9")), "unknown_body"),
        (raw(pose_obj(body="base")), "body_mismatch"),  # arrived on the seg1 key
        (raw(pose_obj(p_m=[float("nan"), 0, 0])), "non_finite"),  # the NaN token
        (raw(pose_obj(q_wxyz=[float("inf"), 0, 0, 0])), "non_finite"),
        (raw(pose_obj()).replace(b"0.01", b"1e999"), "non_finite"),
        (raw(pose_obj()).replace(b"0.01", b"-Infinity"), "non_finite"),
        (raw(pose_obj(p_m=[11.0, 0, 0])), "out_of_range"),
        (raw(pose_obj(p_m=[10**310, 0, 0])), "out_of_range"),
        (raw(pose_obj(seq=-1)), "out_of_range"),
        (raw(pose_obj(seq=2**63)), "out_of_range"),
        (raw(pose_obj(t_ns=0)), "out_of_range"),
        (raw(pose_obj(q_wxyz=[0.5, 0, 0, 0])), "quat_norm"),
        (raw(pose_obj(q_wxyz=[0, 0, 0, 0])), "quat_norm"),
        (raw(pose_obj(q_wxyz=[1, 1, 0, 0])), "quat_norm"),
        (raw(pose_obj(t_ns=RX - 60_000_000)), "stale"),  # 60 ms old, limit 50 ms
        (raw(pose_obj(t_ns=RX + 60_000_000)), "future"),
    ],
)
def test_malformed_sample_is_rejected_with_its_reason(payload, reason):
    dec = PoseDecoder(BODIES, stale_s=0.05)
    assert dec.decode(payload, RX, 1) is None
    assert dec.rejected[reason] == 1
    assert total(dec) == 1 and dec.accepted == 0


def test_deeply_nested_payload_is_counted_not_raised():
    dec = PoseDecoder(BODIES)
    assert dec.decode("[" * 100_000, RX, 1) is None  # longer than the limit anyway
    assert dec.decode(b"[" * 500, RX, 1) is None
    assert total(dec) == 2 and dec.accepted == 0


@SETTINGS
@given(payload=st.binary(max_size=2 * MAX_POSE_BYTES))
def test_random_bytes_never_raise_and_are_counted(payload):
    dec = PoseDecoder(BODIES)
    s = dec.decode(payload, RX, 1)
    assert s is None
    assert sum(dec.rejected.values()) == 1


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=6)
    ),
    max_leaves=10,
)


@SETTINGS
@given(
    field=st.sampled_from(["v", "body", "seq", "t_ns", "p_m", "q_wxyz"]),
    value=json_values,
)
def test_any_wrong_field_value_is_rejected_or_valid_never_raises(field, value):
    dec = PoseDecoder(BODIES)
    s = dec.decode(raw(pose_obj(**{field: value})), RX, 1)
    assert total(dec) == 1
    if s is not None:  # hypothesis found an equivalent valid value: it must really be valid
        assert s.body_index == 1 and isinstance(s.seq, int)
        assert all(math.isfinite(c) for c in (*s.p_m, *s.q_wxyz))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(obj=st.dictionaries(st.text(max_size=8), json_values, max_size=6))
def test_random_objects_never_raise(obj):
    dec = PoseDecoder(BODIES)
    assert dec.decode(raw(obj), RX, 1) is None
    assert sum(dec.rejected.values()) == 1


def test_non_bytes_payload_is_counted_not_raised():
    dec = PoseDecoder(BODIES)
    for junk in (None, 42, object(), [b"x"]):
        assert dec.decode(junk, RX, 1) is None
    assert sum(dec.rejected.values()) == 4


@SETTINGS
@given(seqs=st.lists(st.integers(0, 50), min_size=1, max_size=40))
def test_seq_must_strictly_increase_per_body(seqs):
    dec = PoseDecoder(BODIES)
    last = -1
    for seq in seqs:
        s = dec.decode(encode_pose("seg1", seq, T0, [0, 0, 0], [1, 0, 0, 0]), RX, 1)
        assert (s is not None) == (seq > last)
        last = max(last, seq)
    assert dec.rejected["out_of_order"] == sum(
        1 for i, q in enumerate(seqs) if q <= max([-1, *seqs[:i]])
    )


def test_replayed_sample_is_rejected_and_bodies_are_independent():
    dec = PoseDecoder(BODIES)
    a = encode_pose("seg1", 5, T0, [0, 0, 0], [1, 0, 0, 0])
    assert dec.decode(a, RX, 1) is not None
    assert dec.decode(a, RX, 1) is None  # replay
    assert dec.decode(encode_pose("seg1", 4, T0, [0, 0, 0], [1, 0, 0, 0]), RX, 1) is None
    assert dec.rejected["out_of_order"] == 2
    # base has its own sequence: seq 0 is fine there.
    assert dec.decode(encode_pose("base", 0, T0, [0, 0, 0], [1, 0, 0, 0]), RX, 0) is not None


def test_publisher_restart_with_fresh_timestamps_is_accepted_and_counted():
    dec = PoseDecoder(BODIES, stale_s=0.05)
    assert dec.decode(encode_pose("seg1", 900, T0, [0, 0, 0], [1, 0, 0, 0]), RX, 1)
    later = T0 + 2_000_000_000  # 2 s later, seq restarted from 0
    s = dec.decode(encode_pose("seg1", 0, later, [0, 0, 0], [1, 0, 0, 0]), later + 1000, 1)
    assert s is not None and s.seq == 0
    assert dec.seq_resets == 1 and dec.rejected["out_of_order"] == 0


def test_stale_limit_follows_stale_s():
    strict = PoseDecoder(BODIES, stale_s=0.001)
    lax = PoseDecoder(BODIES, stale_s=0.5)
    payload = encode_pose("seg1", 1, T0, [0, 0, 0], [1, 0, 0, 0])
    rx = T0 + 10_000_000  # 10 ms old
    assert strict.decode(payload, rx, 1) is None and strict.rejected["stale"] == 1
    assert lax.decode(payload, rx, 1) is not None


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_decoder_refuses_a_bad_stale_limit(bad):
    with pytest.raises(ValueError, match="stale_s"):
        PoseDecoder(BODIES, stale_s=bad)


def test_encode_pose_refuses_non_finite():
    with pytest.raises(ValueError):
        encode_pose("seg1", 0, T0, [float("nan"), 0, 0], [1, 0, 0, 0])


def test_to_jsonable_converts_numpy_and_nulls_non_finite():
    out = to_jsonable(
        {"a": np.array([[1.0, np.nan], [np.inf, 2.0]]), "b": (np.int64(3), np.float32(0.5))}
    )
    assert out == {"a": [[1.0, None], [None, 2.0]], "b": [3, 0.5]}
    with pytest.raises(ValueError, match=r"\$\.g\[1\]"):
        to_jsonable({"g": [1.0, float("nan")]}, strict=True)
    with pytest.raises(TypeError, match=r"\$\.x"):
        to_jsonable({"x": object()})
    with pytest.raises(TypeError, match="not a string"):
        to_jsonable({1: 2})


def test_dumps_and_loads_object_round_trip_with_version():
    payload = dumps({"state": "RUNNING", "x": np.zeros(3)})
    assert loads_object(payload, 1024) == {"state": "RUNNING", "x": [0.0, 0.0, 0.0], "v": 1}
    for bad, match in [
        (b"[]", "JSON object"),
        (b"{}", '"v"'),
        (b'{"v": 2}', "version"),
        (b"\xff", "UTF-8"),
        (b"x" * 2000, "limit"),
    ]:
        with pytest.raises(PayloadError, match=match):
            loads_object(bad, 1024)


def test_dumps_writes_what_the_sanitiser_would():
    """The fast encoder and to_jsonable give the same JSON, including the cases orjson alone
    cannot take (strided arrays, other mappings, ints beyond 64 bits); strict still flags NaN."""
    grid = np.arange(12.0).reshape(3, 4)
    grid[1, 1] = np.nan
    obj = {"a": grid, "col": grid[:, 1], "f32": np.float32(0.5), "n": np.int64(-3),
           "flag": np.bool_(True), "inf": -math.inf, "big": 2**70, "t": (1, None, "s"),
           "m": types.MappingProxyType({"k": np.uint8(7)}), "none": None}
    want = {**to_jsonable(obj), "v": 1}
    assert json.loads(dumps(obj)) == want
    assert want["col"] == [1.0, None, 9.0] and want["inf"] is None
    with pytest.raises(ValueError, match=r"\$\.a\[1\]\[1\]"):
        dumps({"a": grid}, strict=True)
    with pytest.raises(TypeError, match=r"\$\.deep\.x"):
        dumps({"deep": {"x": object()}})
    with pytest.raises(TypeError, match="not a string"):
        dumps({"ok": 1, 2: 3})


# --- physically impossible jumps (limits.mocap_speed_max_m_s) -------------------------------

SPEED = 3.0  # m/s, the config default
MS = 1_000_000


@SETTINGS
@given(
    dt_ms=st.integers(1, 2000),
    direction=st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3).filter(
        lambda v: sum(c * c for c in v) > 1e-2),
    factor=st.floats(1.05, 1e3),
    seq_step=st.integers(1, 10**9),
)
def test_a_jump_faster_than_the_bound_is_rejected_and_keeps_the_source(dt_ms, direction, factor,
                                                                       seq_step):
    dec = PoseDecoder(BODIES, stale_s=5.0, speed_max_m_s=SPEED)
    p0 = [0.01, -0.02, -0.25]
    assert dec.decode(raw(pose_obj(p_m=p0)), RX, 1) is not None
    n = math.sqrt(sum(c * c for c in direction))
    # Beyond speed x time + the 1 cm slack, and inside the 10 m position range.
    dist = min((SPEED * dt_ms * 1e-3 + 0.01) * factor, 9.0)
    p1 = [a + dist * c / n for a, c in zip(p0, direction, strict=True)]
    t1 = T0 + dt_ms * MS
    jumped = raw(pose_obj(seq=1 + seq_step, t_ns=t1, p_m=p1))
    assert dec.decode(jumped, t1 + MS, 1) is None
    assert dec.rejected["jump"] == 1
    # A rejected jump records nothing: the genuine next sample (seq 2) is still accepted.
    genuine = raw(pose_obj(seq=2, t_ns=t1, p_m=p0))
    assert dec.decode(genuine, t1 + MS, 1) is not None, dec.rejected


@SETTINGS
@given(dt_ms=st.integers(1, 2000), fraction=st.floats(0, 0.99),
       direction=st.sampled_from([(1, 0, 0), (0, -1, 0), (0.6, 0, 0.8)]))
def test_motion_within_the_bound_is_accepted(dt_ms, fraction, direction):
    dec = PoseDecoder(BODIES, stale_s=5.0, speed_max_m_s=SPEED)
    p0 = [0.01, -0.02, -0.25]
    assert dec.decode(raw(pose_obj(p_m=p0)), RX, 1) is not None
    dist = (SPEED * dt_ms * 1e-3 + 0.01) * fraction
    p1 = [a + dist * c for a, c in zip(p0, direction, strict=True)]
    t1 = T0 + dt_ms * MS
    assert dec.decode(raw(pose_obj(seq=2, t_ns=t1, p_m=p1)), t1 + MS, 1) is not None
    assert dec.rejected["jump"] == 0


def test_one_metre_jump_is_rejected_and_no_bound_means_no_check():
    for speed, rejected in ((SPEED, 1), (None, 0)):
        dec = PoseDecoder(BODIES, speed_max_m_s=speed)
        assert dec.decode(raw(pose_obj()), RX, 1) is not None
        t1 = T0 + 10 * MS
        dec.decode(raw(pose_obj(seq=2, t_ns=t1, p_m=[1.01, -0.02, -0.25])), t1 + MS, 1)
        assert dec.rejected["jump"] == rejected


@pytest.mark.parametrize("speed", [0.0, -1.0, math.nan, math.inf])
def test_bad_speed_bound_is_refused(speed):
    with pytest.raises(ValueError, match="speed_max_m_s"):
        PoseDecoder(BODIES, speed_max_m_s=speed)


# ---- frame samples (mocap/frame) ----------------------------------------------------------

def test_a_frame_decodes_to_the_samples_each_body_key_would_give():
    poses = [(b, 7, T0, [0.01 * i, 0.0, -0.1 * i], [1.0, 0.0, 0.0, 0.0])
             for i, b in enumerate(BODIES)]
    one, per_body = PoseDecoder(BODIES), PoseDecoder(BODIES)
    got = one.decode_frame(encode_pose_frame(poses), RX)
    ref = [per_body.decode(encode_pose(*pose), RX, i) for i, pose in enumerate(poses)]
    assert got == ref and one.accepted == 3 and sum(one.rejected.values()) == 0


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\xff\xfe", "malformed"),
    (b"{}", "schema"),  # an object, not a list
    (b"[]", "schema"),
    (json.dumps([pose_obj(body=b, seq=i) for i, b in enumerate(BODIES * 2)]).encode(),
     "schema"),  # more elements than bodies
    (b"[" + b" " * (3 * MAX_POSE_BYTES) + b"]", "too_large"),
])
def test_a_payload_that_is_no_frame_counts_one_reason(payload, reason):
    dec = PoseDecoder(BODIES)
    assert dec.decode_frame(payload, RX) == []
    assert dec.rejected[reason] == 1 and total(dec) == 1


def test_each_bad_element_of_a_frame_counts_its_own_reason_and_the_rest_are_kept():
    dec = PoseDecoder(BODIES)
    frame = [pose_obj(body="base"), pose_obj(body="seg1", p_m=[1e9, 0, 0]), "not a pose"]
    got = dec.decode_frame(json.dumps(frame).encode(), RX)
    assert [s.body_index for s in got] == [0]
    assert dec.rejected["out_of_range"] == 1 and dec.rejected["schema"] == 1
    assert total(dec) == 3
    again = dec.decode_frame(json.dumps([pose_obj(body="base")]).encode(), RX)
    assert again == [] and dec.rejected["out_of_order"] == 1  # same checks as per body


@SETTINGS
@given(obj=st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(), c,
                                                                            max_size=4),
                        max_leaves=20))
def test_random_frames_never_raise_and_every_element_is_counted(obj):
    dec = PoseDecoder(BODIES)
    got = dec.decode_frame(json.dumps(obj).encode(), RX)
    counted = total(dec)
    if isinstance(obj, list) and 0 < len(obj) <= len(BODIES):
        assert counted == len(obj) and len(got) == dec.accepted
    else:
        assert counted == 1 and got == []


def test_encode_pose_frame_refuses_non_finite():
    with pytest.raises(ValueError):
        encode_pose_frame([("base", 0, T0, [math.nan, 0, 0], [1, 0, 0, 0])])
