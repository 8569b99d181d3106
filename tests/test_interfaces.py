"""Every valve bus and mocap source the loop runs on implements the declared interface
(drivers.interfaces): each member present, each method taking the declared arguments."""

from __future__ import annotations

import inspect

import can
import numpy as np
import pytest
from test_daemon_core_shm import NB, _mocap_segment
from test_daemon_rig import FakeMocap, unique_channel
from test_mocap_subscriber import FakeSession

from drivers.interfaces import MocapSource, ValveBus
from drivers.valve_driver import ValveBusConfig, ValveDriver
from sim_bus.experiments.sim_devices import SimMocap, SimValves
from sim_bus.plant import MocapConfig, MocapModel
from softarmd.daemon.core import ShmMocapSource
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import MocapSubscriber


def _methods(proto: type) -> dict[str, inspect.Signature]:
    return {name: inspect.signature(m) for name, m in vars(proto).items()
            if inspect.isfunction(m) and not name.startswith("_")}


def assert_implements(obj: object, proto: type) -> None:
    assert isinstance(obj, proto), f"{type(obj).__name__} lacks a member of {proto.__name__}"
    for name, declared in _methods(proto).items():
        got = inspect.signature(getattr(obj, name)).parameters
        for p in list(declared.parameters.values())[1:]:  # past self
            assert p.name in got, f"{type(obj).__name__}.{name} takes no {p.name}"
            assert got[p.name].kind == p.kind, f"{type(obj).__name__}.{name}({p.name})"
        extra = [q for q in got.values() if q.name not in declared.parameters]
        assert all(q.default is not inspect.Parameter.empty for q in extra), name


def test_the_valve_buses_implement_valve_bus() -> None:
    channel = unique_channel("iface")
    bus = can.Bus(interface="virtual", channel=channel)
    with ValveDriver(ValveBusConfig(channel=channel), bus=bus) as driver:
        assert_implements(driver, ValveBus)
    bus.shutdown()
    assert_implements(SimValves(6, period_s=0.002), ValveBus)


@pytest.mark.parametrize("make", ["subscriber", "shm", "sim", "fake"])
def test_the_mocap_sources_implement_mocap_source(make: str) -> None:
    if make == "subscriber":
        assert_implements(MocapSubscriber(FakeSession(), WireKeys()), MocapSource)
    elif make == "shm":
        seg = _mocap_segment()
        try:
            assert_implements(ShmMocapSource(seg.v, NB), MocapSource)
        finally:
            seg.close()
    elif make == "sim":
        model = MocapModel(MocapConfig(), np.eye(3), np.zeros(3))
        assert_implements(SimMocap(model, NB, 0), MocapSource)
    else:
        assert_implements(FakeMocap(NB), MocapSource)


def test_a_missing_state_interface_is_noticed() -> None:
    class Partial:
        measured_bar = np.zeros(6)

        def write(self, pressures_bar: np.ndarray) -> None: ...

    assert not isinstance(Partial(), ValveBus)
