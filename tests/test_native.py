"""The compiled hot-path pieces: in-place calls of compiled functions with their commit
(softarmd/model/native.py) and the cycle's tail (softarmd/daemon/cycle_tail.py) say exactly
what their interpreter-level twins say, and the loop's compiled calls read its own buffers."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from softarmd.daemon import cycle_tail
from softarmd.daemon.cycle_tail import RUNNING, TIP, TRACKING, CycleTail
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
    first = codegen.compile_source("cycle_tail", cycle_tail._SOURCE)
    assert first is not None and first.exists() and first.parent == tmp_path

    def no_build(*_a, **_k):
        raise AssertionError("rebuilt")

    monkeypatch.setattr(codegen.subprocess, "run", no_build)
    assert codegen.compile_source("cycle_tail", cycle_tail._SOURCE) == first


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
    assert sources == ["daemon/cycle_tail.c", "model/inplace_call.c"]
    for src in sources:
        assert any(fnmatch.fnmatch(src, pat) for pat in patterns), src


# -- the cycle's tail ------------------------------------------------------------------------

def _tail(python: bool, monkeypatch, n: int = 6):
    arrays = dict(tip_body=np.zeros(3), x_w=np.zeros(3), ref=np.zeros(9), R_wb=np.zeros((3, 3)),
                  p_wb=np.zeros(3), xd_w=np.zeros(3), measured=np.zeros(n),
                  commanded=np.zeros(n))
    if python:
        monkeypatch.setattr(cycle_tail, "_compiled", lambda: None)
    return CycleTail(**arrays), arrays


vec = lambda n: hnp.arrays(np.float64, n, elements=finite_or_not)  # noqa: E731


@needs_cc
@settings(max_examples=200, deadline=None)
@given(tip=vec(3), ref=hnp.arrays(np.float64, 9, elements=st.floats(-10, 10)),
       R=hnp.arrays(np.float64, (3, 3), elements=st.floats(-1, 1)),
       p=hnp.arrays(np.float64, 3, elements=st.floats(-5, 5)),
       meas=vec(6), cmd=hnp.arrays(np.float64, 6, elements=st.floats(0, 1.2)),
       flags=st.integers(0, 7))
def test_the_compiled_tail_says_what_numpy_says(tip, ref, R, p, meas, cmd, flags) -> None:
    with pytest.MonkeyPatch.context() as mp:
        c, ca_ = _tail(False, mp)
        py, pa = _tail(True, mp)
    assert c.compiled and not py.compiled
    for a in (ca_, pa):
        a["tip_body"][:], a["ref"][:], a["R_wb"][:], a["p_wb"][:] = tip, ref, R, p
        a["measured"][:], a["commanded"][:] = meas, cmd
        a["x_w"][:] = a["xd_w"][:] = -1.0
    w1, w2 = c(flags), py(flags)
    assert (math.isnan(w1) and math.isnan(w2)) or w1 == w2
    np.testing.assert_array_equal(ca_["x_w"], pa["x_w"])
    np.testing.assert_allclose(ca_["xd_w"], pa["xd_w"], rtol=1e-12, atol=1e-12)
    if flags & TRACKING:
        assert math.isnan(w1) == bool(np.isnan(meas).any())
    if flags & TIP and not flags & RUNNING:
        assert np.isnan(ca_["xd_w"]).all()
    if not flags & TIP:
        assert ca_["x_w"].tolist() == [-1.0] * 3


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
        x_w, xd_w = loop._tail.arrays[1], loop._tail.arrays[5]
        assert x_w is loop.x_w and xd_w is loop.xd_w
        assert np.shares_memory(loop._tail.arrays[0], stage["body_position"])
    finally:
        valves.close()
        seg.unlink()
