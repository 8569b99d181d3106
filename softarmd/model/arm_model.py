"""`ArmModel`: the compiled dynamics of one arm with a numpy interface; `ArmData`: a workspace.

Pinocchio's model/data split: the model (parameters, coefficient layout, compiled functions) is
immutable after construction and shared by every user, in any thread; each user that evaluates
the per-cycle dynamics owns an `ArmData` from `model.create_data()`, whose `update(q, dq)` fills
its preallocated M, C, D, g, k, A in one compiled call without allocating. A second thread
needs a second data object, never a second model. The model's analysis methods
(`mass_matrix(q)` ...) allocate their results and share nothing: for analysis and tests, not
for the control loop.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from softarmd.model.codegen import CompiledLibrary, FastCall
from softarmd.model.dynamics import ArmExpressions
from softarmd.model.params import ArmParams, CoefficientLayout


def _dense(x: ca.SX) -> ca.SX:
    return ca.densify(x)


class ArmModel:
    """Compiled PCC dynamics. q = (phi_1, theta_1, ..., phi_n, theta_n) for coords="pcc"."""

    def __init__(self, params: ArmParams, mass_at: str = "centroid", *, coords: str = "pcc",
                 payload_columns: bool = False) -> None:
        self.params = params
        self.mass_at = mass_at
        self.coords = coords
        self.n = params.n
        self.nq = 2 * params.n
        self.n_chambers = params.n_chambers
        self.layout = CoefficientLayout.build(params.n, payload_columns)
        self.r = self.layout.size
        self._desc = f"arm|{params.key()}|{mass_at}|{coords}|{payload_columns}"
        self._tag = f"arm{self.n}{mass_at[0]}{coords}"
        # The per-cycle dynamics and the kinematics are built now; the regressor (the largest
        # code, ~60 % of the compile time at n = 8, and not needed by update()) on first use.
        self.library = CompiledLibrary(self._tag, self._desc, self._build_functions)
        self._regressor_library: CompiledLibrary | None = None
        # The model's own workspace, for a single user's `model.update()` and `model.M` ...
        # (scripts, tests); any further user takes its own from create_data().
        self.data = self.create_data()
        d = self.data
        self.M, self.C, self.D, self.g, self.k, self.A = d.M, d.C, d.D, d.g, d.k, d.A

    def create_data(self) -> ArmData:
        """A new workspace for `ArmData.update` (Pinocchio's `model.createData()`)."""
        return ArmData(self)

    def _expressions(self) -> ArmExpressions:
        return ArmExpressions.build(self.params, self.coords, self.mass_at)

    def _build_functions(self) -> list[ca.Function]:
        ex = self._expressions()
        q, dq = ex.q, ex.dq
        dyn = ex.dynamics()
        outs = [_dense(dyn[k]) for k in ("M", "C", "D", "g", "k", "A")]
        J = ex.tip_jacobian()
        return [
            ca.Function("dyn", [q, dq], outs, ["q", "dq"], ["M", "C", "D", "g", "k", "A"]),
            ca.Function("kin", [q], [_dense(ex.frames()), _dense(ex.tip()), _dense(J)],
                        ["q"], ["frames", "x", "J"]),
        ]

    def _build_regressor(self) -> list[ca.Function]:
        ex = self._expressions()
        dq_r = ca.SX.sym("dq_r", self.nq)
        ddq_r = ca.SX.sym("ddq_r", self.nq)
        return [ca.Function("regressor", [ex.q, ex.dq, dq_r, ddq_r],
                            [_dense(ex.regressor(dq_r, ddq_r, self.layout))],
                            ["q", "dq", "dq_r", "ddq_r"], ["Y"])]

    @property
    def regressor_function(self) -> ca.Function:
        """Y(q, dq, dq_r, ddq_r) as a CasADi function (compiled on first use, then cached)."""
        if self._regressor_library is None:
            self._regressor_library = CompiledLibrary(self._tag + "y", self._desc + "|Y",
                                                      self._build_regressor)
        return self._regressor_library["regressor"]

    # -- the per-cycle path -------------------------------------------------------------------
    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """`self.data.update(q, dq)`: fills the model's own M, C, D, g, k, A; no allocation."""
        self.data.update(q, dq)

    # -- analysis interface (allocates) ---------------------------------------------------------
    def _vec(self, x: np.ndarray, name: str, size: int | None = None) -> np.ndarray:
        a = np.asarray(x, dtype=float).reshape(-1)
        size = self.nq if size is None else size
        if a.size != size:
            raise ValueError(f"{name}: expected {size} values, got {a.size}")
        return a

    def _dyn(self, q: np.ndarray, dq: np.ndarray | None = None) -> list[np.ndarray]:
        dq = np.zeros(self.nq) if dq is None else self._vec(dq, "dq")
        return [np.asarray(v) for v in self.library["dyn"](self._vec(q, "q"), dq)]

    def frames(self, q: np.ndarray) -> np.ndarray:
        F = np.asarray(self.library["kin"](self._vec(q, "q"))[0])
        return F.reshape(4, self.n + 1, 4).transpose(1, 0, 2).copy()

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(self.library["kin"](self._vec(q, "q"))[1]).reshape(3)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(self.library["kin"](self._vec(q, "q"))[2])

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return self._dyn(q)[0]

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        return self._dyn(q, dq)[1]

    def damping(self, q: np.ndarray) -> np.ndarray:
        return self._dyn(q)[2]

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return self._dyn(q)[3].reshape(-1)

    def elastic(self, q: np.ndarray) -> np.ndarray:
        return self._dyn(q)[4].reshape(-1)

    def actuation(self, q: np.ndarray) -> np.ndarray:
        return self._dyn(q)[5]

    def regressor(self, q: np.ndarray, dq: np.ndarray, dq_r: np.ndarray,
                  ddq_r: np.ndarray) -> np.ndarray:
        return np.asarray(self.regressor_function(
            self._vec(q, "q"), self._vec(dq, "dq"), self._vec(dq_r, "dq_r"),
            self._vec(ddq_r, "ddq_r")))

    def coefficients(self) -> np.ndarray:
        """The coefficient vector `a` of this model's parameters (paper eq. 11 order for n=2)."""
        return self.layout.values(self.params)

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, p_bar: np.ndarray,
                         tau_ext: np.ndarray | None = None) -> np.ndarray:
        """q'' = M^-1 (A p + tau_ext - C q' - D q' - g - k) (allocates; for analysis)."""
        M, C, D, g, k, A = self._dyn(q, dq)
        rhs = A @ np.asarray(p_bar, float) - (C + D) @ np.asarray(dq, float) - g.ravel() - k.ravel()
        if tau_ext is not None:
            rhs = rhs + tau_ext
        return np.linalg.solve(M, rhs)


class ArmData:
    """One user's workspace for an `ArmModel`'s per-cycle dynamics (Pinocchio's Data).

    M, C, D, g, k, A are column-major so the compiled call writes straight into them; they are
    the same arrays for the workspace's life. Not to be shared between threads.
    """

    __slots__ = ("A", "C", "D", "M", "_call", "_dq", "_q", "g", "k")

    def __init__(self, model: ArmModel) -> None:
        nq, nc = model.nq, model.n_chambers
        self._q = np.zeros(nq)
        self._dq = np.zeros(nq)
        self.M = np.zeros((nq, nq), order="F")
        self.C = np.zeros((nq, nq), order="F")
        self.D = np.zeros((nq, nq), order="F")
        self.g = np.zeros(nq)
        self.k = np.zeros(nq)
        self.A = np.zeros((nq, nc), order="F")
        self._call = FastCall(model.library["dyn"], [self._q, self._dq],
                              [self.M, self.C, self.D, self.g, self.k, self.A])

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Fill M, C, D, g, k, A for (q, dq) in one compiled call; no allocation."""
        self._q[:] = q
        self._dq[:] = dq
        self._call()
