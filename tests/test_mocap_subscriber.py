"""MocapSubscriber's own checks, fed sample by sample through its Zenoh callbacks (no network):
partial frames counted, jumps rejected, a second source on a key counted and logged."""

from __future__ import annotations

import logging
import time
import types

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from softarmd.wire.codec import encode_pose, encode_pose_frame
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import MocapSubscriber

KEYS = WireKeys()
BODIES = KEYS.bodies
NB = len(BODIES)
MS = 1_000_000
FRAME_NS = 10 * MS  # 100 Hz mocap
POS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.135], [0.0, 0.0, -0.27]])
QUAT = (0.0, 1.0, 0.0, 0.0)


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = _Payload(data)


class _Sub:
    def undeclare(self) -> None:
        pass


class FakeSession:
    """Collects the subscriber callbacks so the test can deliver samples itself."""

    def __init__(self) -> None:
        self.callbacks: dict[str, object] = {}

    def declare_subscriber(self, key: str, callback) -> _Sub:
        self.callbacks[key] = callback
        return _Sub()

    def put(self, body: str, seq: int, t_ns: int, p) -> None:
        self.callbacks[KEYS.mocap(body)](_Sample(encode_pose(body, seq, t_ns, p, QUAT)))


def make(speed: float | None = 3.0) -> tuple[FakeSession, MocapSubscriber]:
    session = FakeSession()
    return session, MocapSubscriber(session, KEYS, stale_s=1.0, speed_max_m_s=speed)


@settings(max_examples=80, deadline=None)
@given(delivered=st.lists(st.lists(st.booleans(), min_size=NB, max_size=NB), min_size=1,
                          max_size=30))
def test_partial_frames_are_counted_once_each(delivered: list[list[bool]]) -> None:
    session, sub = make()
    t0 = time.time_ns() - 500 * MS
    for k, mask in enumerate(delivered):
        for b, body in enumerate(BODIES):
            if mask[b]:
                session.put(body, k, t0 + k * FRAME_NS, POS[b])
    seen = [k for k, mask in enumerate(delivered) if any(mask)]
    # A frame is known to be partial once a newer one arrives; the newest one is still open.
    expected = sum(1 for k in seen[:-1] if not all(delivered[k]))
    assert sub.decoder.rejected["partial_frame"] == expected
    assert sub.received_counts().sum() == sum(map(sum, delivered))


def test_bodies_stamped_with_different_clocks_are_partial_frames() -> None:
    session, sub = make()
    t0 = time.time_ns() - 500 * MS
    for k in range(10):
        for b, body in enumerate(BODIES):  # each body read its own clock: t_ns differ
            session.put(body, k, t0 + k * FRAME_NS + b * 1000, POS[b])
    assert sub.decoder.rejected["partial_frame"] == 10 * NB - 1  # every sample but the last


def test_a_jumping_second_source_is_rejected_counted_and_logged_once(caplog) -> None:
    session, sub = make()
    t0 = time.time_ns() - 500 * MS
    caplog.set_level(logging.WARNING, logger="softarmd.mocap")
    for k in range(20):
        t = t0 + k * FRAME_NS
        for b, body in enumerate(BODIES):
            session.put(body, k, t, POS[b])  # the genuine source
            session.put(body, 10_000 + k, t, POS[b] + [1.0, 0.0, 0.0])  # a rogue, 1 m away
    assert sub.decoder.rejected["jump"] == 20 * NB
    assert (sub.received_counts() == 20).all()  # the genuine source was never locked out
    out = np.zeros((NB, 3))
    sub.read_into(out, np.zeros((NB, 4)), np.zeros(NB, np.int64), np.zeros(NB, np.int64))
    np.testing.assert_array_equal(out, POS)
    warnings = [r for r in caplog.records if "second source" in r.getMessage()]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]  # rate-limited
    assert "jump" in warnings[0].getMessage() and "ACL" in warnings[0].getMessage()


def test_a_sequence_takeover_does_not_pass_silently(caplog) -> None:
    """A rogue with plausible poses and higher sequence numbers takes the key over: the leap
    is counted, the genuine source's samples are counted as out of order, and it is logged."""
    session, sub = make()
    t0 = time.time_ns() - 500 * MS
    caplog.set_level(logging.WARNING, logger="softarmd.mocap")
    for k in range(5):
        session.put("seg2", k, t0 + k * FRAME_NS, POS[2])
    for k in range(5, 15):
        t = t0 + k * FRAME_NS
        session.put("seg2", 1_000_000 + k, t, POS[2])  # rogue: same place, higher seq
        session.put("seg2", k, t, POS[2])  # genuine
    assert sub.seq_jumps == 1
    assert sub.decoder.rejected["out_of_order"] == 10
    assert sub.suspect_samples == 11
    assert any("second source" in r.getMessage() and "seq leapt" in r.getMessage()
               for r in caplog.records)


def test_one_source_with_dropped_samples_raises_no_suspicion(caplog) -> None:
    session, sub = make()
    t0 = time.time_ns() - 500 * MS
    caplog.set_level(logging.WARNING, logger="softarmd.mocap")
    for k in range(0, 100, 7):  # every 7th sample arrives: seq gaps that time explains
        session.put("seg1", k, t0 + k * FRAME_NS, POS[1] + [0.001 * k, 0.0, 0.0])
    assert sub.suspect_samples == 0 and sub.seq_jumps == 0
    assert not caplog.records


# ---- frame samples ------------------------------------------------------------------------

def put_frame(session: FakeSession, k: int, t_ns: int, mask=None, pos=POS) -> None:
    poses = [(b, k, t_ns, pos[i], QUAT) for i, b in enumerate(BODIES)
             if mask is None or mask[i]]
    session.callbacks[KEYS.mocap_frame](_Sample(encode_pose_frame(poses)))


@settings(max_examples=80, deadline=None)
@given(delivered=st.lists(st.lists(st.booleans(), min_size=NB, max_size=NB), min_size=1,
                          max_size=30))
def test_frame_samples_count_partial_frames_as_body_samples_do(
    delivered: list[list[bool]],
) -> None:
    (s_frames, by_frame), (s_bodies, by_body) = make(), make()
    t0 = time.time_ns() - 500 * MS
    for k, mask in enumerate(delivered):
        if any(mask):
            put_frame(s_frames, k, t0 + k * FRAME_NS, mask)
        for b, body in enumerate(BODIES):
            if mask[b]:
                s_bodies.put(body, k, t0 + k * FRAME_NS, POS[b])
    assert by_frame.decoder.rejected == by_body.decoder.rejected
    np.testing.assert_array_equal(by_frame.received_counts(), by_body.received_counts())
    out_f = [np.zeros((NB, 3)), np.zeros((NB, 4)), np.zeros(NB, np.int64), np.zeros(NB, np.int64)]
    out_b = [a.copy() for a in out_f]
    by_frame.read_into(*out_f)
    by_body.read_into(*out_b)
    for a, b in zip(out_f, out_b, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_frame_sample_is_stored_whole_and_written_to_the_core_once() -> None:
    from softarmd.daemon.companion import SharedMocapSubscriber

    session = FakeSession()
    sub = SharedMocapSubscriber(session, KEYS, n_bodies=NB, stale_s=1.0)
    writes = []
    sub.seqlock = types.SimpleNamespace(write=lambda bufs: writes.append(bufs[2].copy()))
    t = time.time_ns() - 100 * MS
    put_frame(session, 0, t)
    assert len(writes) == 1 and (writes[0] == t).all()  # every body, one write
    for b, body in enumerate(BODIES):
        session.put(body, 1, t + FRAME_NS, POS[b])
    assert len(writes) == 1 + NB  # per body: a write per sample
    put_frame(session, 1, t + FRAME_NS)  # replayed: every element out of order
    assert len(writes) == 1 + NB and sub.decoder.rejected["out_of_order"] == NB


def test_a_second_source_on_the_frame_key_is_logged(caplog) -> None:
    session, sub = make()
    t = time.time_ns() - 100 * MS
    put_frame(session, 5, t)
    with caplog.at_level(logging.WARNING, logger="softarmd.mocap"):
        put_frame(session, 6, t + FRAME_NS, pos=POS + 2.0)  # 2 m in 10 ms
    assert sub.decoder.rejected["jump"] == NB and sub.suspect_samples == 1
    assert KEYS.mocap_frame in caplog.text
