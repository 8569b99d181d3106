"""MocapSubscriber: latest valid pose per rigid body, for the 500 Hz control loop.

Samples are decoded and validated in the Zenoh callback thread; the loop copies the latest
accepted pose of every body out of preallocated arrays with :meth:`MocapSubscriber.read_into`,
which allocates nothing and holds a lock only for the few array copies.

Without an ACL any session may put on the mocap keys. Poses that jump faster than
``speed_max_m_s`` are rejected ("jump"), and signs of a second publisher on a key (rejected
jumps, out-of-order sequence numbers, a sequence number that leaps ahead of what the elapsed
time allows) are counted and logged, at most once per LOG_INTERVAL_S, from this callback
thread, never from the loop. Only an ACL (docs/zenoh.md) keeps other publishers out.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable, Sequence

import numpy as np
import zenoh

from drivers.interfaces import copy_pose
from softarmd.wire.codec import PoseDecoder, PoseSample
from softarmd.wire.keys import WireKeys

log = logging.getLogger("softarmd.mocap")
LOG_INTERVAL_S = 5.0
# A genuine source's seq advances by one per sample; more than this many per second of source
# time (plus SEQ_SLACK) means another publisher took the key over with higher numbers.
SEQ_RATE_MAX_HZ = 2000.0
SEQ_SLACK = 10


def _payload(sample: zenoh.Sample) -> bytes:
    try:
        return sample.payload.to_bytes()
    except Exception:
        return b""  # counted as malformed by the decoder


def undeclare_all(entities: Iterable[zenoh.Subscriber | zenoh.Publisher]) -> None:
    """Undeclare each subscriber or publisher (those of a closed session are gone already)."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:
            pass  # session already closed


class MocapSubscriber:
    """Subscribes to ``{prefix}/mocap/{body}`` for each of ``bodies`` (row order = given order)
    and to ``{prefix}/mocap/frame`` (a whole capture in one sample): a
    `drivers.interfaces.MocapSource` over Zenoh.

    Until a body has a valid sample its row reads seq = -1, t_ns = 0, position 0 and the
    identity quaternion. Rejected samples are counted in ``decoder.rejected`` by reason.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: WireKeys,
        bodies: Sequence[str] | None = None,
        stale_s: float = 0.05,
        speed_max_m_s: float | None = None,
    ) -> None:
        bodies = tuple(keys.bodies if bodies is None else bodies)
        for b in bodies:
            keys.body_index(b)  # raises ValueError naming an unknown body
        self.bodies = bodies
        self.keys = [keys.mocap(b) for b in bodies]
        self.frame_key = keys.mocap_frame
        self.decoder = PoseDecoder(bodies, stale_s, speed_max_m_s=speed_max_m_s)
        # Accepted samples whose seq leapt ahead (see SEQ_RATE_MAX_HZ), and every sample that
        # looked like a second source (those, jumps and out-of-order ones).
        self.seq_jumps = 0
        self.suspect_samples = 0
        self._last_log_ns = -(1 << 62)
        self._frame_t_ns = 0  # newest source time seen; its bodies so far in _frame_have
        self._frame_have = 0
        self._all_bodies = (1 << len(bodies)) - 1
        nb = len(bodies)
        self._pos = np.zeros((nb, 3))
        self._quat = np.zeros((nb, 4))
        self._quat[:, 0] = 1.0
        self._t_ns = np.zeros(nb, dtype=np.int64)
        self._seq = np.full(nb, -1, dtype=np.int64)
        self._rx_mono_ns = np.zeros(nb, dtype=np.int64)
        self._latest = (self._pos, self._quat, self._t_ns, self._seq, self._rx_mono_ns)
        self._latency_ns = np.zeros(nb, dtype=np.int64)
        self._received = np.zeros(nb, dtype=np.int64)
        self._lock = threading.Lock()  # guards the arrays: held only for copies
        self._decode_lock = threading.Lock()  # guards decoder state across callback threads
        self._subs = []
        try:
            for i, b in enumerate(bodies):
                self._subs.append(session.declare_subscriber(keys.mocap(b), self._callback(i)))
            self._subs.append(session.declare_subscriber(keys.mocap_frame,
                                                         self._frame_callback()))
        except Exception:
            self.close()
            raise

    def _callback(self, i: int):
        """On a body's key: one pose sample."""
        decode = self.decoder.decode

        def one(payload: bytes, rx_wall_ns: int) -> tuple[PoseSample, ...]:
            s = decode(payload, rx_wall_ns, i)
            return () if s is None else (s,)

        return self._on_samples(one, i)

    def _frame_callback(self):
        """On the frame key: every body's sample of one capture, stored under one lock."""
        return self._on_samples(self.decoder.decode_frame, -1)

    def _on_samples(self, decode, key_index: int):
        """A callback storing what `decode(payload, rx_wall_ns)` accepts from each sample."""
        rejected = self.decoder.rejected

        def on_sample(sample: zenoh.Sample) -> None:
            rx_mono = time.monotonic_ns()
            rx_wall = time.time_ns()
            payload = _payload(sample)
            with self._decode_lock:
                suspect_before = rejected["out_of_order"] + rejected["jump"]
                accepted = decode(payload, rx_wall)
                if rejected["out_of_order"] + rejected["jump"] != suspect_before:
                    self._suspect(key_index, rx_mono, "")
                for s in accepted:
                    self._admit(s, rx_mono)
            if accepted:
                with self._lock:
                    for s in accepted:
                        self._store(s, rx_mono, rx_wall)
                self._stored()

        return on_sample

    def _stored(self) -> None:
        """After a callback stored what it accepted (outside every lock)."""

    def _admit(self, s: PoseSample, rx_mono_ns: int) -> None:
        """An accepted sample's frame bookkeeping and sequence check (decode lock held)."""
        i = s.body_index
        self._track_frame(1 << i, s.t_ns)
        last_seq = int(self._seq[i])
        if last_seq >= 0:
            allowed = (s.t_ns - int(self._t_ns[i])) * SEQ_RATE_MAX_HZ * 1e-9 + SEQ_SLACK
            if s.seq - last_seq > allowed:
                self.seq_jumps += 1
                self._suspect(i, rx_mono_ns, f"seq leapt from {last_seq} to {s.seq}")

    def _store(self, s: PoseSample, rx_mono_ns: int, rx_wall_ns: int) -> None:
        """The latest pose of s's body (lock held)."""
        i = s.body_index
        self._pos[i] = s.p_m
        self._quat[i] = s.q_wxyz
        self._t_ns[i] = s.t_ns
        self._seq[i] = s.seq
        self._rx_mono_ns[i] = rx_mono_ns
        self._latency_ns[i] = rx_wall_ns - s.t_ns
        self._received[i] += 1

    def _track_frame(self, bit: int, t_ns: int) -> None:
        """Count frames whose bodies never all carried the same t_ns (decode lock held)."""
        if t_ns == self._frame_t_ns:
            self._frame_have |= bit
        elif t_ns > self._frame_t_ns:
            if self._frame_t_ns and self._frame_have != self._all_bodies:
                self.decoder.rejected["partial_frame"] += 1
            self._frame_t_ns, self._frame_have = t_ns, bit
        # An older t_ns (a late body of a superseded frame) was counted with that frame.

    def _suspect(self, i: int, rx_mono_ns: int, detail: str) -> None:
        """A sample that looks like a second publisher on key i (-1: the frame key): count it,
        log rate-limited."""
        self.suspect_samples += 1
        if rx_mono_ns - self._last_log_ns < LOG_INTERVAL_S * 1e9:
            return
        self._last_log_ns = rx_mono_ns
        r = self.decoder.rejected
        log.warning("mocap: a second source on %s? %s%d jump, %d out-of-order samples rejected, "
                    "%d sequence leaps so far; only an ACL keeps other publishers off the mocap "
                    "keys (docs/zenoh.md)", self.keys[i] if i >= 0 else self.frame_key,
                    f"{detail}; " if detail else "",
                    r["jump"], r["out_of_order"], self.seq_jumps)

    def read_into(
        self,
        out_pos: np.ndarray,
        out_quat: np.ndarray,
        out_t_ns: np.ndarray,
        out_seq: np.ndarray,
        *,
        out_rx_mono_ns: np.ndarray | None = None,
        out_latency_ns: np.ndarray | None = None,
    ) -> None:
        """Copy the latest valid pose of every body into caller-owned arrays.

        Shapes: (nb, 3) m, (nb, 4) quaternion w, x, y, z, (nb,) source CLOCK_REALTIME ns,
        (nb,) seq (-1 = nothing received yet). Optional: (nb,) CLOCK_MONOTONIC ns at receipt
        (age = monotonic_ns() - rx), and (nb,) receive-minus-source wall-clock latency in ns.
        One consistent snapshot; no allocation.
        """
        with self._lock:
            copy_pose(self._latest, out_pos, out_quat, out_t_ns, out_seq, out_rx_mono_ns)
            if out_latency_ns is not None:
                np.copyto(out_latency_ns, self._latency_ns)

    def received_counts(self) -> np.ndarray:
        """Accepted samples per body since start (a fresh array; not for the control loop)."""
        with self._lock:
            return self._received.copy()

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs = []

    def __enter__(self) -> MocapSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
