"""Complete mocap frames from the per-body Zenoh samples, with staleness and freeze detection.

Bodies arrive as separate samples; a frame is complete when every body carries the same source
timestamp, newer than the last frame fused. Partial frames (a dropped body sample) are skipped:
mixing bodies from two instants would corrupt the relative rotations the estimator needs.
A frame whose poses are bit-identical to the previous one counts toward "frozen": real mocap
data always carries sensor noise, a frozen tracker republishes the same numbers.
"""

from __future__ import annotations

import numpy as np

from drivers.interfaces import MocapSource

FROZEN_FRAMES = 6  # identical consecutive frames before the feed counts as frozen (~50 ms)


class MocapInput:
    def __init__(self, source: MocapSource, n_bodies: int) -> None:
        self.source = source
        nb = n_bodies
        self.pos = np.zeros((nb, 3))
        self.quat = np.zeros((nb, 4))
        self.t_ns = np.zeros(nb, dtype=np.int64)
        self.seq = np.zeros(nb, dtype=np.int64)
        self.rx_mono = np.zeros(nb, dtype=np.int64)
        self._prev_pose = b""  # the last frame's pose bytes (pos, then quat)
        self.last_frame_t_ns = 0  # source (wall) time of the last complete frame
        self.last_frame_rx_mono_ns = 0  # when its last body arrived (monotonic)
        self.frames = 0
        self.partial = 0  # incomplete frames seen (bodies of different captures)
        self.identical = 0

    def read(self) -> bool:
        """Pull the latest samples; True when a new complete frame is in pos/quat."""
        if self.source.read_into(self.pos, self.quat, self.t_ns, self.seq,
                                 out_rx_mono_ns=self.rx_mono) is False:
            return False  # the source says nothing changed: nothing to look at

        # A few scalars per body: Python lists cost less than numpy reductions here.
        stamps = self.t_ns.tolist()
        t = stamps[0]
        if t <= self.last_frame_t_ns or min(self.seq.tolist()) < 0:
            return False
        if min(stamps) != max(stamps):
            if min(stamps) > self.last_frame_t_ns:
                self.partial += 1
            return False
        self.last_frame_t_ns = t
        self.last_frame_rx_mono_ns = max(self.rx_mono.tolist())
        self.frames += 1
        pose = self.pos.tobytes() + self.quat.tobytes()
        self.identical = self.identical + 1 if pose == self._prev_pose else 0
        self._prev_pose = pose
        return True

    def state(self) -> tuple[int, int, int, int, int, bytes]:
        """(last frame's source time, its receipt, frames, partial, identical, its pose bytes):
        what `read` keeps between calls, for C code that reads as it does
        (softarmd/daemon/fast_cycle.c) and gives it back (`set_state`)."""
        return (self.last_frame_t_ns, self.last_frame_rx_mono_ns, self.frames, self.partial,
                self.identical, self._prev_pose)

    def set_state(self, t_ns: int, rx_mono_ns: int, frames: int, partial: int, identical: int,
                  prev_pose: bytes) -> None:
        (self.last_frame_t_ns, self.last_frame_rx_mono_ns, self.frames, self.partial,
         self.identical, self._prev_pose) = t_ns, rx_mono_ns, frames, partial, identical, prev_pose

    def age_s(self, now_mono_ns: int) -> float:
        if self.frames == 0:
            return float("inf")
        return (now_mono_ns - self.last_frame_rx_mono_ns) * 1e-9

    @property
    def frozen(self) -> bool:
        return self.identical >= FROZEN_FRAMES
