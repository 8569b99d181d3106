"""Model benchmark: code generation and per-cycle cost of the compiled PCC dynamics.

For n = 1..8 segments: codegen + compile time of `ArmModel` in a fresh cache directory, the
size of the generated C and of the library, and `ArmModel.update(q, dq)` (M, C, D, g, k, A in
one compiled call) median / p99 from Python. Then the whole `Controller.step` at n = 2 for every
law. Targets: update <= 1.5 us median at n = 2, Controller.step <= 5 us median.

With the optional extra `bench` installed (`pip install -e .[bench]`: Pinocchio, Drake) it also
times the Augmented Rigid Body equivalent of the same arm (Katzschmann et al. 2019, the paper's
Fig. 3b comparison): each PCC segment becomes the rigid chain Rz(phi) Ry(theta/2) Pz(l/2)
[mass] Pz(l/2) Ry(theta/2) Rz(-phi), l = the chord length, i.e. 6 rigid states per segment.
Rows: the rigid terms alone (Pinocchio crba + nonLinearEffects; Drake CalcMassMatrix +
CalcBiasTerm + CalcGravityGeneralizedForces), and the full update that maps them back to the
PCC coordinates (xi(q), J, J'q', M = J^T M_xi J, h = J^T (h_xi + M_xi J'q')), all from Python.

    .venv/bin/python benchmarks/bench_model.py [--max-n 8] [--n 20000] [--no-compile]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

try:
    import softarmd  # noqa: F401
except ImportError:  # run as a script from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import casadi as ca

from softarmd.control import LAWS, Controller
from softarmd.model import ArmModel, ArmParams, SegmentParams
from softarmd.model import codegen as cg

UPDATE_TARGET_US = 1.5
STEP_TARGET_US = 5.0
# Segments beyond the paper's two: like the second one.
EXTRA_SEGMENT = SegmentParams(0.122, 0.135, 0.083, 0.009, 0.15)


def arm(n: int) -> ArmParams:
    segs = list(ArmParams.paper().segments)[:n] + [EXTRA_SEGMENT] * max(0, n - 2)
    return ArmParams(segs)


def bent_state(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = np.empty(2 * n)
    q[0::2] = rng.uniform(-math.pi, math.pi, n)
    q[1::2] = rng.uniform(0.2, 1.0, n)
    return q, rng.normal(0, 0.5, 2 * n)


def measure(fn: Callable[[], object], n: int) -> tuple[float, float]:
    """(median, p99) in microseconds of n timed calls after a warm-up."""
    for _ in range(min(n, 2000)):
        fn()
    clock = time.perf_counter_ns
    samples = np.empty(n)
    for i in range(n):
        t0 = clock()
        fn()
        samples[i] = clock() - t0
    samples.sort()
    return float(np.median(samples)) / 1e3, float(samples[int(0.99 * (n - 1))]) / 1e3


def timer_overhead_us() -> float:
    clock = time.perf_counter_ns
    s = []
    for _ in range(20000):
        t0 = clock()
        s.append(clock() - t0)
    return statistics.median(s) / 1e3


# -- the compiled model ---------------------------------------------------------------------------
def codegen_row(n: int, fresh: bool) -> tuple[ArmModel, dict[str, float]]:
    """Build ArmModel for n segments (in a fresh cache dir when `fresh`) and size its code."""
    row: dict[str, float] = {}
    saved = os.environ.get("SOFTARM_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="softarm-bench-") as tmp:
        if fresh:
            os.environ["SOFTARM_CACHE_DIR"] = tmp
        try:
            t0 = time.perf_counter()
            model = ArmModel(arm(n))
            row["build_s"] = time.perf_counter() - t0
            row["so_kb"] = (model.library.path.stat().st_size / 1024
                            if model.library.compiled else math.nan)
            # The same C again, generated into a scratch dir, to report its size and the share
            # of the build spent before the C compiler (symbolic derivation + code generation).
            t0 = time.perf_counter()
            fns = model._build_functions()
            gen = ca.CodeGenerator("model.c", {"with_header": False, "casadi_real": "double"})
            for f in fns:
                gen.add(f)
            gen.generate(tmp + os.sep)
            row["derive_gen_s"] = time.perf_counter() - t0
            row["c_kb"] = (Path(tmp) / "model.c").stat().st_size / 1024
        finally:
            if fresh:
                if saved is None:
                    os.environ.pop("SOFTARM_CACHE_DIR", None)
                else:
                    os.environ["SOFTARM_CACHE_DIR"] = saved
    return model, row


def update_row(model: ArmModel, iters: int) -> tuple[float, float]:
    q, dq = bent_state(model.n)
    return measure(lambda: model.update(q, dq), iters)


def controller_rows(iters: int) -> list[tuple[str, float, float]]:
    ctrl = Controller(ArmParams.paper())
    q, dq = bent_state(2)
    x = ArmModel(ArmParams.paper()).tip_position(q)
    ref_task = np.concatenate([x + 0.005, np.zeros(6)])
    tip = np.concatenate([x + 0.001, [0.01, 0.0, -0.01]])  # measured tip, near the PCC one
    ref_q = np.concatenate([q + 0.02, np.zeros(8)])
    rows = []
    for law in LAWS:
        ctrl.select(law)
        ctrl.reset_adaptation()
        ref = ref_q if law == "ac_curvature" else ref_task
        med, p99 = measure(lambda ref=ref: ctrl.step(q, dq, ref, tip), iters)
        rows.append((law, med, p99))
    return rows


# -- Augmented Rigid Body equivalents ------------------------------------------------------------
class ArbMap:
    """PCC (phi, theta) of each segment -> the 6 rigid states of its ARB chain, with J, J'q'."""

    def __init__(self, params: ArmParams) -> None:
        self.L = np.array([s.length for s in params.segments])
        self.n = params.n
        self.xi = np.zeros(6 * self.n)
        self.dxi = np.zeros(6 * self.n)
        self.J = np.zeros((6 * self.n, 2 * self.n))
        self.Jdq = np.zeros(6 * self.n)
        for i in range(self.n):
            self.J[6 * i, 2 * i] = 1.0
            self.J[6 * i + 5, 2 * i] = -1.0
            self.J[6 * i + 1, 2 * i + 1] = self.J[6 * i + 4, 2 * i + 1] = 0.5

    @staticmethod
    def _chord(L: float, th: float) -> tuple[float, float, float]:
        """l = L sin(x)/x with x = theta/2, and dl/dtheta, d2l/dtheta2 (series near 0)."""
        x = 0.5 * th
        if abs(x) < 1e-3:
            x2 = x * x
            return L * (1 - x2 / 6), L * 0.5 * (-x / 3 + x * x2 / 30), L * 0.25 * (-1 / 3 + x2 / 10)
        s, c = math.sin(x), math.cos(x)
        f = s / x
        f1 = (x * c - s) / (x * x)
        f2 = (-x * x * s - 2 * x * c + 2 * s) / (x * x * x)
        return L * f, L * 0.5 * f1, L * 0.25 * f2

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        for i in range(self.n):
            phi, th, dphi, dth = q[2 * i], q[2 * i + 1], dq[2 * i], dq[2 * i + 1]
            ell, d1, d2 = self._chord(self.L[i], th)
            k = 6 * i
            self.xi[k:k + 6] = phi, 0.5 * th, 0.5 * ell, 0.5 * ell, 0.5 * th, -phi
            self.dxi[k:k + 6] = dphi, 0.5 * dth, 0.5 * d1 * dth, 0.5 * d1 * dth, 0.5 * dth, -dphi
            self.J[k + 2, 2 * i + 1] = self.J[k + 3, 2 * i + 1] = 0.5 * d1
            self.Jdq[k + 2] = self.Jdq[k + 3] = 0.5 * d2 * dth * dth


def pinocchio_rows(params: ArmParams, iters: int) -> tuple[list[tuple[str, float, float]], float]:
    import pinocchio as pin

    model = pin.Model()
    model.gravity.linear = np.asarray(params.gravity)
    parent = 0
    frames = []
    for i, seg in enumerate(params.segments):
        joints = (pin.JointModelRZ(), pin.JointModelRY(), pin.JointModelPZ(), pin.JointModelPZ(),
                  pin.JointModelRY(), pin.JointModelRZ())
        for k, jm in enumerate(joints):
            parent = model.addJoint(parent, jm, pin.SE3.Identity(), f"s{i}_j{k}")
            if k == 2:  # the segment's mass at the chord midpoint
                model.appendBodyToJoint(parent, pin.Inertia(seg.mass, np.zeros(3),
                                                            np.zeros((3, 3))),
                                        pin.SE3.Identity())
        frames.append(parent)
    data = model.createData()
    arb = ArbMap(params)
    q, dq = bent_state(params.n)
    arb.update(q, dq)
    # The chain reproduces the PCC kinematics: its last joint sits at the model's tip.
    pin.forwardKinematics(model, data, arb.xi)
    tip_err = float(np.linalg.norm(data.oMi[frames[-1]].translation
                                   - ArmModel(params).tip_position(q)))

    def rigid() -> None:
        pin.crba(model, data, arb.xi)
        pin.nonLinearEffects(model, data, arb.xi, arb.dxi)

    def full() -> tuple[np.ndarray, np.ndarray]:
        arb.update(q, dq)
        M_xi = pin.crba(model, data, arb.xi)
        M_xi = np.triu(M_xi) + np.triu(M_xi, 1).T  # crba fills the upper triangle
        h_xi = pin.nonLinearEffects(model, data, arb.xi, arb.dxi)
        J = arb.J
        return J.T @ M_xi @ J, J.T @ (h_xi + M_xi @ arb.Jdq)

    rows = [("Pinocchio crba + nonLinearEffects (6n rigid states)", *measure(rigid, iters)),
            ("Pinocchio ARB update incl. map to PCC", *measure(full, iters))]
    return rows, tip_err


def drake_rows(params: ArmParams, iters: int) -> tuple[list[tuple[str, float, float]], float]:
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.multibody.tree import (
        PrismaticJoint,
        RevoluteJoint,
        SpatialInertia,
        UnitInertia,
    )

    plant = MultibodyPlant(0.0)
    plant.mutable_gravity_field().set_gravity_vector(np.asarray(params.gravity))
    parent = plant.world_body()
    z, y = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    tiny = SpatialInertia(1e-9, np.zeros(3), UnitInertia(1e-9, 1e-9, 1e-9))  # massless links
    for i, seg in enumerate(params.segments):
        kinds = ((RevoluteJoint, z), (RevoluteJoint, y), (PrismaticJoint, z),
                 (PrismaticJoint, z), (RevoluteJoint, y), (RevoluteJoint, z))
        for k, (Joint, axis) in enumerate(kinds):
            inertia = (SpatialInertia(seg.mass, np.zeros(3), UnitInertia(1e-9, 1e-9, 1e-9))
                       if k == 2 else tiny)
            body = plant.AddRigidBody(f"s{i}_b{k}", inertia)
            plant.AddJoint(Joint(f"s{i}_j{k}", parent.body_frame(), body.body_frame(), axis))
            parent = body
    plant.Finalize()
    ctx = plant.CreateDefaultContext()
    arb = ArbMap(params)
    q, dq = bent_state(params.n)
    arb.update(q, dq)
    plant.SetPositions(ctx, arb.xi)
    tip_err = float(np.linalg.norm(plant.EvalBodyPoseInWorld(ctx, parent).translation()
                                   - ArmModel(params).tip_position(q)))

    def rigid() -> None:
        plant.SetPositions(ctx, arb.xi)
        plant.SetVelocities(ctx, arb.dxi)
        plant.CalcMassMatrix(ctx)
        plant.CalcBiasTerm(ctx)
        plant.CalcGravityGeneralizedForces(ctx)

    def full() -> tuple[np.ndarray, np.ndarray]:
        arb.update(q, dq)
        plant.SetPositions(ctx, arb.xi)
        plant.SetVelocities(ctx, arb.dxi)
        M_xi = plant.CalcMassMatrix(ctx)
        h_xi = plant.CalcBiasTerm(ctx) - plant.CalcGravityGeneralizedForces(ctx)
        J = arb.J
        return J.T @ M_xi @ J, J.T @ (h_xi + M_xi @ arb.Jdq)

    rows = [("Drake CalcMassMatrix + CalcBiasTerm + gravity", *measure(rigid, iters)),
            ("Drake ARB update incl. map to PCC", *measure(full, iters))]
    return rows, tip_err


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-n", type=int, default=8, help="largest number of segments (1..8)")
    ap.add_argument("--n", type=int, default=20000, help="timed calls per case")
    ap.add_argument("--no-compile", action="store_true",
                    help="use the shared cache instead of timing a fresh build")
    args = ap.parse_args(argv)
    max_n = max(1, min(args.max_n, 8))
    iters = max(100, min(args.n, 1_000_000))

    print(f"softarm model benchmark  python {platform.python_version()}  casadi {ca.__version__}"
          f"  cc {cg.compiler() or 'none (interpreted)'}  {platform.machine()}")
    print(f"timer overhead {timer_overhead_us():.3f} us (included in the figures)\n")
    hdr = (f"{'n':>2} {'build s':>8} {'derive+C s':>10} {'C kB':>8} {'.so kB':>8} "
           f"{'update med us':>14} {'p99 us':>8}")
    print(hdr)
    print("-" * len(hdr))
    for n in range(1, max_n + 1):
        model, row = codegen_row(n, fresh=not args.no_compile)
        med, p99 = update_row(model, iters)
        print(f"{n:>2} {row['build_s']:8.2f} {row['derive_gen_s']:10.3f} {row['c_kb']:8.0f} "
              f"{row['so_kb']:8.0f} {med:14.3f} {p99:8.3f}", flush=True)
        if n == 2:
            update_n2 = med

    print(f"\n{'Controller.step, n = 2 (law)':52s} {'med us':>8} {'p99 us':>8}")
    ctrl = controller_rows(iters)
    for law, med, p99 in ctrl:
        print(f"{law:52s} {med:8.3f} {p99:8.3f}")

    params = ArmParams.paper()
    print(f"\n{'Augmented Rigid Body equivalent, n = 2':52s} {'med us':>8} {'p99 us':>8}")
    ref_med, ref_p99 = update_row(ArmModel(params), iters)
    print(f"{'softarm ArmModel.update (for reference)':52s} {ref_med:8.3f} {ref_p99:8.3f}")
    for name, fn in (("pinocchio", pinocchio_rows), ("pydrake", drake_rows)):
        try:
            __import__(name)
        except ImportError:
            print(f"{name}: not installed, skipped (pip install -e .[bench])")
            continue
        rows, tip_err = fn(params, iters)
        for label, med, p99 in rows:
            print(f"{label:52s} {med:8.3f} {p99:8.3f}")
        print(f"  (its ARB chain puts the tip {tip_err * 1e3:.1e} mm from the PCC tip)")

    if max_n >= 2:
        ok_u = update_n2 <= UPDATE_TARGET_US
        print(f"\nupdate n=2: {update_n2:.3f} us median, target <= {UPDATE_TARGET_US} us: "
              f"{'ok' if ok_u else 'MISSED'}")
    step = dict((law, med) for law, med, _ in ctrl)["ac_task"]
    print(f"Controller.step (ac_task) n=2: {step:.3f} us median, target <= {STEP_TARGET_US} us: "
          f"{'ok' if step <= STEP_TARGET_US else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
