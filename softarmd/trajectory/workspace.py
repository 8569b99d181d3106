"""Reachability: every point of a reference must be a tip position the arm can take."""

from __future__ import annotations

import numpy as np

from softarmd.model import ArmModel
from softarmd.trajectory.paths import Trajectory


class UnreachableError(ValueError):
    """A reference point lies outside the arm's reachable workspace."""


def inverse_kinematics(model: ArmModel, target: np.ndarray, q0: np.ndarray | None = None,
                       iters: int = 200, damping: float = 1e-3, tol: float = 1e-6
                       ) -> tuple[np.ndarray, float]:
    """Damped least squares on the tip position; returns (q, residual [m])."""
    q = np.zeros(model.nq) if q0 is None else np.array(q0, float)
    kin = model.library["kin"]
    err = np.inf
    for _ in range(iters):
        _, x, J = kin(q)
        e = np.asarray(target, float) - np.asarray(x).ravel()
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        J = np.asarray(J)
        q = q + J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(3), e)
    return q, err


def check_reachable(traj_base: Trajectory, model: ArmModel, *, tol_m: float = 2e-3,
                    stride_s: float = 0.05) -> np.ndarray:
    """Raise UnreachableError naming the first unreachable point; returns the IK path (q rows)."""
    if traj_base.frame != "base":
        raise ValueError("check_reachable: needs the trajectory in the base frame (to_base())")
    step = max(1, round(stride_s / traj_base.dt))
    qs = []
    q = np.zeros(model.nq)
    for i in range(0, len(traj_base.x), step):
        q, err = inverse_kinematics(model, traj_base.x[i], q)
        if err > tol_m:
            # A warm start can stall in a poor branch: retry from a few bent postures.
            for seed in ([0, 0.6, 0, 0.3], [0, 0.3, np.pi, 0.6], [np.pi / 2, 0.8, -np.pi / 2, 0.4]):
                q2, err2 = inverse_kinematics(model, traj_base.x[i], np.resize(seed, model.nq))
                if err2 < err:
                    q, err = q2, err2
        if err > tol_m:
            raise UnreachableError(
                f"{traj_base.name}: the point {np.round(traj_base.x[i], 4).tolist()} m (base frame)"
                f" at t = {i * traj_base.dt:.2f} s is outside the reachable workspace "
                f"(closest reachable tip is {err * 1000:.1f} mm away)")
        qs.append(q)
    return np.array(qs)
