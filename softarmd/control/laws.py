"""Control laws as CasADi expressions: adaptive terminal sliding mode (AC), inverse dynamics (ID).

Every law has one signature, so the daemon can swap them without branching:
    (q, dq, ref, tip, a_hat, b_hat, w, gains, adapt, h)
        -> (p, a_next, b_next, w_next, s, tau, x, aux, h_next)
with ref = (x_d, x_d', x_d'') in the base frame for task space, (q_d, q_d', q_d'') for curvature
space; tip = (x, x') the measured tip position and velocity in the base frame (mocap, predicted
to the control instant); gains packed as GAIN_FIELDS; adapt = (Gamma, a_min, a_max, a_0), each
r long; w = the baseline's state (task-space integral of the error, then the inverse-kinematics
posture q_d, 3 + 2n), passed through by the other laws; x = the tip the law closed its loop on;
aux = (saturated, |e|, finite), finite = 1 when every output is finite; h = the task-space AC's
adapted reference preview [s] (1), passed through by the other laws. The adaptation is integrated
inside the law (explicit Euler over dt), so a control cycle is one compiled call. q, dq (and a
curvature-space reference) are in the controller's input coordinates ("pcc": (phi_i, theta_i),
or "uv": bending vectors); s and tau come back in the same coordinates.

Where the paper is silent or singular we decide as follows (figures: docs/control.md, Table II
cases in simulation with realistic valves and mocap):
- Coordinates: every law is computed in the bending vectors (u_i, v_i) = theta_i (cos, sin)
  phi_i, the same Lagrangian and the same coefficient vector a as the paper's (phi, theta) (the
  Slotine-Li argument holds in any coordinates). In (phi, theta) the phi row's physical scale is
  theta^2 (M, D and A all carry it), so a constant K_D, boundary layer and pseudo-inverse act
  1/theta^2 too strongly on phi near the straight pose, where mocap noise in phi' is also
  amplified by 1/theta: the valves chattered at 1.2 bar 58 % of the time on the slow circle.
  In (u, v), A is constant and full rank, M is regular at theta = 0, and nothing wraps.
- The regressor receives q'_r and q''_r as given values (`_regressor_at`). Differentiating the
  expression q'_r(q) inside it (its Coriolis part takes d(V q'_r)/dq . q') added a drag of about
  M Lambda sig'(e) q': a 0.55 cm steady lag with exact parameters and ideal sensing, and the
  adaptation drove kd_hat to its lower bound trying to cancel it.
- sig^alpha(e) = |e|^alpha sign(e) has an unbounded slope at e = 0, and eq. 5/14 need it
  (|e|^(alpha-1)). We use the smooth sig_eps(e) = e (e^2 + eps^2)^((alpha-1)/2), which equals
  sig^alpha for |e| >> eps, and its exact derivative for the q''_r term, so q''_r stays the time
  derivative of q'_r (as the stability argument assumes) and is bounded by eps^(alpha-1).
- The tip Jacobian loses rank at the straight pose (no vertical motion): damped pseudo-inverse.
  The allocation keeps its damped inverse too (irrelevant in (u, v): A_i A_i^T = 1.5 G^2 I).
- sat(s / Phi) replaces sign(s) in the control law, and the boundary layer s_Delta drives both
  adaptation laws (paper, after eq. 10).
- Leakage (beyond the paper, sigma-modification): a_hat' gets -sigma (a_hat - a_0), a_0 the
  nominal coefficients. Mocap noise enters both Y (through q' in the damping and Coriolis
  columns and through q''_r) and s, so E[Y^T s] has a noise-variance bias, and at a fixed pose
  the stiffness and gravity columns are collinear; without leakage a_hat drifts slowly along
  that unexcited direction (200 s static hold: ks1 1.09 -> 0.81 of nominal, kd 0.98 -> 0.75).
  sigma = 1/30 s bounds it (ks1 1.11, kd 0.98) and costs nothing where the path excites them.
- a_hat is projected onto [a_min, a_max] after each step (physically meaningful coefficients),
  b_hat onto [0, b_max].
- Anti-windup: while any chamber saturates, the adaptation is frozen (rates still reported), so
  a_hat cannot grow to explain a torque the valves could not deliver (star with 25 g under a
  0.8 bar ceiling: 0.31 cm with it, 0.70 cm without).
- Redundancy (beyond the paper): 2n curvature coordinates serve a 3D task, so the task-space
  references leave a (2n - 3)-dimensional null space whose posture nothing holds; left alone it
  drifts into S-shapes that cost pressure and saturate the valves. q'_r gets the null-space term
  (I - J^+ J) z, z = -k_N grad H, with H = 1/2 sum theta_i^2 (least bending), and q''_r its
  derivative (I - J^+ J) z' (the slowly varying J' part of the projector is neglected).
- Reference preview (beyond the paper): the AC laws extrapolate (x_d, x_d', x_d'') by `preview`
  seconds (second order), feeding the valves' 40 ms ramp delay forward (circle 0.19 -> 0.07 cm).
- Adapted preview (beyond the paper, task-space AC): the horizon h is adapted to the tip's
  measured lag along the path, h' = preview_rate * lag - leakage (h - preview), with
  lag = (x_d - x) . x_d' / (|x_d'|^2 + v_0^2) [s] against the reference before the preview,
  h in [0, preview_max], frozen while a chamber saturates. The lag it removes is a velocity-
  proportional torque deficit the regressor does not learn: the arm's effective damping in the
  PCC coordinates exceeds the model's (the plant's +20-30 %, and on an arm that is not an arc
  the uneven curvature rate, which a tip payload makes more uneven, dissipates more for the same
  end-tangent rates), while the damping columns see it only through s, whose null-space part
  dominates them. It is feedforward (a reference shift), so it does not stiffen the loop.
- Measured tip (beyond the paper): the task-space error and the tip velocity in AC, ID and the
  baseline are the mocap tip's (`tip_measured` = 1), not the PCC forward kinematics of the
  configuration estimate; the model still supplies M, C, the regressor and J. On an arm that
  is not constant curvature the estimate's PCC tip is off by about a centimetre and a law
  closed on it tracks its belief, not the arm. `tip_measured` = 0 is the former law (equal
  when the plant is PCC and mocap exact).
- ID is the paper's benchmark: task-space PD on the nominal model (tau = Y(q, q', q', q''_cmd)
  a_nom), with the null-space damping term -(I - J^+ J) Kd q' of the authors' implementation.
  Its PD acts through the small inertia (~1e-3 N m per cm of error), so the plant's stiffness
  mismatch sets a ~10 cm error, and the only damped null space lets the posture drift until
  segment 2 saturates (theta_2 ~2.3 rad); with the nominal plant ID reaches 2.1 cm.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from softarmd.control.allocation import allocate, damped_pinv, is_finite
from softarmd.model.dynamics import ArmExpressions
from softarmd.model.params import CoefficientLayout

GAIN_FIELDS = ("Lambda", "alpha", "K_D", "boundary", "Psi", "sig_eps", "dt", "p_max",
               "jac_damping", "act_damping", "p_offset", "b_max", "Kp", "Kd", "adapt_on",
               "null_gain", "leakage", "preview", "tip_measured", "pid_Kp", "pid_Ki",
               "pid_Kd", "pid_i_max", "ik_null", "preview_rate", "preview_max")
LAWS = ("ac_task", "ac_curvature", "id_task", "static_pid")
TIP_SIZE = 6  # measured tip (x, x') in the base frame


def state_size(n: int) -> int:
    """Length of the baseline's state w: task-space error integral (3), IK posture q_d (2n)."""
    return 3 + 2 * n


@dataclass
class LawSymbols:
    q: ca.SX
    dq: ca.SX
    ref: ca.SX
    tip: ca.SX
    a_hat: ca.SX
    b_hat: ca.SX
    w: ca.SX
    gains: ca.SX
    adapt: ca.SX
    h: ca.SX

    def inputs(self) -> list[ca.SX]:
        return [self.q, self.dq, self.ref, self.tip, self.a_hat, self.b_hat, self.w, self.gains,
                self.adapt, self.h]


INPUT_NAMES = ["q", "dq", "ref", "tip", "a_hat", "b_hat", "w", "gains", "adapt", "h"]
OUTPUT_NAMES = ["p", "a_next", "b_next", "w_next", "s", "tau", "x", "aux", "h_next"]
# [m/s] speed floor of the lag estimate: below it the reference barely moves and the lag is
# not observable (the paper's paths run at 2.5-11 cm/s).
LAG_SPEED_FLOOR = 0.01


def _gain(gains: ca.SX, name: str) -> ca.SX:
    return gains[GAIN_FIELDS.index(name)]


def sig(e: ca.SX, alpha: ca.SX, eps: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Smoothed sig^alpha(e) and its derivative, elementwise."""
    r2 = e * e + eps * eps
    val = e * r2 ** ((alpha - 1) / 2)
    slope = r2 ** ((alpha - 3) / 2) * (alpha * e * e + eps * eps)
    return val, slope


def sat(x: ca.SX) -> ca.SX:
    return ca.fmin(ca.fmax(x, -1), 1)


def _symbols(ex: ArmExpressions, nref: int, r: int) -> LawSymbols:
    # q, dq are the model's own symbols: the regressor and kinematics are built on them.
    return LawSymbols(ex.q, ex.dq, ca.SX.sym("ref", nref), ca.SX.sym("tip", TIP_SIZE),
                      ca.SX.sym("a_hat", r), ca.SX.sym("b_hat", 2 * ex.n),
                      ca.SX.sym("w", state_size(ex.n)),
                      ca.SX.sym("gains", len(GAIN_FIELDS)), ca.SX.sym("adapt", 4 * r),
                      ca.SX.sym("h", 1))


def _jdot_times(ex: ArmExpressions, J: ca.SX, vec: ca.SX) -> ca.SX:
    """J'(q, q') vec for a vector `vec` held constant: d(J vec)/dq . q'."""
    c = ca.SX.sym("c", vec.shape[0])
    return ca.substitute(ca.jtimes(J @ c, ex.q, ex.dq), c, vec)


def _regressor_at(ex: ArmExpressions, layout: CoefficientLayout, dq_r: ca.SX,
                  ddq_r: ca.SX) -> ca.SX:
    """Y(q, q', q'_r, q''_r) for reference rates that are expressions of q and q'.

    The regressor's Coriolis part differentiates V(q) q'_r along q'; built on the expressions
    directly, that derivative would also hit q'_r(q) and add V (dq'_r/dq) q', a spurious
    velocity feedback (about M Lambda sig'(e) q', i.e. a drag the adaptation then tries to
    cancel). Free symbols, substituted afterwards, keep Y exactly the paper's eq. 8.
    """
    c1, c2 = ca.SX.sym("dq_r", dq_r.shape[0]), ca.SX.sym("ddq_r", ddq_r.shape[0])
    return ca.substitute(ex.regressor(c1, c2, layout), ca.vertcat(c1, c2),
                         ca.vertcat(dq_r, ddq_r))


def _adaptive_tail(ex: ArmExpressions, sym: LawSymbols, layout: CoefficientLayout,
                   dq_r: ca.SX, ddq_r: ca.SX, x: ca.SX, err_norm: ca.SX,
                   lag: ca.SX | None) -> list[ca.SX]:
    g = sym.gains
    r = layout.size
    s = ex.dq - dq_r
    phi_b = _gain(g, "boundary")
    sat_s = sat(s / phi_b)
    s_delta = s - phi_b * sat_s
    Y = _regressor_at(ex, layout, dq_r, ddq_r)
    tau = Y @ sym.a_hat - _gain(g, "K_D") * s - sym.b_hat * sat_s  # eq. 9 with sat for sign
    p, saturated = allocate(tau, ex.actuation(), [sg.chambers for sg in ex.params.segments],
                            _gain(g, "act_damping"), _gain(g, "p_max"), _gain(g, "p_offset"))
    gamma, a_min, a_max, a_0 = (sym.adapt[k * r:(k + 1) * r] for k in range(4))
    # eq. 10 with the boundary layer, plus leakage toward the nominal a_0 (sigma-modification)
    a_dot = -gamma * (Y.T @ s_delta) - _gain(g, "leakage") * (sym.a_hat - a_0)
    b_dot = _gain(g, "Psi") * ca.fabs(s_delta)
    run = _gain(g, "adapt_on") * (1 - saturated) * _gain(g, "dt")
    a_next = ca.fmin(ca.fmax(sym.a_hat + run * a_dot, a_min), a_max)
    b_next = ca.fmin(ca.fmax(sym.b_hat + run * b_dot, 0), _gain(g, "b_max"))
    h_next = sym.h
    if lag is not None:  # the adapted preview (task space), leaking toward `preview`
        h_max = _gain(g, "preview_max")
        h_dot = (_gain(g, "preview_rate") * ca.fmin(ca.fmax(lag, -h_max), h_max)
                 - _gain(g, "leakage") * (sym.h - _gain(g, "preview")))
        h_next = ca.fmin(ca.fmax(sym.h + run * h_dot, 0), h_max)
    return [p, a_next, b_next, sym.w, s, tau, x,
            _aux(saturated, err_norm, [p, a_next, b_next, tau, h_next]), h_next]


def _aux(saturated: ca.SX, err_norm: ca.SX, checked: list[ca.SX]) -> ca.SX:
    total = sum((ca.sum1(ca.fabs(c)) for c in checked), err_norm)
    return ca.vertcat(saturated, err_norm, is_finite(total))


COORDS = ("pcc", "uv")
PHI_RATE_EPS = 1e-3  # [rad] regularizes the phi component of a reported s at theta -> 0


def _pcc_to_uv(qp: ca.SX, dqp: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(phi_i, theta_i) and rates -> bending vectors (u_i, v_i) and rates."""
    uv, duv = [], []
    for i in range(qp.shape[0] // 2):
        phi, th, dphi, dth = qp[2 * i], qp[2 * i + 1], dqp[2 * i], dqp[2 * i + 1]
        c, sn = ca.cos(phi), ca.sin(phi)
        uv += [th * c, th * sn]
        duv += [dth * c - th * sn * dphi, dth * sn + th * c * dphi]
    return ca.vertcat(*uv), ca.vertcat(*duv)


def _uv_to_pcc_rate_force(qp: ca.SX, s_uv: ca.SX, tau_uv: ca.SX) -> tuple[ca.SX, ca.SX]:
    """s and tau reported in (phi, theta): tau exactly (J_b^T tau), s with phi' = tangential
    rate / theta regularized by PHI_RATE_EPS at the straight pose (s is for telemetry only)."""
    s_out, t_out = [], []
    for i in range(qp.shape[0] // 2):
        phi, th = qp[2 * i], qp[2 * i + 1]
        c, sn = ca.cos(phi), ca.sin(phi)
        su, sv, tu, tv = s_uv[2 * i], s_uv[2 * i + 1], tau_uv[2 * i], tau_uv[2 * i + 1]
        s_out += [(c * sv - sn * su) * th / (th * th + PHI_RATE_EPS**2), c * su + sn * sv]
        t_out += [th * (c * tv - sn * tu), c * tu + sn * tv]
    return ca.vertcat(*s_out), ca.vertcat(*t_out)


def _ref_to_uv(ref: ca.SX, nq: int) -> ca.SX:
    """A curvature-space reference (q_d, q_d', q_d'') in (phi, theta) -> bending vectors."""
    q_d, v_d, a_d = ref[0:nq], ref[nq:2 * nq], ref[2 * nq:]
    uv, duv = _pcc_to_uv(q_d, v_d)
    c = ca.SX.sym("c", nq)  # q_d'' enters linearly: d(duv)/d(v_d) a_d + d(duv)/d(q_d) v_d
    dduv = ca.jacobian(duv, v_d) @ a_d + ca.substitute(ca.jtimes(
        ca.substitute(duv, v_d, c), q_d, v_d), c, v_d)
    return ca.vertcat(uv, duv, dduv)


def _previewed(ref: ca.SX, h: ca.SX) -> ca.SX:
    """(x_d, x_d', x_d'') extrapolated h ahead (second order; x_d'' held)."""
    k = ref.shape[0] // 3
    x, v, a = ref[0:k], ref[k:2 * k], ref[2 * k:]
    return ca.vertcat(x + h * v + 0.5 * h * h * a, v + h * a, a)


IK_ITERATIONS = 2  # per cycle, warm-started from the last cycle's posture (the reference moves
# a fraction of a millimetre per cycle, so two damped Gauss-Newton steps keep up with it)
# Damping of the IK's pseudo-inverse [m]. Against the null-space pull it leaves a task-space
# bias ~ IK_DAMPING^2 ik_null: 0.1 mm at the law's jac_damping (0.01), ~1 um here.
IK_DAMPING = 1e-3


def _static_pid(ex: ArmExpressions, sym: LawSymbols, layout: CoefficientLayout, x_d: ca.SX,
                v_d: ca.SX, x: ca.SX, xdot: ca.SX, J: ca.SX, err_norm: ca.SX) -> list[ca.SX]:
    """The practitioners' baseline: static model inverse plus a task-space PID.

    q_d = IK(x_d) (damped Gauss-Newton, null-space step toward least bending, warm-started from
    w); the feedforward is the torque that holds q_d in statics, k(q_d) + g(q_d) = Y(q_d, 0, 0,
    0) a_0 with the nominal coefficients a_0; the PID on the measured tip error acts through J^T
    (a task-space force); p = allocate(tau) with the allocation's rules. Anti-windup: the
    integral is frozen while a chamber is at p_max and clipped to +-pid_i_max [m s].
    """
    g = sym.gains
    nq, r = 2 * ex.n, layout.size
    integ, q_k = sym.w[0:3], sym.w[3:]
    tip_fk, q = ex.tip(), ex.q
    bend = ca.gradient(0.5 * sum(w for _, _, w in ex.bending), q)
    k_ik = _gain(g, "ik_null")
    for _ in range(IK_ITERATIONS):
        f_k, J_k = ca.substitute([tip_fk, J], [q], [q_k])
        Jp_k = damped_pinv(J_k, IK_DAMPING)
        N_k = ca.SX.eye(nq) - Jp_k @ J_k
        q_k = q_k + Jp_k @ (x_d - f_k) - N_k @ (k_ik * ca.substitute(bend, q, q_k))
    c1, c2 = ca.SX.sym("dq_r", nq), ca.SX.sym("ddq_r", nq)
    Y0 = ca.substitute(ex.regressor(c1, c2, layout), ca.vertcat(c1, c2, q, ex.dq),
                       ca.vertcat(ca.SX.zeros(2 * nq), q_k, ca.SX.zeros(nq)))
    a_0 = sym.adapt[3 * r:4 * r]
    e, de = x_d - x, v_d - xdot
    force = _gain(g, "pid_Kp") * e + _gain(g, "pid_Ki") * integ + _gain(g, "pid_Kd") * de
    tau = Y0 @ a_0 + J.T @ force
    p, saturated = allocate(tau, ex.actuation(), [sg.chambers for sg in ex.params.segments],
                            _gain(g, "act_damping"), _gain(g, "p_max"), _gain(g, "p_offset"))
    i_max = _gain(g, "pid_i_max")
    integ_next = ca.fmin(ca.fmax(integ + (1 - saturated) * _gain(g, "dt") * e, -i_max), i_max)
    w_next = ca.vertcat(integ_next, q_k)
    return [p, sym.a_hat, sym.b_hat, w_next, ca.SX.zeros(nq), tau, x,
            _aux(saturated, err_norm, [p, tau, w_next]), sym.h]


def build_law(name: str, ex: ArmExpressions, layout: CoefficientLayout,
              input_coords: str = "pcc") -> ca.Function:
    """One control law as a CasADi Function with the common signature.

    `ex` must be built in the bending-vector coordinates ("uv"): the law is computed there.
    `input_coords` is the convention of q, dq (and of a curvature-space reference): "pcc"
    inputs are mapped to (u, v) inside the same compiled function. The IK posture in w is in
    (u, v) whatever the input coordinates.
    """
    if name not in LAWS:
        raise ValueError(f"law: must be one of {LAWS}, got {name!r}")
    if ex.coords != "uv":
        raise ValueError(f"build_law: needs expressions in 'uv' coordinates, got {ex.coords!r}")
    if input_coords not in COORDS:
        raise ValueError(f"input_coords: must be one of {COORDS}, got {input_coords!r}")
    nq = 2 * ex.n
    task = name != "ac_curvature"
    sym = _symbols(ex, 9 if task else 3 * nq, layout.size)
    g = sym.gains
    q, dq = ex.q, ex.dq
    ref = sym.ref
    if not task and input_coords == "pcc":
        ref = _ref_to_uv(ref, nq)
    raw = ref  # before the preview: the lag is measured against it
    # The task-space AC previews by its adapted horizon h; the others by their gain (0 for the
    # benchmarks).
    ref = _previewed(ref, sym.h[0] if name == "ac_task" else _gain(g, "preview"))
    alpha, eps, lam = _gain(g, "alpha"), _gain(g, "sig_eps"), _gain(g, "Lambda")
    J = ex.tip_jacobian()
    # The tip the task loop closes on: measured (tip_measured = 1) or the estimate's PCC tip.
    x_fk, xdot_fk = ex.tip(), J @ dq
    w_tip = _gain(g, "tip_measured")
    x = x_fk + w_tip * (sym.tip[0:3] - x_fk)
    xdot = xdot_fk + w_tip * (sym.tip[3:6] - xdot_fk)
    if task:
        x_d, v_d, a_d = ref[0:3], ref[3:6], ref[6:9]
        e = x_d - x
        Jp = damped_pinv(J, _gain(g, "jac_damping"))
    else:
        q_d, v_d, a_d = ref[0:nq], ref[nq:2 * nq], ref[2 * nq:]
        e = q_d - q
    err_norm = ca.norm_2(e)
    if name == "static_pid":
        outs = _static_pid(ex, sym, layout, x_d, v_d, x, xdot, J, err_norm)
    elif name == "id_task":
        Kp, Kd = _gain(g, "Kp"), _gain(g, "Kd")
        acc = a_d + Kd * (v_d - xdot) + Kp * e - _jdot_times(ex, J, dq)
        ddq_cmd = Jp @ acc - (ca.SX.eye(nq) - Jp @ J) @ (Kd * dq)
        tau = _regressor_at(ex, layout, dq, ddq_cmd) @ sym.a_hat
        p, saturated = allocate(tau, ex.actuation(), [sg.chambers for sg in ex.params.segments],
                                _gain(g, "act_damping"), _gain(g, "p_max"), _gain(g, "p_offset"))
        outs = [p, sym.a_hat, sym.b_hat, sym.w, ca.SX.zeros(nq), tau, x,
                _aux(saturated, err_norm, [p, tau]), sym.h]
    else:
        s_e, ds_e = sig(e, alpha, eps)
        if task:
            N = ca.SX.eye(nq) - Jp @ J
            k_n = _gain(g, "null_gain")
            bend = ca.gradient(0.5 * sum(w for _, _, w in ex.bending), q)  # grad H = q in (u, v)
            dbend = ca.jtimes(bend, q, dq)
            dq_r = Jp @ (v_d + lam * s_e) - N @ (k_n * bend)  # eq. 14 + null space
            ddq_r = (Jp @ (a_d + lam * ds_e * (v_d - xdot) - _jdot_times(ex, J, dq_r))
                     - N @ (k_n * dbend))
        else:
            dq_r = v_d + lam * s_e  # eq. 5
            ddq_r = a_d + lam * ds_e * (v_d - dq)
        lag = None
        if task:  # the tip's lag behind the reference along its velocity [s]
            x_raw, v_raw = raw[0:3], raw[3:6]
            lag = ca.dot(x_raw - x, v_raw) / (ca.dot(v_raw, v_raw) + LAG_SPEED_FLOOR**2)
        outs = _adaptive_tail(ex, sym, layout, dq_r, ddq_r, x, err_norm, lag)
    inputs = sym.inputs()
    if input_coords == "pcc":
        q_in, dq_in = ca.SX.sym("q_pcc", nq), ca.SX.sym("dq_pcc", nq)
        outs[4], outs[5] = _uv_to_pcc_rate_force(q_in, outs[4], outs[5])
        q_uv, dq_uv = _pcc_to_uv(q_in, dq_in)
        outs = ca.substitute(outs, [q, dq], [q_uv, dq_uv])
        inputs = [q_in, dq_in, *inputs[2:]]
    return ca.Function(name, inputs, [ca.densify(o) for o in outs], INPUT_NAMES, OUTPUT_NAMES)
