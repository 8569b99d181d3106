"""The shared-memory exchange between the real-time core and its companion.

The mocap seqlock under torn and abandoned writes: a reader interleaved at any store of the
writer, or after a writer that died mid-write, either gets one frame exactly as written or
nothing, never a mix; and the message and record rings keep order and refuse when full.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from softarmd.daemon.core import MOCAP_FIELDS, CoreShape, ShmMocapSource, build_layout
from softarmd.daemon.shm import (
    Layout,
    MsgRing,
    RecordRing,
    Segment,
    Seqlock,
    add_msg_ring,
    add_record_ring,
)

NB = 3


def _mocap_segment() -> Segment:
    """The core's segment (its mocap seqlock as the core lays it out) for NB bodies."""
    return Segment(build_layout(CoreShape(n=NB - 1, n_chambers=6, n_coeffs=4, rows_max=2,
                                          records=2)))


def _frame(k: int) -> tuple[np.ndarray, ...]:
    """Frame k: every element says k, so any mix of two frames is visible."""
    return (np.full((NB, 3), k + 0.25), np.full((NB, 4), k + 0.5), np.full(NB, 1000 + k),
            np.full(NB, k), np.full(NB, 7000 + k))


def _which(arrays: tuple[np.ndarray, ...]) -> int | None:
    """The frame number if `arrays` is exactly one written frame, else None."""
    k = int(arrays[3][0])
    want = _frame(k)
    same = all(np.array_equal(a, w) for a, w in zip(arrays, want, strict=True))
    return k if same else None


# A schedule: for each frame, how many of the writer's stores happen before the reader looks
# (reads happen there and once more after the store count), and whether the writer dies there.
schedules = st.lists(st.tuples(st.integers(0, 11), st.booleans(), st.integers(1, 3)),
                     min_size=1, max_size=25)


@settings(max_examples=300, deadline=None)
@given(schedules)
def test_the_mocap_seqlock_never_yields_a_mixed_frame(schedule) -> None:
    seg = _mocap_segment()
    try:
        lock = Seqlock(seg.v, "mocap", MOCAP_FIELDS)
        reader = ShmMocapSource(seg.v, NB)
        out = (np.zeros((NB, 3)), np.zeros((NB, 4)), np.zeros(NB, np.int64),
               np.zeros(NB, np.int64), np.zeros(NB, np.int64))
        complete: list[int] = []  # frames whose write finished
        for k, (stores, dies, reads) in enumerate(schedule, start=1):
            aborted = False
            for done, _ in enumerate(lock.write_steps(_frame(k)), start=1):
                if done != stores + 1:
                    continue
                for _ in range(reads):  # the reader looks in the middle of this write
                    reader.read_into(*out[:4], out_rx_mono_ns=out[4])
                    got = _which(out)
                    # A whole frame that was completely written, or (before the first one)
                    # the empty initial state: never a mix, never the one being written.
                    if complete:
                        assert got in complete, (got, out)
                    else:
                        assert got is None
                if dies:  # the writer stops here for good; the next one starts over
                    aborted = True
                    break
            if not aborted:
                complete.append(k)
                assert reader.read_into(*out[:4], out_rx_mono_ns=out[4]) is True
                assert _which(out) == k  # no write in progress: the newest frame
                # Nothing written since: the reader says so and the arrays keep the frame.
                assert reader.read_into(*out[:4], out_rx_mono_ns=out[4]) is False
                assert _which(out) == k
    finally:
        seg.close()


def test_the_loops_mocap_input_takes_a_frame_once_and_skips_an_unchanged_segment() -> None:
    from softarmd.daemon.mocap_input import MocapInput

    seg = _mocap_segment()
    try:
        lock = Seqlock(seg.v, "mocap", MOCAP_FIELDS)
        mocap = MocapInput(ShmMocapSource(seg.v, NB), NB)
        assert not mocap.read()  # nothing written yet
        lock.write(_frame(1))
        assert mocap.read() and mocap.frames == 1 and mocap.last_frame_t_ns == 1001
        assert not mocap.read() and mocap.frames == 1  # unchanged: no second frame
        partial = _frame(2)
        partial[2][-1] = 1003  # the last body already from the next capture
        lock.write(partial)
        assert not mocap.read() and mocap.partial == 1
        assert not mocap.read() and mocap.partial == 1  # the same incomplete frame, once
        lock.write(_frame(3))
        assert mocap.read() and mocap.last_frame_t_ns == 1003
    finally:
        seg.close()


def test_a_write_after_a_dead_writer_is_read_whole() -> None:
    seg = _mocap_segment()
    try:
        lock = Seqlock(seg.v, "mocap", MOCAP_FIELDS)
        steps = lock.write_steps(_frame(1))
        next(steps), next(steps)  # the writer dies after half of the positions
        bufs = tuple(np.zeros_like(a) for a in lock.arrays)
        frame, fields = lock.local()
        assert lock.read_into(bufs) == -1  # odd sequence: never taken
        assert lock.read_frame(frame) == -1
        lock.write(_frame(2))
        assert lock.read_into(bufs) > 0 and _which(bufs) == 2
        assert lock.read_frame(frame) > 0 and _which(fields) == 2  # one copy, same frame
    finally:
        seg.close()


def test_the_message_ring_keeps_order_and_refuses_when_full() -> None:
    lay = Layout()
    add_msg_ring(lay, "m", 4, 32)
    seg = Segment(lay)
    try:
        ring = MsgRing(seg.v, "m")
        assert not ring.put(b"x" * 33)  # too large: nothing written
        assert all(ring.put(bytes([i]) * (i + 1)) for i in range(4))
        assert not ring.put(b"full") and ring.refused == 2
        assert [ring.get() for _ in range(5)] == [b"\x00", b"\x01" * 2, b"\x02" * 3,
                                                 b"\x03" * 4, None]
        assert ring.put(b"again") and ring.get() == b"again"
    finally:
        seg.close()


def test_the_record_ring_drops_when_full_and_drains_in_order() -> None:
    dt = np.dtype([("cycle", "<u8"), ("x", "<f8", (3,))])
    lay = Layout()
    add_record_ring(lay, "r", 4, dt)
    seg = Segment(lay)
    try:
        blank = np.zeros((), dt)
        blank["x"] = np.nan
        ring = RecordRing(seg.v, "r", blank[()])
        for i in range(6):
            s = ring.slot()
            if s is not None:
                s["cycle"] = i
                ring.commit()
        assert int(ring.dropped[0]) == 2
        got: list[int] = []
        assert ring.drain(lambda r: got.append(int(r["cycle"]))) == 4
        assert got == [0, 1, 2, 3]
        s = ring.slot()
        assert s is not None and np.isnan(s["x"]).all()  # reset to the blank record
    finally:
        seg.close()
