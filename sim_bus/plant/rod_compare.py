"""Where the rod plant differs from the PCC plant: the hanging arm under the paper's step input.

Both plants get the same true parameters (`true_params(payload)`) and the same chamber
pressures (the paper's step through the valve model, as in `softarm model-compare`). Reported
per payload, in the base frame (distances do not depend on the frame):
- tip difference rod - PCC plant: steady (mean of the last 0.5 s), largest and mean over time;
- the PCC-equivalent configuration fitted to the rod's segment end frames vs the PCC plant's;
- "belief": the distance between the rod's true tip and the PCC tip of its own fitted
  configuration, i.e. what an estimator that sees only the segment ends' orientations and
  trusts PCC kinematics gets wrong on this arm.

    python -m sim_bus.plant.rod_compare [--duration-s 8] [--json] [--pcc-limit]

--pcc-limit adds the validation case where PCC is exact (gravity off, uniform moments): the
tip of the settled rod against the PCC statics k_s (u, v) = A p, for single chambers at the
1.2 bar ceiling and for the paper's step.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np

from sim_bus.experiments.model_compare import STEP_BAR  # the paper's step
from sim_bus.plant import ArmPlant, ValveBank, make_plant, true_params
from softarmd.model.params import chamber_angles

STEP_S = 0.002
STEADY_WINDOW_S = 0.5
PAYLOADS_KG = (0.0, 0.012, 0.025)


def _uv_to_pcc(uv: np.ndarray) -> np.ndarray:
    q = np.empty_like(uv)
    q[0::2], q[1::2] = np.arctan2(uv[1::2], uv[0::2]), np.hypot(uv[0::2], uv[1::2])
    return q


def compare(payload_kg: float, duration_s: float = 8.0) -> dict[str, float]:
    params = true_params(payload_kg)
    rod, pcc = make_plant("rod", params), make_plant("pcc", params)
    belief = ArmPlant(params)  # PCC kinematics of the rod's fitted configuration
    valves = ValveBank(params.n_chambers, dt=STEP_S)
    steps = round(duration_s / STEP_S)
    window = round(STEADY_WINDOW_S / STEP_S)
    tip_r, tip_p = np.zeros((steps, 3)), np.zeros((steps, 3))
    q_r, q_p = np.zeros((window, 4)), np.zeros((window, 4))
    p_step = np.array(STEP_BAR)
    for k in range(steps):
        p = valves.step(p_step)
        rod.step(p, STEP_S)
        pcc.step(p, STEP_S)
        tip_r[k], tip_p[k] = rod.tip_base(), pcc.tip_base()
        if k >= steps - window:
            q_r[k - steps + window], q_p[k - steps + window] = rod.q, pcc.q
    diff = np.linalg.norm(tip_r - tip_p, axis=1)
    ss_r, ss_p = tip_r[-window:].mean(axis=0), tip_p[-window:].mean(axis=0)
    qr, qp = q_r.mean(axis=0), q_p.mean(axis=0)
    belief.set_pcc(_uv_to_pcc(qr))
    th_r, th_p = np.hypot(qr[0::2], qr[1::2]), np.hypot(qp[0::2], qp[1::2])
    return {
        "payload_g": payload_kg * 1000,
        "steady_diff_cm": float(np.linalg.norm(ss_r - ss_p)) * 100,
        "max_diff_cm": float(diff.max()) * 100,
        "mean_diff_cm": float(diff.mean()) * 100,
        "rod_tip_cm": [float(x) * 100 for x in ss_r],
        "pcc_tip_cm": [float(x) * 100 for x in ss_p],
        "theta_rod_rad": [float(x) for x in th_r],
        "theta_pcc_rad": [float(x) for x in th_p],
        "belief_error_cm": float(np.linalg.norm(belief.tip_base() - ss_r)) * 100,
    }


PCC_LIMIT_CASES = {
    "paper step": STEP_BAR,
    "chamber 1 at 1.2 bar": (1.2, 0, 0, 0, 0, 0),
    "chamber 5 at 1.2 bar": (0, 0, 0, 0, 1.2, 0),
    "chambers 2 + 6 at 1.2 bar": (0, 1.2, 0, 0, 0, 1.2),
}


def pcc_limit(p_bar: tuple[float, ...], settle_s: float = 6.0) -> float:
    """Tip distance [m] of the settled rod (gravity off) from the PCC statics."""
    params = replace(true_params(0.0), gravity=(0.0, 0.0, 0.0))
    rod = make_plant("rod", params)
    p = np.array(p_bar, float)
    for _ in range(round(settle_s / STEP_S)):
        rod.step(p, STEP_S)
    uv, col = np.zeros(2 * params.n), 0
    for i, seg in enumerate(params.segments):
        for psi in chamber_angles(seg.chambers):
            uv[2 * i:2 * i + 2] -= seg.actuator_gain * p[col] * np.array(
                [np.cos(psi), np.sin(psi)]) / seg.stiffness
            col += 1
    pcc = ArmPlant(params)
    pcc.set_pcc(_uv_to_pcc(uv))
    return float(np.linalg.norm(rod.tip_base() - pcc.tip_base()))


def format_rows(rows: list[dict[str, float]]) -> str:
    head = (f"{'payload':>7s} {'steady':>7s} {'max':>6s} {'mean':>6s}   {'theta rod':>13s} "
            f"{'theta PCC':>13s} {'belief':>7s}")
    lines = ["tip difference rod - PCC plant [cm], fitted bending angles [rad], PCC tip of the "
             "rod's fitted q vs its true tip [cm]", head, "-" * len(head)]
    for r in rows:
        tr, tp = r["theta_rod_rad"], r["theta_pcc_rad"]
        lines.append(f"{r['payload_g']:5.0f} g {r['steady_diff_cm']:7.2f} {r['max_diff_cm']:6.2f} "
                     f"{r['mean_diff_cm']:6.2f}   {tr[0]:6.3f} {tr[1]:6.3f} {tp[0]:6.3f} "
                     f"{tp[1]:6.3f} {r['belief_error_cm']:7.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bus.plant.rod_compare",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=8.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--pcc-limit", action="store_true",
                    help="also the gravity-free uniform-moment cases against the PCC statics")
    args = ap.parse_args(argv)
    if not 1.0 <= args.duration_s <= 600:
        print("--duration-s: must be in [1, 600]", file=sys.stderr)
        return 2
    rows = [compare(kg, args.duration_s) for kg in PAYLOADS_KG]
    limit = ({name: pcc_limit(p) for name, p in PCC_LIMIT_CASES.items()}
             if args.pcc_limit else {})
    if args.json:
        print(json.dumps({"step": rows, "pcc_limit_tip_error_mm":
                          {k: v * 1e3 for k, v in limit.items()}}))
        return 0
    print(format_rows(rows))
    if limit:
        print("\nPCC limit (gravity off, uniform moments): rod tip vs PCC statics")
        for name, err in limit.items():
            print(f"  {name:28s} {err * 1e3:6.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
