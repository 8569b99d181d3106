"""CasADi functions -> generated C -> shared library, cached by content hash.

The cache key hashes the derivation's own source files, the CasADi version, the compiler
command and a caller-supplied description of the model, so a library is rebuilt exactly when
something that shapes it changes. Libraries live under $XDG_CACHE_HOME/softarm/codegen (or
$SOFTARM_CACHE_DIR) and are written atomically, so concurrent processes can share the cache.
Where no C compiler exists, the CasADi functions are evaluated by CasADi's own virtual machine,
with a warning: same results, about 5-20x slower.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca

_SOURCE_ROOT = Path(__file__).resolve().parents[1]  # softarmd/
# Files whose text shapes the generated code.
_DERIVATION_SOURCES = ("model/pcc.py", "model/dynamics.py", "model/params.py", "model/codegen.py",
                       "control/laws.py", "control/allocation.py", "estimate/configuration.py",
                       "estimate/filter.py", "estimate/estimator.py")
CFLAGS = ("-O2", "-fPIC", "-shared", "-fno-math-errno")


def cache_dir() -> Path:
    override = os.environ.get("SOFTARM_CACHE_DIR")
    if override:
        return Path(override)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "softarm" / "codegen"


def compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _sources_digest() -> bytes:
    h = hashlib.sha256()
    for rel in _DERIVATION_SOURCES:
        path = _SOURCE_ROOT / rel
        if path.exists():
            h.update(path.read_bytes())
    return h.digest()


# Taken once at import: the code this process runs is the code it was loaded with, even if the
# files change on disk later (a newer library would not match this process's signatures).
_SOURCES = _sources_digest()


def content_hash(description: str) -> str:
    h = hashlib.sha256()
    h.update(ca.__version__.encode())
    h.update(" ".join(CFLAGS).encode())
    h.update(description.encode())
    h.update(_SOURCES)
    return h.hexdigest()[:20]


class CompiledLibrary:
    """A set of named CasADi functions, compiled once and loaded from the cache afterwards."""

    def __init__(self, name: str, description: str,
                 build: Callable[[], list[ca.Function]]) -> None:
        self.name = name
        self.key = content_hash(description)
        self.path = cache_dir() / f"{name}-{self.key}.so"
        self.compiled = False
        self.functions: dict[str, ca.Function] = {}
        cc = compiler()
        if cc is None:
            warnings.warn(
                "softarm: no C compiler found (set CC or install gcc); evaluating the model with "
                "CasADi's interpreter instead of compiled code, which is several times slower",
                RuntimeWarning, stacklevel=2)
            self.functions = {f.name(): f for f in build()}
            return
        if not self.path.exists():
            self._compile(cc, build())
        self.functions = {n: ca.external(n, str(self.path)) for n in self._names()}
        self.compiled = True

    def _names(self) -> list[str]:
        names_file = self.path.with_suffix(".names")
        return names_file.read_text().split()

    def _compile(self, cc: str, functions: list[ca.Function]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.path.parent) as tmp:
            cname = f"{self.name}_{self.key}.c"
            gen = ca.CodeGenerator(cname, {"with_header": False, "casadi_real": "double"})
            for f in functions:
                gen.add(f)
            gen.generate(tmp + os.sep)
            so_tmp = _cc(cc, Path(tmp) / cname, Path(tmp), "generated code")
            names_tmp = Path(tmp) / "names"
            names_tmp.write_text(" ".join(f.name() for f in functions))
            os.replace(names_tmp, self.path.with_suffix(".names"))
            os.replace(so_tmp, self.path)  # atomic: readers see the old state or the whole file

    def __getitem__(self, name: str) -> ca.Function:
        return self.functions[name]


def _cc(cc: str, source: Path, tmp: Path, what: str) -> Path:
    """`source` compiled into a shared library in the directory `tmp`; RuntimeError with the
    compiler's message when it fails."""
    so_tmp = tmp / "lib.so"
    cmd = [cc, *CFLAGS, "-o", str(so_tmp), str(source), "-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"compiling {what} failed ({' '.join(cmd)}):\n{res.stderr[-4000:]}")
    return so_tmp


def compile_source(name: str, source: Path) -> Path | None:
    """A hand-written C source of this package as a shared library, cached by its text like the
    generated code; None where no C compiler exists (the caller has a Python path)."""
    cc = compiler()
    if cc is None:
        return None
    text = source.read_bytes()
    h = hashlib.sha256(text)
    h.update(" ".join(CFLAGS).encode())
    h.update(cc.encode())
    path = cache_dir() / f"{name}-{h.hexdigest()[:20]}.so"
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        so_tmp = _cc(cc, source, Path(tmp), source.name)
        os.replace(so_tmp, path)  # atomic, as for the generated libraries
    return path


@functools.cache
def c_function(name: str, source: Path, symbol: str, argtypes: tuple, restype):
    """`symbol` of the hand-written `source` compiled as `name`, as a ctypes function (loaded
    once per process); None where no C compiler exists."""
    path = compile_source(name, source)
    if path is None:
        return None
    fn = getattr(ctypes.CDLL(str(path)), symbol)
    fn.argtypes = list(argtypes)
    fn.restype = restype
    return fn


class FastCall:
    """Zero-allocation evaluation of one CasADi function on preallocated numpy buffers.

    Inputs and outputs are dense float64 arrays in CasADi's column-major order; bind them once,
    then `__call__` runs the function in place (about a microsecond through Function.buffer()).
    """

    def __init__(self, fn: ca.Function, inputs: list, outputs: list) -> None:
        import numpy as np

        self.fn = fn
        self._buf, self._eval = fn.buffer()
        self.inputs, self.outputs = inputs, outputs
        for i, arr in enumerate(inputs):
            self._check(arr, fn.size_in(i), f"input {fn.name_in(i)}", np)
            self._buf.set_arg(i, memoryview(arr.ravel(order="K")))
        for i, arr in enumerate(outputs):
            self._check(arr, fn.size_out(i), f"output {fn.name_out(i)}", np)
            self._buf.set_res(i, memoryview(arr.ravel(order="K")))

    @staticmethod
    def _check(arr, size: tuple[int, int], what: str, np) -> None:
        if arr.dtype != np.float64 or arr.size != size[0] * size[1]:
            raise ValueError(
                f"{what}: needs {size[0] * size[1]} float64, got {arr.dtype} x {arr.size}")
        if not (arr.flags.f_contiguous or arr.ndim <= 1):
            raise ValueError(f"{what}: must be Fortran-ordered (column-major)")

    def __call__(self) -> None:
        self._eval()
