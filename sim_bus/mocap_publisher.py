"""MocapPublisher: puts pose samples on ``{prefix}/mocap/{body}`` like a mocap bridge would,
or (``frames=True``) each capture as one sample on ``{prefix}/mocap/frame``.

It publishes exactly what it is given (noise, latency and dropout are modelled by the caller),
giving each body its own sequence number, increasing by one per published sample. A frame
sample holds the same pose objects, one per body it carries: the daemon then decodes one
sample and writes the frame for its real-time core once, instead of once per body.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import zenoh

from softarmd.wire.codec import MIME, SCHEMA_POSE, SCHEMA_POSE_FRAME, encode_pose, encode_pose_frame
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import undeclare_all


class MocapPublisher:
    def __init__(
        self, session: zenoh.Session, keys: WireKeys, bodies: Sequence[str] | None = None,
        *, frames: bool = False,
    ) -> None:
        self.bodies = tuple(keys.bodies if bodies is None else bodies)
        for b in self.bodies:
            keys.body_index(b)  # raises ValueError naming an unknown body
        self.frames = frames
        # A late pose is worthless: top priority, dropped rather than queued under congestion.
        # Not express: the real-time queue holds one batch, so express puts of one frame's
        # bodies in a row can drop each other; batched, a frame's bodies share a batch.
        def declare(key: str, schema: str) -> zenoh.Publisher:
            return session.declare_publisher(
                key, encoding=zenoh.Encoding(MIME).with_schema(schema),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME)

        self._pubs = [declare(keys.mocap_frame, SCHEMA_POSE_FRAME)] if frames else [
            declare(keys.mocap(b), SCHEMA_POSE) for b in self.bodies]
        self._seq = [0] * len(self.bodies)

    @property
    def next_seq(self) -> tuple[int, ...]:
        """Sequence number each body's next sample will carry."""
        return tuple(self._seq)

    def publish(
        self,
        positions: np.ndarray,
        quats: np.ndarray,
        t_source_ns: int,
        mask: np.ndarray | None = None,
    ) -> None:
        """Publish one frame: positions (nb, 3) m, quats (nb, 4) w, x, y, z, source time
        CLOCK_REALTIME ns. ``mask`` (nb,) bool publishes only the selected bodies (dropout).

        Raises ValueError on wrong shapes or non-finite values (strict JSON has no NaN).
        """
        nb = len(self.bodies)
        p = np.asarray(positions, dtype=float)
        q = np.asarray(quats, dtype=float)
        if p.shape != (nb, 3) or q.shape != (nb, 4):
            raise ValueError(
                f"positions must be ({nb}, 3) and quats ({nb}, 4), got {p.shape} and {q.shape}"
            )
        if mask is not None and np.shape(mask) != (nb,):
            raise ValueError(f"mask must be ({nb},), got {np.shape(mask)}")
        send = np.ones(nb, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        bad = send & ~(np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1))
        if bad.any():  # check the whole frame first: never publish half of it
            names = [b for b, x in zip(self.bodies, bad, strict=True) if x]
            raise ValueError(f"non-finite pose for bodies {names}")
        t = int(t_source_ns)
        p_rows, q_rows = p.tolist(), q.tolist()
        if self.frames:
            poses = [(body, self._seq[i], t, p_rows[i], q_rows[i])
                     for i, body in enumerate(self.bodies) if send[i]]
            if poses:
                self._pubs[0].put(encode_pose_frame(poses))
            for i in range(nb):
                self._seq[i] += bool(send[i])
            return
        for i, body in enumerate(self.bodies):
            if send[i]:
                self._pubs[i].put(encode_pose(body, self._seq[i], t, p_rows[i], q_rows[i]))
                self._seq[i] += 1

    def close(self) -> None:
        undeclare_all(self._pubs)
        self._pubs = []

    def __enter__(self) -> MocapPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
