"""Compiled CasADi functions evaluated in place from C, with a commit of their new state.

The real-time loop's compiled calls (the estimator's filters, the control laws) each produce a
next state that becomes the state only when the step is valid. `InPlaceCall` binds numpy
buffers to one function of a compiled library once; each call then evaluates it, tests the
step's validity flag and the finiteness of chosen outputs, and copies the next state over the
state, all in one foreign call (inplace_call.c). The same work at interpreter level (a
`FastCall` and a few array copies and tests) costs several times as much after a sleep
between calls, as the loop makes them (`python benchmarks/bench_hot_path.py`,
docs/realtime.md).

Where there is no C compiler, or the library runs interpreted, the same steps run through
`FastCall` in Python: same results.
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from softarmd.model.codegen import CompiledLibrary, FastCall, c_function

_SOURCE = Path(__file__).with_name("inplace_call.c")
MAX_COPIES = 8  # inplace_call.c
_c_ll = ctypes.c_longlong


class _Copy(ctypes.Structure):
    _fields_ = [("src", ctypes.c_void_p), ("dst", ctypes.c_void_p), ("n", _c_ll)]


class _Call(ctypes.Structure):
    _fields_ = [("fn", ctypes.c_void_p), ("arg", ctypes.c_void_p), ("res", ctypes.c_void_p),
                ("iw", ctypes.c_void_p), ("w", ctypes.c_void_p), ("mem", _c_ll),
                ("valid", ctypes.c_void_p), ("finite", ctypes.c_void_p), ("n_finite", _c_ll),
                ("n_copies", _c_ll), ("copies", _Copy * MAX_COPIES)]


def _call_helper():
    """softarm_inplace_call (None without a C compiler)."""
    return c_function("inplace_call", _SOURCE, "softarm_inplace_call", (ctypes.c_void_p,),
                      ctypes.c_int)


def call_helper_address() -> int | None:
    """The address of softarm_inplace_call, for C code that makes such calls itself (the
    loop's cycle step); None without a C compiler."""
    helper = _call_helper()
    return None if helper is None else ctypes.cast(helper, ctypes.c_void_p).value


def buffer_address(arr: np.ndarray, size: int, what: str, order: str = "F") -> int:
    """The address of `size` float64 that C code reads or writes in place: the array must be
    that memory itself (no copy can stand in), in `order` if 2-D (CasADi's: column-major)."""
    if not isinstance(arr, np.ndarray) or arr.dtype != np.float64 or arr.size != size:
        raise ValueError(f"{what}: needs {size} float64 in an ndarray, got "
                         f"{getattr(arr, 'dtype', type(arr).__name__)} x "
                         f"{getattr(arr, 'size', '?')}")
    major = arr.flags.f_contiguous if order == "F" else arr.flags.c_contiguous
    if not (major or (arr.ndim <= 1 and arr.flags.c_contiguous)):
        kind = "column-major" if order == "F" else "row-major"
        raise ValueError(f"{what}: must be contiguous ({kind} if 2-D)")
    if not arr.flags.aligned:
        raise ValueError(f"{what}: must be aligned to 8 bytes")
    return arr.ctypes.data


class InPlaceCall:
    """`fn(inputs) -> outputs`, then `dst <- src` for each commit pair when the step is valid:
    `valid` = (array, index) whose element must be > 0.5 (None: always), and every element of
    `finite` (an output) finite. `__call__` returns 1 (committed), 0 (not valid, nothing
    committed) or -1 (the function failed)."""

    def __init__(self, library: CompiledLibrary, name: str, inputs: Sequence[np.ndarray],
                 outputs: Sequence[np.ndarray], *,
                 commit: Sequence[tuple[np.ndarray, np.ndarray]] = (),
                 valid: tuple[np.ndarray, int] | None = None,
                 finite: np.ndarray | None = None) -> None:
        fn = library[name]
        if len(commit) > MAX_COPIES:
            raise ValueError(f"commit: at most {MAX_COPIES} pairs")
        self.inputs, self.outputs = list(inputs), list(outputs)
        self.commit = list(commit)
        self.valid, self.finite = valid, finite
        self._sizes_in = [fn.size_in(i)[0] * fn.size_in(i)[1] for i in range(fn.n_in())]
        self._sizes_out = [fn.size_out(i)[0] * fn.size_out(i)[1] for i in range(fn.n_out())]
        helper = _call_helper() if library.compiled else None
        self.native = helper is not None
        if not self.native:
            self._fast = FastCall(fn, self.inputs, self.outputs)
            return
        lib = ctypes.CDLL(str(library.path))
        sz = [_c_ll() for _ in range(4)]
        if getattr(lib, f"{name}_work")(*[ctypes.byref(x) for x in sz]) != 0:
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (x.value for x in sz)
        self._arg = (ctypes.c_void_p * max(1, n_arg))()
        self._res = (ctypes.c_void_p * max(1, n_res))()
        self._iw = np.zeros(max(1, n_iw), dtype=np.int64)
        self._w = np.zeros(max(1, n_w))
        getattr(lib, f"{name}_incref")()
        mem = getattr(lib, f"{name}_checkout")()
        self._lib = lib  # keeps the library mapped for as long as the pointers are used
        c = self._c = _Call()
        c.fn = ctypes.cast(getattr(lib, name), ctypes.c_void_p).value
        c.arg, c.res = ctypes.addressof(self._arg), ctypes.addressof(self._res)
        c.iw, c.w, c.mem = self._iw.ctypes.data, self._w.ctypes.data, mem
        for i, arr in enumerate(self.inputs):
            self.bind_input(i, arr)
        for i, arr in enumerate(self.outputs):
            self._res[i] = buffer_address(arr, self._sizes_out[i], f"{name} output {i}")
        if valid is not None:
            arr, k = valid
            if not any(arr is o for o in self.outputs) or not 0 <= k < arr.size:
                raise ValueError("valid: must be an element of one of the outputs")
            c.valid = arr.ctypes.data + 8 * k
        if finite is not None:
            c.finite = buffer_address(finite, finite.size, f"{name} finite")
            c.n_finite = finite.size
        for k, (src, dst) in enumerate(self.commit):
            c.copies[k] = _Copy(buffer_address(src, src.size, f"{name} commit source {k}"),
                                buffer_address(dst, src.size, f"{name} commit target {k}"),
                                src.size)
        c.n_copies = len(self.commit)
        self._ptr = ctypes.addressof(c)
        self._helper = helper

    @property
    def address(self) -> int:
        """The address of this call's `softarm_call` (native calls only)."""
        if not self.native:
            raise RuntimeError("not a native call: no softarm_call to pass to C")
        return self._ptr

    def bind_input(self, i: int, arr: np.ndarray) -> None:
        """Read input i from `arr` from now on (kept referenced while bound)."""
        if self.native:
            self._arg[i] = buffer_address(arr, self._sizes_in[i], f"input {i}")
        else:
            self._fast = FastCall(self._fast.fn, [*self.inputs[:i], arr, *self.inputs[i + 1:]],
                                  self.outputs)
        self.inputs[i] = arr

    def __call__(self) -> int:
        if self.native:
            return self._helper(self._ptr)
        self._fast()
        if self.valid is not None and not self.valid[0].flat[self.valid[1]] > 0.5:
            return 0
        if self.finite is not None and not np.isfinite(self.finite).all():
            return 0
        for src, dst in self.commit:
            np.copyto(dst, src)
        return 1
