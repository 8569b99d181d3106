"""What a cycle computes after its setpoints went out: the measured and desired tip in the
world frame (recorded every cycle), and the worst chamber's pressure-tracking error.

Compiled (cycle_tail.c, one foreign call) where a C compiler exists; the same arithmetic in
numpy otherwise. The arrays are bound once: the loop's own buffers.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np

from softarmd.model.codegen import c_function
from softarmd.model.native import buffer_address

TIP, RUNNING, TRACKING = 1, 2, 4  # cycle_tail.c
_SOURCE = Path(__file__).with_name("cycle_tail.c")
_p = ctypes.c_void_p


class _Tail(ctypes.Structure):
    _fields_ = [("tip_body", _p), ("x_w", _p), ("ref", _p), ("R_wb", _p), ("p_wb", _p),
                ("xd_w", _p), ("measured", _p), ("commanded", _p), ("n", ctypes.c_longlong)]


def _compiled():
    """softarm_cycle_tail (None without a C compiler)."""
    return c_function("cycle_tail", _SOURCE, "softarm_cycle_tail",
                      (ctypes.c_void_p, ctypes.c_int), ctypes.c_double)


class CycleTail:
    """`tail(flags)`: with TIP, x_w <- the tip body and xd_w <- R_wb x_d + p_wb (RUNNING) or
    NaN; with TRACKING, returns max |measured - commanded| (NaN if any is NaN), else 0."""

    def __init__(self, *, tip_body: np.ndarray, x_w: np.ndarray, ref: np.ndarray,
                 R_wb: np.ndarray, p_wb: np.ndarray, xd_w: np.ndarray, measured: np.ndarray,
                 commanded: np.ndarray) -> None:
        n = commanded.size
        self.arrays = (tip_body, x_w, ref[:3], R_wb, p_wb, xd_w, measured, commanded)
        sizes = (3, 3, 3, 9, 3, 3, n, n)
        names = ("tip_body", "x_w", "ref", "R_wb", "p_wb", "xd_w", "measured", "commanded")
        addresses = [buffer_address(a, k, what, order="C")  # R_wb: row-major
                     for a, k, what in zip(self.arrays, sizes, names, strict=True)]
        self._err = np.zeros(n)
        fn = _compiled()
        self.compiled = fn is not None
        if fn is not None:
            self._tail = _Tail(*addresses, n)
            self._ptr = ctypes.addressof(self._tail)
            self._fn = fn

    def __call__(self, flags: int) -> float:
        if self.compiled:
            return self._fn(self._ptr, flags)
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
