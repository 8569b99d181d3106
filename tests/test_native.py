"""The compiled hot-path pieces: in-place calls of compiled functions with their commit
(softarmd/model/native.py) and the cycle's compiled step (softarmd/daemon/cycle_step.py) say exactly
what their interpreter-level twins say, and the loop's compiled calls read its own buffers."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from softarmd.daemon import cycle_step
from softarmd.daemon.cycle_step import (
    COMMITTED,
    ESTIMATE,
    LAW,
    RUNNING,
    TIP,
    TRACKING,
    CycleStep,
)
from softarmd.model import codegen, native
from softarmd.model.codegen import CompiledLibrary
from softarmd.model.native import InPlaceCall

needs_cc = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")


def _step_function() -> ca.Function:
    """state' = state + u; out = 2 u; flag = u[0] (the step is valid when u[0] > 0.5)."""
    u, state = ca.SX.sym("u", 3), ca.SX.sym("state", 3)
    return ca.Function("step", [u, state], [state + u, 2 * u, u[0]],
                       ["u", "state"], ["state_next", "out", "flag"])


@pytest.fixture(scope="module")
def library(tmp_path_factory) -> CompiledLibrary:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SOFTARM_CACHE_DIR", str(tmp_path_factory.mktemp("codegen")))
        yield CompiledLibrary("native_test", "native_test|1", lambda: [_step_function()])


def _call(library, *, python: bool, monkeypatch=None):
    u, state, nxt, out, flag = (np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                                np.zeros(1))
    if python:
        monkeypatch.setattr(native, "_call_helper", lambda: None)
    call = InPlaceCall(library, "step", [u, state], [nxt, out, flag],
                       commit=[(nxt, state)], valid=(flag, 0), finite=out)
    return call, u, state, out


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@needs_cc
@settings(max_examples=150, deadline=None)
@given(steps=st.lists(st.lists(finite_or_not, min_size=3, max_size=3), min_size=1,
                      max_size=5))
def test_native_and_python_calls_commit_the_same_steps(library, steps) -> None:
    with pytest.MonkeyPatch.context() as mp:
        nat, u1, s1, o1 = _call(library, python=False)
        py, u2, s2, o2 = _call(library, python=True, monkeypatch=mp)
    assert nat.native and not py.native
    for values in steps:
        u1[:] = u2[:] = values
        rc1, rc2 = nat(), py()
        assert rc1 == rc2
        valid = values[0] > 0.5 and all(math.isfinite(2 * v) for v in values)
        assert rc1 == (1 if valid else 0)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(s1, s2)


@needs_cc
def test_an_invalid_step_leaves_the_state_as_it_was(library) -> None:
    call, u, state, out = _call(library, python=False)
    u[:] = [1.0, 2.0, 3.0]
    assert call() == 1
    np.testing.assert_array_equal(state, [1.0, 2.0, 3.0])
    u[:] = [1.0, math.inf, 0.0]  # out not finite
    assert call() == 0
    np.testing.assert_array_equal(state, [1.0, 2.0, 3.0])
    u[:] = [0.0, 1.0, 1.0]  # flag not set
    assert call() == 0
    np.testing.assert_array_equal(state, [1.0, 2.0, 3.0])
    assert out.tolist() == [0.0, 2.0, 2.0]  # the outputs of the call itself are there


@needs_cc
def test_a_rebound_input_is_read_in_place_and_no_copy_can_stand_in(library) -> None:
    call, u, state, out = _call(library, python=False)
    mine = np.array([1.0, 5.0, 7.0])
    call.bind_input(0, mine)
    assert call() == 1
    assert out.tolist() == [2.0, 10.0, 14.0]
    strided = np.zeros(6)[::2]
    with pytest.raises(ValueError, match="contiguous"):
        call.bind_input(0, strided)
    with pytest.raises(ValueError, match="float64"):
        call.bind_input(0, np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match="valid"):
        InPlaceCall(library, "step", [u, state], [np.zeros(3), out, np.zeros(1)],
                    valid=(np.zeros(1), 0))


@needs_cc
def test_the_helper_source_is_compiled_once_and_cached(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SOFTARM_CACHE_DIR", str(tmp_path))
    first = codegen.compile_source("cycle_step", cycle_step._SOURCE)
    assert first is not None and first.exists() and first.parent == tmp_path

    def no_build(*_a, **_k):
        raise AssertionError("rebuilt")

    monkeypatch.setattr(codegen.subprocess, "run", no_build)
    assert codegen.compile_source("cycle_step", cycle_step._SOURCE) == first


def test_every_c_source_ships_with_the_package() -> None:
    """The helpers compile at first use, so an installed package must carry their sources."""
    import fnmatch
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    patterns = data["package-data"]["softarmd"]
    sources = sorted(p.relative_to(root / "softarmd").as_posix()
                     for p in (root / "softarmd").rglob("*.c"))
    assert sources == ["daemon/cycle_step.c", "daemon/fast_cycle.c", "model/inplace_call.c"]
    for src in sources:
        assert any(fnmatch.fnmatch(src, pat) for pat in patterns), src


# -- the cycle's compiled step -----------------------------------------------------------------

def _cycle(library, python: bool, mp: pytest.MonkeyPatch, n: int = 3):
    """A cycle step on stand-ins: the "estimator" and the "law" are the step function above,
    the law reading the sampled reference's first three values (out = 2 x_d: its pressures,
    valid when x_d[0] > 0.5)."""
    est, est_u, est_state, _ = _call(library, python=python, monkeypatch=mp)
    law, _, law_state, p_law = _call(library, python=python, monkeypatch=mp)
    a = dict(ref=np.zeros(9), tip_body=np.zeros(3), x_w=np.zeros(3), R_wb=np.zeros((3, 3)),
             p_wb=np.zeros(3), xd_w=np.zeros(3), measured=np.zeros(n), commanded=np.zeros(n))
    law.bind_input(0, a["ref"][:3])
    if python:
        mp.setattr(cycle_step, "_compiled", lambda: None)
    step = CycleStep(estimator=est, laws={"law": law}, p_law=p_law, **a)
    step.select("law")
    return step, dict(a, est_u=est_u, est_state=est_state, law_state=law_state, p_law=p_law)


vec = lambda n: hnp.arrays(np.float64, n, elements=finite_or_not)  # noqa: E731


def _doubled_finite(x: np.ndarray) -> bool:
    """The stand-ins' finiteness rule (out = 2 u), without numpy's overflow warning."""
    return all(math.isfinite(2.0 * v) for v in x.tolist())


def _same(x: np.ndarray, y: np.ndarray) -> None:
    np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, equal_nan=True)


@needs_cc
@settings(max_examples=300, deadline=None)
@given(tip=vec(3), R=hnp.arrays(np.float64, (3, 3), elements=st.floats(-1, 1)),
       p=hnp.arrays(np.float64, 3, elements=st.floats(-5, 5)), meas=vec(3),
       table=hnp.arrays(np.float64, st.tuples(st.integers(1, 6), st.just(9)),
                        elements=st.one_of(st.floats(-2, 2), finite_or_not)),
       dt=st.floats(1e-3, 1.0), t=st.floats(-1.0, 10.0), est_u=vec(3),
       flags=st.integers(0, 31))
def test_the_compiled_cycle_step_says_what_its_python_twin_says(
        library, tip, R, p, meas, table, dt, t, est_u, flags) -> None:
    from softarmd.trajectory import Trajectory

    with pytest.MonkeyPatch.context() as mp:
        c, ca_ = _cycle(library, False, mp)
        py, pa = _cycle(library, True, mp)
    assert c.compiled and not py.compiled
    for step, a in ((c, ca_), (py, pa)):
        a["tip_body"][:], a["R_wb"][:], a["p_wb"][:], a["measured"][:] = tip, R, p, meas
        a["est_u"][:] = est_u
        a["x_w"][:] = a["xd_w"][:] = a["commanded"][:] = -1.0
        step.set_trajectory(Trajectory.from_table("t", dt, table.copy(), 0.0, "base"))
    rc1, rc2 = c(flags, t), py(flags, t)
    assert rc1 == rc2
    w1, w2 = c.worst[0], py.worst[0]
    assert (math.isnan(w1) and math.isnan(w2)) or w1 == w2
    for name in ("x_w", "xd_w", "ref", "commanded", "est_state", "law_state", "p_law"):
        _same(ca_[name], pa[name])
    row = table[Trajectory.from_table("t", dt, table, 0.0).index(t)]
    committed = bool(flags & LAW) and row[0] > 0.5 and _doubled_finite(row[:3])
    assert bool(rc1 & COMMITTED) == committed
    if committed:  # the law's pressures are commanded, and tracked against the measured
        np.testing.assert_array_equal(ca_["commanded"], 2 * row[:3])
        assert math.isnan(w1) == bool(np.isnan(meas).any())
    else:
        assert ca_["commanded"].tolist() == [-1.0] * 3  # as they were
        assert w1 == 0.0  # TRACKING comes from the commit alone, not from the caller
    if flags & ESTIMATE and est_u[0] > 0.5 and _doubled_finite(est_u):
        np.testing.assert_array_equal(ca_["est_state"], est_u)  # the stand-in's commit rule
    else:
        assert ca_["est_state"].tolist() == [0.0] * 3
    if flags & TIP and not flags & RUNNING:
        assert np.isnan(ca_["xd_w"]).all()
    if not flags & TIP:
        assert ca_["x_w"].tolist() == [-1.0] * 3


@needs_cc
def test_the_cycle_step_refuses_a_law_without_a_trajectory_and_bad_tables(library) -> None:
    from softarmd.trajectory import Trajectory

    with pytest.MonkeyPatch.context() as mp:
        step, _ = _cycle(library, False, mp)
    with pytest.raises(RuntimeError, match="trajectory"):
        step(LAW | TIP, 0.0)
    with pytest.raises(ValueError, match="trajectory table"):
        step.set_trajectory(Trajectory.from_table("t", 0.01, np.zeros((4, 8)), 0.0))
    with pytest.raises(ValueError, match="contiguous"):
        step.set_trajectory(Trajectory.from_table("t", 0.01, np.zeros((4, 18))[:, ::2], 0.0))
    assert step(TRACKING | TIP, 0.0) == 0 and step.worst[0] == 0.0  # the caller's TRACKING


# -- the loop's compiled calls read its own buffers -------------------------------------------

def test_the_loops_compiled_calls_read_and_write_its_buffers_in_place() -> None:
    from sim_bus.experiments.sim_loop import Scenario, SimLoop, scenario_config
    from sim_bus.plant import make_plant, true_params
    from softarmd.trajectory import circle

    cfg = scenario_config(Scenario(circle("low")))
    sim = SimLoop(cfg, make_plant("pcc", true_params(0.0, cfg.arm.params())))
    lp = sim.loop
    for call in lp.controller._calls.values():
        assert call.inputs[0] is lp.q and call.inputs[1] is lp.dq and call.inputs[3] is lp.tip
    assert lp.controller._calls["ac_task"].inputs[2] is lp.ref
    assert lp.estimator._bound == (lp.q, lp.dq, lp.tip)
    sim.start()
    assert sim.arm().ok
    q_before = lp.q.copy()
    assert sim.run(circle("low")).ok
    sim.cycles(50)
    assert not np.array_equal(lp.q, q_before)  # the estimator wrote the loop's q
    assert lp.state.name == "RUNNING"
    np.testing.assert_allclose(lp.xd_w, lp.R_wb @ lp.ref[:3] + lp.p_wb, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(lp.x_w, lp.mocap.pos[-1])


def test_the_cores_staging_record_is_what_the_compiled_calls_read_and_write() -> None:
    """The core's q, dq, x_w and xd_w move into its staging record: the calls follow them."""
    import can

    from softarmd.daemon.config import DaemonConfig
    from softarmd.daemon.core import CoreLoop, CoreShape, build_layout, build_parts
    from softarmd.daemon.shm import Segment
    from softarmd.recording.layout import blank_record

    cfg = DaemonConfig.default()
    bus = can.Bus(interface="virtual", channel="native-core")
    controller, estimator, valves = build_parts(cfg, bus)
    shape = CoreShape(controller.n, controller.n_chambers, controller.r, 64, 16)
    seg = Segment(build_layout(shape))
    try:
        loop = CoreLoop(cfg, views=seg.v, valves=valves, controller=controller,
                        estimator=estimator, blank=blank_record(shape.cycle_layout())[()],
                        ppid=None)
        stage = loop._stage
        assert np.shares_memory(loop.q, stage["q"]) and np.shares_memory(loop.x_w, stage["x"])
        for call in controller._calls.values():
            assert call.inputs[0] is loop.q and call.inputs[1] is loop.dq
        assert estimator._bound[0] is loop.q
        x_w, xd_w = loop._step.arrays[1], loop._step.arrays[5]
        assert x_w is loop.x_w and xd_w is loop.xd_w
        assert np.shares_memory(loop._step.arrays[0], stage["body_position"])
        assert loop._step.estimator is estimator.call  # the one bound to the record
        assert loop._step.compiled
    finally:
        valves.close()
        seg.unlink()
