"""Motion capture as the plant sees it: sampled rigid-body poses with noise, latency, dropouts."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from softarmd.estimate.rotations import (
    positive_w,
    quat_from_rotvec,
    quat_multiply,
    quat_tuple_from_matrix,
)


@dataclass(frozen=True)
class MocapConfig:
    rate_hz: float = 120.0
    latency_s: float = 0.008  # capture -> delivery
    position_noise_m: float = 2e-4
    rotation_noise_rad: float = 1.5e-3
    dropout_prob: float = 0.005  # per frame
    seed: int = 1


@dataclass
class MocapFrame:
    t_capture_ns: int
    t_deliver_ns: int
    positions: np.ndarray  # (bodies, 3) world [m]
    quats_wxyz: np.ndarray  # (bodies, 4)


class MocapModel:
    """Captures the true body frames at `rate_hz`, delivers them `latency_s` later."""

    def __init__(self, cfg: MocapConfig, base_rotation: np.ndarray, base_position: np.ndarray
                 ) -> None:
        self.cfg = cfg
        self.period_ns = round(1e9 / cfg.rate_hz)
        self.R_wb = np.asarray(base_rotation, float)
        self.p_wb = np.asarray(base_position, float)
        self.rng = np.random.default_rng(cfg.seed)
        self.next_capture_ns = 0
        self._pending: deque[MocapFrame] = deque()
        self.frozen: MocapFrame | None = None  # fault injection: repeat one frame forever
        self.dropout_prob = cfg.dropout_prob
        self.silent = False

    def due(self, t_ns: int) -> bool:
        return t_ns >= self.next_capture_ns

    def capture(self, t_ns: int, frames_base: np.ndarray) -> None:
        """frames_base: (bodies, 4, 4) true transforms in the arm's base frame."""
        self.next_capture_ns += self.period_ns
        if self.next_capture_ns <= t_ns:  # never fall behind by more than a period
            self.next_capture_ns = t_ns + self.period_ns
        if self.silent or self.rng.random() < self.dropout_prob:
            return
        c = self.cfg
        # One draw for every body, per body its rotation noise then its position noise: the
        # same stream as one draw of each per body. The noise rotation is applied as a
        # quaternion (fewer small-array operations than composing matrices).
        z = self.rng.standard_normal((frames_base.shape[0], 6))
        pos = frames_base[:, :3, 3] @ self.R_wb.T + self.p_wb + c.position_noise_m * z[:, 3:]
        quat = np.array([positive_w(quat_multiply(quat_from_rotvec(r), quat_tuple_from_matrix(R)))
                         for r, R in zip((c.rotation_noise_rad * z[:, :3]).tolist(),
                                         self.R_wb @ frames_base[:, :3, :3], strict=True)])
        frame = MocapFrame(t_ns, t_ns + int(c.latency_s * 1e9), pos, quat)
        if self.frozen is not None:
            frame = MocapFrame(t_ns, frame.t_deliver_ns, self.frozen.positions,
                               self.frozen.quats_wxyz)
        self._pending.append(frame)

    def freeze(self, on: bool) -> None:
        self.frozen = (self._pending[-1] if self._pending else None) if on else None

    def deliver(self, t_ns: int) -> list[MocapFrame]:
        out = []
        while self._pending and self._pending[0].t_deliver_ns <= t_ns:
            out.append(self._pending.popleft())
        return out
