"""A control cycle's compiled part, between reading its inputs and writing its setpoints.

`step(flags, t)`, in this order:
  ESTIMATE  the estimator's one compiled evaluation (prepared by `estimator.prepare`)
  LAW       the running trajectory's row at t into `ref`, the selected law's compiled step
            with its commit, and its pressures into `commanded` when the step committed
            (valid and finite): only such a cycle is TRACKING
  TIP       the measured tip and (RUNNING) the desired tip in the world frame, for the record
  TRACKING  the worst chamber's |measured - commanded| into `worst[0]` (NaN if a sensor
            reads NaN), else 0
and returns the COMMITTED, LAW_FAILED and ESTIMATOR_FAILED bits.

Compiled (cycle_step.c, one foreign call a cycle) where a C compiler exists and the estimator
and the laws are compiled calls (softarmd/model/native.py); the same steps through the calls'
own Python path and numpy otherwise. The arrays are bound once: the loop's own buffers.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from softarmd.model.codegen import c_function
from softarmd.model.native import InPlaceCall, buffer_address, call_helper_address
from softarmd.trajectory import Trajectory

TIP, RUNNING, TRACKING, ESTIMATE, LAW = 1, 2, 4, 8, 16  # cycle_step.c
COMMITTED, LAW_FAILED, ESTIMATOR_FAILED = 1, 2, 4
TABLE_COLUMNS = 9
_SOURCE = Path(__file__).with_name("cycle_step.c")
_p = ctypes.c_void_p


class _Tail(ctypes.Structure):
    _fields_ = [("tip_body", _p), ("x_w", _p), ("ref", _p), ("R_wb", _p), ("p_wb", _p),
                ("xd_w", _p), ("measured", _p), ("commanded", _p), ("n", ctypes.c_longlong)]


class _Cycle(ctypes.Structure):
    _fields_ = [("call", _p), ("estimator", _p), ("law", _p), ("table", _p),
                ("rows", ctypes.c_longlong), ("dt", ctypes.c_double), ("ref", _p),
                ("p_law", _p), ("worst", _p), ("tail", _Tail)]


def _compiled():
    """softarm_cycle_step (None without a C compiler)."""
    return c_function("cycle_step", _SOURCE, "softarm_cycle_step",
                      (ctypes.c_void_p, ctypes.c_int, ctypes.c_double), ctypes.c_int)


class CycleStep:
    """The cycle's compiled part on the loop's buffers (module docstring). `laws` are the
    controller's compiled law calls by name, all writing their pressures to `p_law`."""

    def __init__(self, *, estimator: InPlaceCall, laws: Mapping[str, InPlaceCall],
                 p_law: np.ndarray, ref: np.ndarray, tip_body: np.ndarray, x_w: np.ndarray,
                 R_wb: np.ndarray, p_wb: np.ndarray, xd_w: np.ndarray, measured: np.ndarray,
                 commanded: np.ndarray) -> None:
        n = commanded.size
        self.estimator, self.laws = estimator, dict(laws)
        self.p_law, self.ref, self.commanded = p_law, ref, commanded
        self.arrays = (tip_body, x_w, ref[:3], R_wb, p_wb, xd_w, measured, commanded)
        sizes = (3, 3, 3, 9, 3, 3, n, n)
        names = ("tip_body", "x_w", "ref", "R_wb", "p_wb", "xd_w", "measured", "commanded")
        addresses = [buffer_address(a, k, what, order="C")  # R_wb: row-major
                     for a, k, what in zip(self.arrays, sizes, names, strict=True)]
        ref_at = buffer_address(ref, TABLE_COLUMNS, "ref")
        p_law_at = buffer_address(p_law, n, "p_law")
        self.worst = np.zeros(1)
        self._err = np.zeros(n)
        self.law: InPlaceCall | None = None
        self.law_name: str | None = None  # the name `select` was given
        self.trajectory: Trajectory | None = None
        fn = _compiled()
        calls = (estimator, *self.laws.values())
        self.compiled = fn is not None and all(c.native for c in calls)
        if self.compiled:
            self._c = _Cycle(call_helper_address(), estimator.address, None, None, 0, 1.0,
                             ref_at, p_law_at, self.worst.ctypes.data, _Tail(*addresses, n))
            self._ptr = ctypes.addressof(self._c)
            self._fn = fn

    def select(self, law: str) -> None:
        """LAW evaluates this law from now on."""
        call = self.laws[law]
        self.law, self.law_name = call, law
        if self.compiled:
            self._c.law = call.address

    def set_trajectory(self, traj: Trajectory | None) -> None:
        """LAW samples this trajectory from now on (its table is read in place)."""
        self.trajectory = traj
        if traj is None or not self.compiled:
            return
        table = traj.table
        if table.ndim != 2 or table.shape[1] != TABLE_COLUMNS or len(table) < 1:
            raise ValueError(f"trajectory table: needs (rows >= 1, {TABLE_COLUMNS}), got "
                             f"{table.shape}")
        self._c.table = buffer_address(table, table.size, "trajectory table", order="C")
        self._c.rows, self._c.dt = len(table), float(traj.dt)

    def __call__(self, flags: int, t: float = 0.0) -> int:
        if flags & LAW and (self.law is None or self.trajectory is None):
            raise RuntimeError("cycle step: LAW needs a selected law and a trajectory")
        if self.compiled:
            return self._fn(self._ptr, flags, t)
        return self._python(flags, t)

    def _python(self, flags: int, t: float) -> int:
        rc = 0
        flags &= ~TRACKING
        if flags & ESTIMATE and self.estimator() < 0:
            rc |= ESTIMATOR_FAILED
        if flags & LAW:
            self.trajectory.sample_into(t, self.ref)
            r = self.law()
            if r == 1 and all(map(math.isfinite, self.p_law.tolist())):
                np.copyto(self.commanded, self.p_law)
                rc |= COMMITTED
                flags |= TRACKING
            elif r < 0:
                rc |= LAW_FAILED
        self.worst[0] = self._tail(flags)
        return rc

    def _tail(self, flags: int) -> float:
        tip_body, x_w, ref, R_wb, p_wb, xd_w, measured, commanded = self.arrays
        if flags & TIP:
            np.copyto(x_w, tip_body)
            if flags & RUNNING:
                np.matmul(R_wb, ref, out=xd_w)
                xd_w += p_wb
            else:
                xd_w[:] = math.nan
        if not flags & TRACKING or not commanded.size:
            return 0.0
        d = self._err
        np.subtract(measured, commanded, out=d)
        np.abs(d, out=d)
        return float(d.max())
