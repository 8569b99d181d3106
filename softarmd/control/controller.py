"""The compiled control step and its explicit adaptive state.

`Controller` owns one compiled library holding every law (AC in task and curvature space, ID,
the static-inverse + PID baseline),
preallocated input/output buffers, and the adaptive state (a_hat, b_hat) as plain arrays that
can be snapshotted and restored (`state()` / `restore()`), with the baseline's integral and IK
posture. A control cycle is `step()`: the measurement in (configuration estimate and the
measured tip; read in place from arrays bound with `bind_inputs`, else copied), one compiled
call (law, allocation, adaptation) that commits the new state only when the step is valid.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from softarmd.control.gain_bounds import AC_BOUNDS, ID_BOUNDS, PID_BOUNDS, check_gains
from softarmd.control.laws import COORDS, GAIN_FIELDS, LAWS, TIP_SIZE, build_law, state_size
from softarmd.model.codegen import CompiledLibrary
from softarmd.model.dynamics import ArmExpressions
from softarmd.model.native import InPlaceCall
from softarmd.model.params import PRESSURE_LIMIT_BAR, ArmParams, CoefficientLayout

TIP_SOURCES = ("measured", "model")
# Reference payload used to scale the payload columns' adaptation gains and bounds [kg].
PAYLOAD_REFERENCE_KG = 0.05
PAYLOAD_MAX_KG = 0.15
# The task-space AC's adapted preview (laws.py): rate [1/s] of h' = rate * lag - leakage (h -
# preview) and its ceiling [s]. At 1/s the horizon follows a new lag (a payload) with a ~1 s time
# constant, well inside the 5 s the issue allows a payload step; 0 keeps h at `preview`.
PREVIEW_RATE = 1.0
PREVIEW_MAX_S = 0.1


@dataclass(frozen=True)
class AdaptiveGains:
    """AC gains. alpha is the paper's; Lambda and K_D deviate (below); the rest the paper
    leaves open. Figures: Table II cases in simulation (docs/control.md), worst mean error
    circle / star."""

    # The paper's 6.3. Offline (sim_loop, 8 ms mocap latency) 10 meets more rod-plant targets,
    # but the daemon and plant as separate processes (netns rig, tens of ms from mocap to CAN)
    # chatter at 1.2 bar with 10 and trip PRESSURE_TRACKING; 6.3 passes (docs/control.md).
    Lambda: float = 6.3
    alpha: float = 0.75
    # K_D [N m s/rad] on s in the (u, v) coordinates the law runs in. The paper's 0.03 works
    # with the plant's exact state (0.07 / 0.10 cm), not with the estimated one: the velocity
    # from 120 Hz mocap (8 ms latency, Kalman filter) lags, and the light bending mode of
    # segment 2 (inertia ~2e-5 kg m^2, own damping kd2 ~0.01) oscillates at ~10 Hz once K_D
    # exceeds ~0.02, valves ideal or not (ideal valves, K_D 0.03: 0.82 / 1.23 cm). 0.015
    # leaves a 1.3x margin (0.021: star 0.81 cm, 28 % saturated; 0.01: 0.15 / 0.16 cm).
    K_D: float = 0.015
    boundary: float = 0.02  # boundary-layer thickness Phi of s [rad/s]; 0.2: about the same
    Psi: float = 0.01  # b_hat adaptation gain (0: 0.15 / 0.16 cm)
    # b_hat sat(s / Phi) acts as a gain b_hat / Phi inside the layer and as a relay of height
    # b_hat outside it (where mocap noise keeps s most of the time); b_max = 0.002 N m keeps
    # that relay at ~0.01 bar of chamber pressure.
    b_max: float = 0.002
    sig_eps: float = 5e-3  # smoothing of sig^alpha near e = 0 [m or rad]; caps its slope
    # Relative adaptation rates, Gamma_i = rate * a_nom_i^2 (payload columns: a at 50 g). With
    # the valve and mocap delays they have a ~3x margin (x2: 0.08 / 0.14 cm, x3: 0.13 / 0.31,
    # x4: 0.7 cm); x0.5 is as accurate on the paths but halves the response to a payload change.
    gamma_inertial: float = 0.5
    gamma_gravity: float = 20.0
    gamma_stiffness: float = 20.0
    gamma_damping: float = 1.0
    gamma_payload: float = 5.0
    # sigma [1/s]: a_hat' gets -sigma (a_hat - a_nominal), see laws.py (beyond the paper).
    leakage: float = 1 / 30
    # [s] the reference is extrapolated this far ahead (AC laws only), feeding the valves' lag
    # forward (beyond the paper; the valves delay a ramp by 40 ms: 10 ms dead time + 30 ms
    # lag). The task-space AC adapts its horizon to the tip's measured lag from here and leaks
    # back to it (Controller preview_rate; docs/control.md, "Adapted preview").
    preview: float = 0.02
    coeff_min: float = 0.2  # projection bounds as multiples of the nominal coefficient
    coeff_max: float = 5.0

    def validate(self) -> None:
        check_gains(self, AC_BOUNDS, "gains")


@dataclass(frozen=True)
class InverseDynamicsGains:
    Kp: float = 12.0  # the paper's benchmark gains
    Kd: float = 4.5

    def validate(self) -> None:
        check_gains(self, ID_BOUNDS, "gains")


@dataclass(frozen=True)
class StaticPidGains:
    """The practitioners' baseline (`static_pid`): statics feedforward at q_d = IK(x_d) plus a
    task-space PID on the measured tip error, acting through J^T. Tuned by the search in
    docs/control.md on the slow circle without payload, then frozen for every cell."""

    # From the search in docs/control.md ("The practitioners' baseline"): Kp one grid step
    # below the best, which is one step from instability (a 1.4x gain margin).
    Kp: float = 14.0  # [N/m]
    Ki: float = 2.0  # [N/(m s)]
    Kd: float = 0.4  # [N s/m]
    i_max: float = 0.05  # [m s] clip of the error integral (anti-windup beside the freeze)
    ik_null: float = 0.02  # null-space step toward least bending per IK iteration

    def validate(self) -> None:
        check_gains(self, PID_BOUNDS, "pid_gains")


@dataclass(frozen=True)
class ControllerState:
    """Adaptive state: an explicit value, logged, snapshotted and restored as a whole. `w` is
    the baseline's state (error integral, IK posture), `preview_s` the task-space AC's adapted
    preview; None keeps the current one."""

    a_hat: np.ndarray
    b_hat: np.ndarray
    w: np.ndarray | None = None
    preview_s: float | None = None


@dataclass
class StepResult:
    """Views into the controller's output buffers, valid until the next step()."""

    p_bar: np.ndarray
    s: np.ndarray
    tau: np.ndarray
    x: np.ndarray  # the tip the law closed its loop on (base frame)
    saturated: bool = False
    finite: bool = True
    error_norm: float = 0.0


class Controller:
    """AC (task or curvature space) and the ID benchmark on one compiled library.

    `coords` is the convention of the q, dq given to `step()` (and of its s, tau): "pcc" =
    (phi_i, theta_i) as `ConfigurationEstimator.estimate_into` gives them, "uv" = bending
    vectors as `estimate_bending_into` gives them. The laws run in (u, v) either way and both
    inputs give the same pressures (Table II means within 0.001 cm). `null_gain` k_N [1/s]
    pulls the redundant posture toward least bending (1: S-shapes at high speed once the
    adaptation is 2x faster, 0.75 cm; 3: a 3x Gamma margin; 10: 0.12 / 0.16 cm instead of
    0.07 / 0.13). `jac_damping` [m] damps the tip-Jacobian inverse (0.03: 3x the error).
    `tip_source` is what the task-space laws close on: "measured" (the mocap tip passed to
    `step()`) or "model" (the PCC tip of the estimate, the former law; docs/control.md).
    `preview_rate` [1/s] adapts the task-space AC's preview horizon to the tip's lag along the
    reference velocity (0: fixed at `gains.preview`), within [0, `preview_max_s`].
    """

    def __init__(self, nominal: ArmParams, *, mass_at: str = "centroid",
                 payload_columns: bool = False, dt: float = 1 / 500,
                 p_max_bar: float = PRESSURE_LIMIT_BAR,
                 gains: AdaptiveGains | None = None,
                 id_gains: InverseDynamicsGains | None = None,
                 jac_damping: float = 0.01, act_damping: float = 0.005,
                 p_offset_bar: float = 0.0, null_gain: float = 3.0,
                 coords: str = "pcc", tip_source: str = "measured",
                 pid_gains: StaticPidGains | None = None, preview_rate: float = PREVIEW_RATE,
                 preview_max_s: float = PREVIEW_MAX_S) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        if coords not in COORDS:
            raise ValueError(f"coords: must be one of {COORDS}, got {coords!r}")
        if tip_source not in TIP_SOURCES:
            raise ValueError(f"tip_source: must be one of {TIP_SOURCES}, got {tip_source!r}")
        for name, v in (("preview_rate", preview_rate), ("preview_max_s", preview_max_s)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        self.nominal = nominal
        self.layout = CoefficientLayout.build(nominal.n, payload_columns)
        self.n, self.nq, self.r = nominal.n, 2 * nominal.n, self.layout.size
        self.n_chambers = nominal.n_chambers
        # The laws depend on the nominal kinematics and actuator gains only (a_hat carries the
        # rest), but the nominal parameters are cheap to include in the key.
        self.coords = coords
        desc = f"laws|{nominal.key()}|{mass_at}|{payload_columns}|{coords}"
        self.library = CompiledLibrary(f"laws{self.n}{mass_at[0]}{coords}", desc,
                                       lambda: self._build(mass_at))
        nq, r = self.nq, self.r
        self.q, self.dq = np.zeros(nq), np.zeros(nq)
        self.ref_task, self.ref_q = np.zeros(9), np.zeros(3 * nq)
        self.tip = np.zeros(TIP_SIZE)
        self.a_hat, self.b_hat = np.zeros(r), np.zeros(nq)
        self.w, self._w_next = np.zeros(state_size(self.n)), np.zeros(state_size(self.n))
        self.h, self._h_next = np.zeros(1), np.zeros(1)  # the task-space AC's preview [s]
        self._gains = {law: np.zeros(len(GAIN_FIELDS)) for law in LAWS}
        self.adapt = np.zeros(4 * r)
        self.p_bar = np.zeros(self.n_chambers)
        self._a_next, self._b_next = np.zeros(r), np.zeros(nq)
        self.s, self.tau, self.x, self.aux = np.zeros(nq), np.zeros(nq), np.zeros(3), np.zeros(3)
        self._calls = {}
        for law in LAWS:
            ref = self.ref_q if law == "ac_curvature" else self.ref_task
            # Each law changes only its own state: a_hat, b_hat and h, or the baseline's w. A
            # non-finite step (aux[2] = 0, or any pressure not finite) must not poison it.
            commit = [(self._w_next, self.w)] if law == "static_pid" else \
                [(self._a_next, self.a_hat), (self._b_next, self.b_hat), (self._h_next, self.h)]
            self._calls[law] = InPlaceCall(
                self.library, law,
                [self.q, self.dq, ref, self.tip, self.a_hat, self.b_hat, self.w,
                 self._gains[law], self.adapt, self.h],
                [self.p_bar, self._a_next, self._b_next, self._w_next, self.s, self.tau, self.x,
                 self.aux, self._h_next],
                commit=commit, valid=(self.aux, 2), finite=self.p_bar)
        self._inputs = (self.q, self.dq, self.ref_task, self.tip)
        self.law = "ac_task"
        self.dt = dt
        self.p_max_bar = min(p_max_bar, PRESSURE_LIMIT_BAR)
        self._fixed = {"dt": dt, "p_max": self.p_max_bar, "jac_damping": jac_damping,
                       "act_damping": act_damping, "p_offset": p_offset_bar,
                       "null_gain": null_gain,
                       "tip_measured": 1.0 if tip_source == "measured" else 0.0,
                       "preview_rate": preview_rate, "preview_max": preview_max_s}
        self.tip_source = tip_source
        self.a_nominal = self.layout.values(nominal)
        self.set_gains(gains or AdaptiveGains(), id_gains or InverseDynamicsGains(),
                       pid_gains or StaticPidGains())
        self.reset_adaptation()
        self.result = StepResult(self.p_bar, self.s, self.tau, self.x)

    def _build(self, mass_at: str) -> list:
        ex = ArmExpressions.build(self.nominal, "uv", mass_at)
        return [build_law(law, ex, self.layout, self.coords) for law in LAWS]

    # -- configuration (not real-time) ---------------------------------------------------------
    def set_gains(self, gains: AdaptiveGains | None = None,
                  id_gains: InverseDynamicsGains | None = None,
                  pid_gains: StaticPidGains | None = None) -> None:
        if gains is not None:
            gains.validate()
            if getattr(self, "gains", None) is None or gains.preview != self.gains.preview:
                self.h[0] = min(gains.preview, self._fixed["preview_max"])
            self.gains = gains
        if id_gains is not None:
            id_gains.validate()
            self.id_gains = id_gains
        if pid_gains is not None:
            pid_gains.validate()
            self.pid_gains = pid_gains
        pid = {f"pid_{k}" if k != "ik_null" else k: v for k, v in asdict(self.pid_gains).items()}
        values = {**asdict(self.gains), **asdict(self.id_gains), **pid, **self._fixed,
                  "adapt_on": 1.0}
        for law, vec in self._gains.items():
            for i, name in enumerate(GAIN_FIELDS):
                vec[i] = values[name]
            if law in ("id_task", "static_pid"):  # benchmarks: no adaptation, no preview
                vec[GAIN_FIELDS.index("adapt_on")] = 0.0
                vec[GAIN_FIELDS.index("preview")] = 0.0
        self._set_adaptation_bounds()

    def _set_adaptation_bounds(self) -> None:
        g, r, lay = self.gains, self.r, self.layout
        a_ref = self.a_nominal.copy()
        ref_payload = self.layout.values(self.nominal.with_payload(PAYLOAD_REFERENCE_KG))
        max_payload = self.layout.values(self.nominal.with_payload(PAYLOAD_MAX_KG))
        gamma, lo, hi = np.zeros(r), np.zeros(r), np.zeros(r)
        n = self.n
        for i, name in enumerate(lay.names):
            if name.startswith("mp"):
                a_ref[i] = ref_payload[i]
                gamma[i], lo[i], hi[i] = g.gamma_payload, 0.0, max_payload[i]
                continue
            if name.startswith("ks"):
                rate = g.gamma_stiffness
            elif name.startswith("kd"):
                rate = g.gamma_damping
            elif name.count("L") == 2 or "^2" in name:
                rate = g.gamma_inertial
            else:
                rate = g.gamma_gravity
            gamma[i], lo[i], hi[i] = rate, g.coeff_min * a_ref[i], g.coeff_max * a_ref[i]
        del n
        self.adapt[:r] = gamma * a_ref**2
        self.adapt[r:2 * r] = lo
        self.adapt[2 * r:3 * r] = hi
        self.adapt[3 * r:] = self.a_nominal

    @property
    def law_calls(self) -> dict[str, InPlaceCall]:
        """Each law's compiled step by name (all write `p_bar`): what `step` calls, for a
        caller that makes the call itself (the loop's cycle step)."""
        return self._calls

    def select(self, law: str) -> None:
        if law not in LAWS:
            raise ValueError(f"law: must be one of {LAWS}, got {law!r}")
        self.law = law

    def bind_inputs(self, q: np.ndarray, dq: np.ndarray, ref: np.ndarray,
                    tip: np.ndarray) -> None:
        """`step()` reads q, dq, the task-space reference (x_d, x_d', x_d'') and the tip from
        these arrays in place from now on (the real-time loop's own buffers): a call with
        them copies nothing. Other arrays given to `step()` are copied into them. The
        curvature-space law keeps its own reference buffer (its reference has 3 nq rows)."""
        for law, call in self._calls.items():
            call.bind_input(0, q)
            call.bind_input(1, dq)
            if law != "ac_curvature":
                call.bind_input(2, ref)
            call.bind_input(3, tip)
        self._inputs = (q, dq, ref, tip)

    def reset_adaptation(self) -> None:
        """a_hat back to the nominal coefficients (payload columns to 0), b_hat to 0; the
        baseline's integral to 0 and its IK posture to the straight pose; the preview to the
        `preview` gain."""
        self.a_hat[:] = self.a_nominal
        self.b_hat[:] = 0.0
        self.w[:] = 0.0
        self.h[0] = min(self.gains.preview, self._fixed["preview_max"])

    def state(self) -> ControllerState:
        return ControllerState(self.a_hat.copy(), self.b_hat.copy(), self.w.copy(),
                               float(self.h[0]))

    def restore(self, state: ControllerState) -> None:
        a, b = np.asarray(state.a_hat, float), np.asarray(state.b_hat, float)
        if a.shape != self.a_hat.shape or b.shape != self.b_hat.shape:
            raise ValueError(f"state: expected a_hat {self.a_hat.shape}, b_hat {self.b_hat.shape}")
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            raise ValueError("state: a_hat and b_hat must be finite")
        w = None if state.w is None else np.asarray(state.w, float)
        if w is not None and (w.shape != self.w.shape or not np.isfinite(w).all()):
            raise ValueError(f"state: w must be {self.w.shape} and finite")
        h_max = self._fixed["preview_max"]
        h = None if state.preview_s is None else float(state.preview_s)
        if h is not None and not (math.isfinite(h) and 0 <= h <= h_max):
            raise ValueError(f"state: preview_s must be in [0, {h_max}], got {h!r}")
        # all checked: the state changes as a whole or not at all
        if w is not None:
            self.w[:] = w
        if h is not None:
            self.h[0] = h
        self.a_hat[:] = a
        self.b_hat[:] = b

    # -- the real-time path ----------------------------------------------------------------------
    def step(self, q: np.ndarray, dq: np.ndarray, ref: np.ndarray, tip: np.ndarray
             ) -> StepResult:
        """One control cycle. `ref` is (x_d, x_d', x_d'') [base frame] for the task-space laws,
        (q_d, q_d', q_d'') for curvature space; `tip` is the measured tip (x, x') [base frame,
        m, m/s] at the control instant (read by the task-space laws with tip_source
        "measured"). Returns views valid until the next call."""
        bq, bdq, bref, btip = self._inputs
        if q is not bq:
            np.copyto(bq, q)
        if dq is not bdq:
            np.copyto(bdq, dq)
        if tip is not btip:
            np.copyto(btip, tip)
        if self.law == "ac_curvature":
            np.copyto(self.ref_q, ref)
        elif ref is not bref:
            np.copyto(bref, ref)
        # The compiled law clips p to [0, p_max] with NaN -> 0 and flags non-finite outputs;
        # the state is committed only for a valid step (InPlaceCall).
        res = self.result
        res.finite = self._calls[self.law]() == 1
        aux = self.aux
        res.saturated = aux[0] > 0.5
        res.error_norm = aux[1]
        return res
