"""Reachability: every tabulated point of a reference must be a tip position the arm can take.

Checking samples a fixed stride apart let a short excursion slip between two of them, so the
check covers every row of the table (1 ms apart: with the reference speed limit the tip moves
far less than the tolerance between rows). It is done in two passes to stay fast: sequential
damped least squares on a coarse stride (warm-started, with re-seeding where it stalls), then
all rows at once from the interpolated coarse solutions with a few batched Newton steps of the
compiled kinematics mapped over the rows; rows still off are retried one by one.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from softarmd.model import ArmModel
from softarmd.model.codegen import FastCall
from softarmd.trajectory.paths import Trajectory

COARSE_STRIDE_S = 0.05
BATCH_ROWS = 8192  # rows per mapped evaluation: bounded memory, frequent cancellation checks
BATCH_ITERS = 6
_SEEDS = ([0, 0.6, 0, 0.3], [0, 0.3, np.pi, 0.6], [np.pi / 2, 0.8, -np.pi / 2, 0.4])


class UnreachableError(ValueError):
    """A reference point lies outside the arm's reachable workspace."""


class PlanCancelled(Exception):
    """The caller asked the check to stop (its result would be discarded)."""


class _Kinematics:
    """One planning call's workspace on the shared model's compiled tip kinematics (the
    model/data split of softarmd.model.arm_model): preallocated buffers (FastCall) for one
    posture, or BATCH_ROWS postures at once through the function mapped over columns."""

    def __init__(self, model: ArmModel, rows: int = 1) -> None:
        kin = model.library["kin"]
        fn = kin if rows == 1 else kin.map(rows, "serial")
        nq = model.nq
        self.rows, self.nq = rows, nq
        self.q = np.zeros((nq, rows), order="F")
        frames = np.zeros(fn.size_out(0), order="F")
        self.x = np.zeros((3, rows), order="F")
        self.J = np.zeros((3, nq * rows), order="F")
        self._call = FastCall(fn, [self.q], [frames, self.x, self.J])

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tips (rows, 3) and Jacobians (rows, 3, nq) of the postures q (rows, nq)."""
        self.q[:] = np.asarray(q, float).reshape(self.rows, self.nq).T
        self._call()
        J = self.J.reshape(3, self.nq, self.rows, order="F").transpose(2, 0, 1)
        return self.x.T.copy(), J.copy()


def inverse_kinematics(model: ArmModel, target: np.ndarray, q0: np.ndarray | None = None,
                       iters: int = 200, damping: float = 1e-3, tol: float = 1e-6,
                       kin: _Kinematics | None = None) -> tuple[np.ndarray, float]:
    """Damped least squares on the tip position; returns (q, residual [m])."""
    kin = kin or _Kinematics(model)
    q = np.zeros(model.nq) if q0 is None else np.array(q0, float)
    target = np.asarray(target, float)
    reg = damping**2 * np.eye(3)
    err = np.inf
    for _ in range(iters):
        x, J = kin(q)
        e = target - x[0]
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        J = J[0]
        q = q + J.T @ np.linalg.solve(J @ J.T + reg, e)
    return q, err


def _solve_point(model: ArmModel, kin: _Kinematics, target: np.ndarray, q0: np.ndarray,
                 tol_m: float) -> tuple[np.ndarray, float]:
    q, err = inverse_kinematics(model, target, q0, kin=kin)
    if err > tol_m:
        # A warm start can stall in a poor branch: retry from a few bent postures.
        for seed in _SEEDS:
            q2, err2 = inverse_kinematics(model, target, np.resize(seed, model.nq), kin=kin)
            if err2 < err:
                q, err = q2, err2
    return q, err


def _unreachable(traj: Trajectory, i: int, err: float) -> UnreachableError:
    return UnreachableError(
        f"{traj.name}: the point {np.round(traj.x[i], 4).tolist()} m (base frame) at "
        f"t = {i * traj.dt:.3f} s is outside the reachable workspace (closest reachable tip "
        f"is {err * 1000:.1f} mm away)")


def _batch_newton(kin: _Kinematics, targets: np.ndarray, q: np.ndarray, damping: float
                  ) -> np.ndarray:
    """A few damped Gauss-Newton steps on every row at once; returns the residual per row."""
    eye = damping**2 * np.eye(3)
    for _ in range(BATCH_ITERS):
        x, J = kin(q)
        e = targets - x
        JJt = J @ J.transpose(0, 2, 1) + eye
        q = q + (J.transpose(0, 2, 1) @ np.linalg.solve(JJt, e[:, :, None]))[:, :, 0]
    x, _ = kin(q)
    return np.linalg.norm(targets - x, axis=1)


REST_SNAP_MAX_M = 0.01  # a measured start this far outside the model's reach is snapped onto it


def reachable_start(model: ArmModel, start_base: np.ndarray, *, tol_m: float = 2e-3,
                    snap_max_m: float = REST_SNAP_MAX_M) -> np.ndarray:
    """Where a path may start from, given the measured tip (base frame).

    The arm hanging straight sits on the edge of the model's workspace, so mocap noise, a
    stretched arm or a slightly long real segment put the measured tip a few millimetres
    outside it, and an approach planned from there would be refused. Within `snap_max_m` the
    start moves to the closest tip the model reaches; beyond it the measurement and the model
    disagree too much to plan from (UnreachableError saying so).
    """
    start = np.asarray(start_base, float)
    kin = _Kinematics(model)
    q, err = _solve_point(model, kin, start, np.zeros(model.nq), tol_m)
    if err <= tol_m:
        return start
    if err > snap_max_m:
        raise UnreachableError(
            f"the measured tip {np.round(start, 4).tolist()} m (base frame) is "
            f"{err * 1000:.1f} mm outside the model's reachable workspace (more than "
            f"{snap_max_m * 1000:.0f} mm): check the [arm] parameters and the mocap calibration")
    return kin(q)[0][0]


def check_reachable(traj_base: Trajectory, model: ArmModel, *, tol_m: float = 2e-3,
                    stride_s: float = COARSE_STRIDE_S, damping: float = 1e-3,
                    should_stop: Callable[[], bool] | None = None) -> np.ndarray:
    """Check every row of the table; raise UnreachableError naming the first unreachable one.

    Returns the IK solutions of the coarse samples (rows `stride_s` apart). `should_stop` is
    polled between batches; when it returns true the check raises PlanCancelled.
    """
    if traj_base.frame != "base":
        raise ValueError("check_reachable: needs the trajectory in the base frame (to_base())")
    stop = should_stop or (lambda: False)
    x = traj_base.x
    n = len(x)
    step = max(1, round(stride_s / traj_base.dt))
    coarse = np.arange(0, n, step)
    if coarse[-1] != n - 1:
        coarse = np.append(coarse, n - 1)
    qs = np.empty((len(coarse), model.nq))
    q = np.zeros(model.nq)
    one = _Kinematics(model)
    for k, i in enumerate(coarse):
        if k % 64 == 0 and stop():
            raise PlanCancelled
        q, err = _solve_point(model, one, x[i], q, tol_m)
        if err > tol_m:
            raise _unreachable(traj_base, int(i), err)
        qs[k] = q
    # Every row, from the coarse solutions interpolated (per coordinate) as the start.
    batch = _Kinematics(model, min(BATCH_ROWS, n))
    for lo in range(0, n, batch.rows):
        if stop():
            raise PlanCancelled
        # The last batch overlaps the one before it, so every batch is full.
        rows = np.arange(min(lo, n - batch.rows), min(n, lo + batch.rows))
        q0 = np.column_stack([np.interp(rows, coarse, qs[:, j]) for j in range(model.nq)])
        err = _batch_newton(batch, x[rows], q0, damping)
        for r in np.flatnonzero(~(err <= tol_m)):
            i = int(rows[r])
            k = int(np.searchsorted(coarse, i))
            _, e1 = _solve_point(model, one, x[i], qs[min(k, len(qs) - 1)], tol_m)
            if e1 > tol_m:
                raise _unreachable(traj_base, i, e1)
    return qs
