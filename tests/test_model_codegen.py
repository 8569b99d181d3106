"""The compiled-code cache: built once, loaded afterwards, rebuilt when the model changes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_model_kinematics import arm

from softarmd.model import ArmModel, ArmParams, codegen
from softarmd.model.codegen import CompiledLibrary, FastCall


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "codegen"
    monkeypatch.setenv("SOFTARM_CACHE_DIR", str(d))
    if codegen.compiler() is None:
        pytest.skip("no C compiler: the model runs interpreted and nothing is cached")
    return d


def test_second_construction_loads_the_library_without_building(
        cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = ArmModel(arm(1))
    assert first.library.compiled
    assert first.library.path.parent == cache
    assert first.library.path.exists()
    libs = sorted(cache.glob("*.so"))
    assert libs == [first.library.path]

    def no_build(*_args: object) -> None:
        raise AssertionError("the cached library was rebuilt")

    monkeypatch.setattr(CompiledLibrary, "_compile", no_build)
    monkeypatch.setattr(ArmModel, "_build_functions", no_build)
    second = ArmModel(arm(1))
    assert second.library.key == first.library.key
    assert second.library.compiled
    q = np.array([0.4, 0.7])
    np.testing.assert_array_equal(second.mass_matrix(q), first.mass_matrix(q))
    assert sorted(cache.glob("*.so")) == libs  # nothing new written


def test_changed_parameters_or_options_give_a_new_key(cache: Path) -> None:
    base = ArmModel(arm(1))
    stiffer = ArmModel(arm(1).scaled(stiffness=1.01))
    tip = ArmModel(arm(1), "tip")
    keys = {base.library.key, stiffer.library.key, tip.library.key}
    assert len(keys) == 3
    assert len(list(cache.glob("*.so"))) == 3
    q = np.array([0.2, 0.5])
    assert stiffer.elastic(q)[1] == pytest.approx(1.01 * base.elastic(q)[1])
    # The key is a pure function of the description: same arm, same key.
    assert codegen.content_hash("x") == codegen.content_hash("x") != codegen.content_hash("y")


def test_payload_changes_the_key(cache: Path) -> None:
    a = ArmModel(ArmParams.paper(0.0))
    b = ArmModel(ArmParams.paper(0.012))
    assert a.library.key != b.library.key
    q = np.array([0.1, 0.6, 0.3, 0.4])
    assert b.mass_matrix(q)[1, 1] > a.mass_matrix(q)[1, 1]


def test_a_failed_compile_says_why_and_leaves_no_library(
        cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    with pytest.raises(RuntimeError, match="compiling generated code failed"):
        ArmModel(arm(1).scaled(mass=1.5))
    assert list(cache.glob("*.so")) == []


def test_fast_call_rejects_wrong_buffers() -> None:
    m = ArmModel(arm(1))
    fn = m.library["dyn"]
    good = [np.zeros(2), np.zeros(2)]
    outs = [np.zeros((2, 2), order="F"), np.zeros((2, 2), order="F"),
            np.zeros((2, 2), order="F"), np.zeros(2), np.zeros(2), np.zeros((2, 3), order="F")]
    FastCall(fn, good, outs)  # accepted
    with pytest.raises(ValueError, match="input q: needs 2 float64"):
        FastCall(fn, [np.zeros(3), np.zeros(2)], outs)
    with pytest.raises(ValueError, match="float64"):
        FastCall(fn, [np.zeros(2, dtype=np.float32), np.zeros(2)], outs)
    with pytest.raises(ValueError, match="output A: needs 6 float64"):
        FastCall(fn, good, [*outs[:5], np.zeros((2, 2), order="F")])
    with pytest.raises(ValueError, match="column-major"):
        FastCall(fn, good, [np.zeros((2, 2)).T.copy(order="C"), *outs[1:]])
