"""Mocap poses -> the controller's (phi_i, theta_i) and rates, and the measured tip, at the
control instant.

The tip body's position (world) goes to the arm's base frame with the configured base pose
(`set_base_pose`) and through its own constant-velocity Kalman filter, predicted to the control
instant like the configuration (which compensates the mocap latency). The task-space laws close
their loop on it (docs/control.md: on an arm that is not constant curvature the PCC tip of the
configuration estimate is off by about a centimetre).

Pose conversion, both filters' update and prediction and the (u, v) -> (phi, theta) map are one
compiled CasADi function (generated C, cached like the model's): the loop pays one call per cycle
on preallocated buffers. A sample is fused at the next evaluation; a second sample before that
fuses the first one on its own.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from softarmd.estimate.configuration import bending, pcc
from softarmd.estimate.filter import FUSE, KEEP, MAX_GAP_S, RESTART, STATE_ROWS, cv_predict, cv_step
from softarmd.model.codegen import CompiledLibrary
from softarmd.model.native import InPlaceCall

# Tip filter: meas_std is the mocap's marker-cluster noise (0.2 mm); accel_std 3 m/s^2 gives the
# filter the same bandwidth as the configuration's (30 rad/s^2 over 2 mrad).
TIP_MEAS_STD_M = 2e-4
TIP_ACCEL_STD = 3.0
# ctl input: what each filter does with the pending sample, and the time steps.
C_MODE_UV, C_DT_UV, C_MODE_TIP, C_DT_TIP, C_PRED_UV, C_PRED_TIP, C_HOLD = range(7)
FUNCTION = "estimate"


def _sizes(n: int) -> tuple[int, int, int]:
    """(uv filter state, tip filter state, whole state) lengths."""
    uv, tip = STATE_ROWS * 2 * n, STATE_ROWS * 3
    return uv, tip, uv + tip + n


def build(n: int) -> ca.Function:
    """estimate(quat, tip_w, base, ctl, state, prm) -> (state', q, dq, tip, uv, duv)."""
    nb = n + 1
    quat, tip_w = ca.SX.sym("quat", 4 * nb), ca.SX.sym("tip_w", 3)
    base, ctl = ca.SX.sym("base", 12), ca.SX.sym("ctl", 7)
    n_uv, n_tip, n_state = _sizes(n)
    state, prm = ca.SX.sym("state", n_state), ca.SX.sym("prm", 4)
    s_uv, s_tip, hold = state[:n_uv], state[n_uv:n_uv + n_tip], state[n_uv + n_tip:]
    # configuration: measured bending vectors, fused, predicted, mapped to (phi, theta)
    z = ca.vertcat(*[ca.vertcat(*bending(quat[4 * i:4 * i + 4], quat[4 * i + 4:4 * i + 8]))
                     for i in range(n)])
    s_uv = cv_step(s_uv, z, ctl[C_DT_UV], ctl[C_MODE_UV], prm[0], prm[1])
    uv, duv = cv_predict(s_uv, ctl[C_PRED_UV])
    q, dq, hold_next = [], [], []
    for i in range(n):
        phi, theta, dphi, dtheta = pcc(uv[2 * i], uv[2 * i + 1], duv[2 * i], duv[2 * i + 1],
                                       hold[i])
        q += [phi, theta]
        dq += [dphi, dtheta]
        hold_next.append(ca.if_else(ctl[C_HOLD] > 0.5, phi, hold[i]))
    # tip: base frame x_b = R_wb^T (x_w - p_wb), fused, predicted
    R_wb = ca.reshape(base[:9], 3, 3).T  # row-major in the buffer
    tip_b = R_wb.T @ (tip_w - base[9:12])
    s_tip = cv_step(s_tip, tip_b, ctl[C_DT_TIP], ctl[C_MODE_TIP], prm[2], prm[3])
    x, xd = cv_predict(s_tip, ctl[C_PRED_TIP])
    return ca.Function(FUNCTION, [quat, tip_w, base, ctl, state, prm],
                       [ca.vertcat(s_uv, s_tip, *hold_next), ca.vertcat(*q), ca.vertcat(*dq),
                        ca.vertcat(x, xd), uv, duv],
                       ["quat", "tip_w", "base", "ctl", "state", "prm"],
                       ["state_next", "q", "dq", "tip", "uv", "duv"])


def _mode(t_ns: int, last_ns: int | None) -> tuple[float, float]:
    """What the filter does with a sample at t_ns after the one fused at last_ns, and dt."""
    if last_ns is None:
        return RESTART, 0.0
    dt = (t_ns - last_ns) * 1e-9
    if dt <= 0:  # older than what is fused: ignored
        return KEEP, 0.0
    if dt > MAX_GAP_S:
        return RESTART, 0.0
    return FUSE, dt


class ConfigurationEstimator:
    """Filtered bending vectors (u_i, v_i) of every segment, converted to (phi_i, theta_i),
    and the filtered tip in the base frame."""

    def __init__(self, n_segments: int, *, meas_std: float = 2e-3, accel_std: float = 30.0,
                 tip_meas_std: float = TIP_MEAS_STD_M, tip_accel_std: float = TIP_ACCEL_STD
                 ) -> None:
        self.n = n = n_segments
        self.library = CompiledLibrary(f"estimator{n}", f"estimator|{n}", lambda: [build(n)])
        self._quat, self._tip_w = np.zeros(4 * (n + 1)), np.zeros(3)
        self._base, self._ctl = np.zeros(12), np.zeros(7)
        self._state, self._state_next = np.zeros(_sizes(n)[2]), np.zeros(_sizes(n)[2])
        self._prm = np.array([meas_std**2, accel_std**2, tip_meas_std**2, tip_accel_std**2])
        self._q, self._dq, self._tip = np.zeros(2 * n), np.zeros(2 * n), np.zeros(6)
        self._uv, self._duv = np.zeros(2 * n), np.zeros(2 * n)
        self._bound: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._call = self._make_call(())
        self._quat_rows = self._quat.reshape(n + 1, 4)
        self.set_base_pose(np.eye(3), np.zeros(3))
        self._t_uv: int | None = None  # source time of the last sample each filter fused
        self._t_tip: int | None = None
        self._pending = False
        self._at: int | None = None  # the instant the outputs were predicted to
        self._held = False  # whether that evaluation moved the held phi (estimate_into's)
        self.tip_samples = 0
        self.samples = 0
        self.last_source_ns: int | None = None

    def _make_call(self, outputs: tuple) -> InPlaceCall:
        """The one compiled call; it commits the filters' new state, and copies q, dq and the
        tip to `outputs` (q, dq, tip) too when bound."""
        commit = [(self._state_next, self._state)]
        commit += list(zip((self._q, self._dq, self._tip), outputs, strict=False))
        return InPlaceCall(self.library, FUNCTION,
                           [self._quat, self._tip_w, self._base, self._ctl, self._state,
                            self._prm],
                           [self._state_next, self._q, self._dq, self._tip, self._uv,
                            self._duv], commit=commit)

    def bind_outputs(self, q_out: np.ndarray, dq_out: np.ndarray, tip_out: np.ndarray) -> None:
        """Every evaluation writes q, dq and the tip into these arrays too (the real-time
        loop's buffers), so `estimate_into` / `tip_into` with them copy nothing. They hold the
        last evaluation's values: give `add_sample` positions with every frame, or the tip is
        the tip filter's untouched state."""
        self._call = self._make_call((q_out, dq_out, tip_out))
        self._bound = (q_out, dq_out, tip_out)

    def set_base_pose(self, R_wb: np.ndarray, p_wb: np.ndarray) -> None:
        """The arm's base in the mocap (world) frame: x_w = R_wb x_b + p_wb."""
        self._base[:9] = np.asarray(R_wb, float).ravel()
        self._base[9:] = p_wb
        self._at = None

    def add_sample(self, quats_wxyz: np.ndarray, t_source_ns: int,
                   positions: np.ndarray | None = None) -> None:
        """A complete mocap frame: (n+1, 4) orientations of base and segment tips, and their
        (n+1, 3) world positions (the last body is the tip the task-space laws close on)."""
        if self._pending:
            self._evaluate(t_source_ns, hold=False)
        ctl = self._ctl
        ctl[C_MODE_UV], ctl[C_DT_UV] = _mode(t_source_ns, self._t_uv)
        if ctl[C_MODE_UV] != KEEP:
            np.copyto(self._quat_rows, quats_wxyz)
            self._t_uv = t_source_ns
        self.samples += 1
        self.last_source_ns = t_source_ns
        if positions is not None:
            ctl[C_MODE_TIP], ctl[C_DT_TIP] = _mode(t_source_ns, self._t_tip)
            if ctl[C_MODE_TIP] != KEEP:
                np.copyto(self._tip_w, positions[-1])
                self._t_tip = t_source_ns
            self.tip_samples += 1
        else:
            ctl[C_MODE_TIP] = KEEP
        self._pending = True

    def reset(self) -> None:
        self._t_uv = self._t_tip = None
        self._ctl[C_MODE_UV] = self._ctl[C_MODE_TIP] = KEEP
        self._pending = False
        self._at = None
        self.samples = 0
        self.tip_samples = 0
        self.last_source_ns = None

    @property
    def call(self) -> InPlaceCall:
        """The one compiled call (replaced by `bind_outputs`): what `prepare` prepares."""
        return self._call

    @property
    def control_inputs(self) -> np.ndarray:
        """The compiled call's control inputs, which `prepare` sets (C code sets them too:
        softarmd/daemon/fast_cycle.c)."""
        return self._ctl

    def sample_state(self) -> tuple[int, int, int | None, int | None, int | None, int | None,
                                    bool, bool]:
        """(samples, tip samples, the source time each filter last fused, the last sample's,
        the last evaluation's instant, whether a sample waits, whether that evaluation held
        phi): what `add_sample` and `prepare` keep between calls, for C code that does what
        they do (softarmd/daemon/fast_cycle.c) and gives it back (`set_sample_state`)."""
        return (self.samples, self.tip_samples, self._t_uv, self._t_tip, self.last_source_ns,
                self._at, self._pending, self._held)

    def set_sample_state(self, samples: int, tip_samples: int, t_uv: int | None,
                         t_tip: int | None, last_source_ns: int | None, at: int | None,
                         pending: bool, held: bool) -> None:
        (self.samples, self.tip_samples, self._t_uv, self._t_tip, self.last_source_ns,
         self._at, self._pending, self._held) = (samples, tip_samples, t_uv, t_tip,
                                                 last_source_ns, at, pending, held)

    @property
    def sample_inputs(self) -> tuple[np.ndarray, np.ndarray]:
        """The compiled call's orientation and tip inputs, which `add_sample` fills."""
        return self._quat, self._tip_w

    def prepare(self, t_ns: int) -> bool:
        """Set up the evaluation that `estimate_into(t_ns, ...)` would make, and say whether
        one is due (False before a first sample, or when the outputs are already those of
        t_ns). With True the caller makes the evaluation: `call()` (the loop's cycle step
        does, with the control law, in one foreign call)."""
        if self.samples == 0 or not self._due(t_ns, hold=True):
            return False
        self._setup(t_ns, hold=True)
        return True

    def _due(self, t_ns: int, hold: bool) -> bool:
        """Whether the outputs are not yet those of an evaluation at t_ns (with `hold`)."""
        return self._pending or t_ns != self._at or (hold and not self._held)

    def _setup(self, t_ns: int, hold: bool) -> None:
        """The compiled call's control inputs for an evaluation at t_ns, and the bookkeeping
        of having made it. The held phi follows the estimates `estimate_into` reports, no
        other evaluation."""
        ctl = self._ctl
        if not self._pending:  # nothing new since the last evaluation: both filters keep
            ctl[C_MODE_UV] = ctl[C_MODE_TIP] = KEEP
        ctl[C_HOLD] = 1.0 if hold else 0.0
        ctl[C_PRED_UV] = 0.0 if self._t_uv is None else max(0.0, (t_ns - self._t_uv) * 1e-9)
        ctl[C_PRED_TIP] = 0.0 if self._t_tip is None else max(0.0, (t_ns - self._t_tip) * 1e-9)
        self._pending = False
        self._at = t_ns
        self._held = hold

    def _evaluate(self, t_ns: int, hold: bool) -> None:
        """Fuse the pending sample and predict everything to t_ns: the one compiled call."""
        self._setup(t_ns, hold)
        self._call()  # commits the state

    def _ready(self, t_ns: int, hold: bool = False) -> None:
        if self._due(t_ns, hold):
            self._evaluate(t_ns, hold)

    def tip_into(self, t_ns: int, tip_out: np.ndarray) -> bool:
        """Measured tip (x, x') in the base frame predicted to t_ns into tip_out (6); False
        until a frame with positions arrived."""
        if self.tip_samples == 0:
            return False
        self._ready(t_ns)
        if self._bound is None or tip_out is not self._bound[2]:
            np.copyto(tip_out, self._tip)
        return True

    def estimate_bending_into(self, t_ns: int, uv_out: np.ndarray, duv_out: np.ndarray) -> bool:
        """Bending vectors (u_i, v_i) and their rates predicted to t_ns; False until a sample.

        The filter's own coordinates: exact and smooth through the straight pose (no phi to
        hold, no rate regularization). This is what `Controller(coords="uv")` takes.
        """
        if self.samples == 0:
            return False
        self._ready(t_ns)
        np.copyto(uv_out, self._uv)
        np.copyto(duv_out, self._duv)
        return True

    def estimate_into(self, t_ns: int, q_out: np.ndarray, dq_out: np.ndarray) -> bool:
        """(phi, theta, ...) and rates predicted to t_ns; False until a sample arrived."""
        if self.samples == 0:
            return False
        self._ready(t_ns, hold=True)
        bound = self._bound
        if bound is None or q_out is not bound[0] or dq_out is not bound[1]:
            np.copyto(q_out, self._q)
            np.copyto(dq_out, self._dq)
        return True
