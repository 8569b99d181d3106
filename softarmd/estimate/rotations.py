"""Quaternions (w, x, y, z), unit, Hamilton convention; the project's one conversion."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (Shepperd's method, numerically stable), w >= 0."""
    return np.array(quat_tuple_from_matrix(R))


def quat_tuple_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """quat_from_matrix as four floats. In scalar arithmetic: on a 3x3 matrix that is several
    times faster than numpy's per-element indexing and small-array calls."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, float).tolist()
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0:
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def positive_w(q: tuple[float, ...]) -> tuple[float, ...]:
    """q or -q (one rotation), whichever has w >= 0: this module's convention."""
    return q if q[0] >= 0 else tuple(-v for v in q)


def quat_multiply(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product a b of two (w, x, y, z) quaternions: rotation b, then a."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def quat_from_rotvec(r: Sequence[float]) -> tuple[float, float, float, float]:
    """The quaternion of a rotation by |r| about r / |r| (identity below 1e-12 rad)."""
    x, y, z = r
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(0.5 * th) / th
    return (math.cos(0.5 * th), x * s, y * s, z * s)


def matrix_from_quat(q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalized here)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    R = np.empty((3, 3)) if out is None else out
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation by |r| about r / |r|."""
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        return np.eye(3)
    k = np.asarray(r, float) / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)
