"""A deterministic rig for the control loop, shared by the tests/test_daemon_*.py files.

The loop runs on a fake monotonic clock; the test calls `cycle_once` itself. A `ValveDriver`
and an emulated `ValveNode` sit on two python-can `virtual` buses with one unique channel, and
a third bus on that channel (the spy) decodes every setpoint frame with the DBC, so the tests
see exactly what was put on the wire. The mocap source is a fake with `MocapSubscriber`'s
`read_into` API whose frames the test publishes (wall-clock source stamps, fake-clock receive
stamps). The tests at the bottom check the rig itself.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import can
import numpy as np
import pytest

from drivers import protocol
from drivers.valve_driver import ValveBusConfig, ValveDriver
from sim_bus.valve_node import ValveNode
from softarmd.control import Controller
from softarmd.daemon import ops
from softarmd.daemon.commands import CommandHandler
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.faults import fault_names
from softarmd.daemon.loop import ControlLoop
from softarmd.daemon.states import State
from softarmd.estimate import ConfigurationEstimator
from softarmd.model import ArmModel
from softarmd.model.params import ArmParams
from softarmd.trajectory import Trajectory
from softarmd.wire import commands as wc

MS = 1_000_000
T0_NS = 10**12  # fake monotonic start: far from 0 so "never received" cannot look recent
LIMIT_BAR = 1.2  # the chambers' hard ceiling; nothing on the wire may exceed it
N_CHAMBERS = 6
# Straight hanging arm (world z up): base, tip of segment 1, tip of segment 2.
STRAIGHT_POS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.135], [0.0, 0.0, -0.27]])
LEVEL_BASE_QUAT = np.array([0.0, 1.0, 0.0, 0.0])  # base z axis down (config default)
# A held target away from the straight pose, so the controller commands non-zero pressure.
HOLD_TARGET_WORLD = np.array([0.06, 0.02, -0.25])
REAL_TIME_BOUND_S = 10.0  # bound on any wait for another thread

_DB = protocol.load_database()
_SCALE_BAR = protocol.layout().pressure_scale_bar
_seq = itertools.count()


def unique_channel(tag: str) -> str:
    return f"test-daemon-{tag}-{os.getpid()}-{next(_seq)}"


class FakeClock:
    """Monotonic nanoseconds that move only when told."""

    def __init__(self, start_ns: int = T0_NS) -> None:
        self.now_ns = start_ns

    def __call__(self) -> int:
        return self.now_ns


class FakeMocap:
    """A mocap source: `publish` stores a complete frame, `read_into` copies the latest one."""

    def __init__(self, n_bodies: int = 3, seed: int = 0) -> None:
        self.pos = np.zeros((n_bodies, 3))
        self.quat = np.tile(LEVEL_BASE_QUAT, (n_bodies, 1))
        self.t_ns = np.zeros(n_bodies, dtype=np.int64)
        self.seq = np.full(n_bodies, -1, dtype=np.int64)
        self.rx_mono_ns = np.zeros(n_bodies, dtype=np.int64)
        self.rng = np.random.default_rng(seed)
        self.frames = 0
        self.reads = 0
        self.raise_on_read: BaseException | None = None
        self.on_read: Callable[[], None] | None = None  # e.g. advance a fake clock: slow work

    def publish(self, rx_mono_ns: int, *, pos: np.ndarray | None = None,
                quat: np.ndarray | None = None, noise_m: float = 1e-5) -> None:
        """A new frame stamped now (wall clock, strictly increasing), received at rx_mono_ns.
        `noise_m=0` repeats the positions bit for bit (a frozen tracker)."""
        if pos is None:
            pos = STRAIGHT_POS + (self.rng.normal(0.0, noise_m, STRAIGHT_POS.shape)
                                  if noise_m else 0.0)
        np.copyto(self.pos, pos)
        if quat is not None:
            np.copyto(self.quat, quat)
        self.frames += 1
        self.t_ns[:] = max(time.time_ns(), int(self.t_ns[0]) + 1)
        self.seq[:] = self.frames
        self.rx_mono_ns[:] = rx_mono_ns

    def read_into(self, out_pos: np.ndarray, out_quat: np.ndarray, out_t_ns: np.ndarray,
                  out_seq: np.ndarray, *, out_rx_mono_ns: np.ndarray | None = None) -> None:
        self.reads += 1
        if self.on_read is not None:
            self.on_read()
        if self.raise_on_read is not None:
            raise self.raise_on_read
        np.copyto(out_pos, self.pos)
        np.copyto(out_quat, self.quat)
        np.copyto(out_t_ns, self.t_ns)
        np.copyto(out_seq, self.seq)
        if out_rx_mono_ns is not None:
            np.copyto(out_rx_mono_ns, self.rx_mono_ns)


class FakeNotifier:
    """Records every notification with the thread that sent it."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int]] = []
        self.lock = threading.Lock()

    def _add(self, name: str) -> None:
        with self.lock:
            self.calls.append((name, threading.get_ident()))

    def ready(self) -> None:
        self._add("ready")

    def watchdog(self) -> None:
        self._add("watchdog")

    def status(self, text: str) -> None:
        self._add("status")

    def stopping(self) -> None:
        self._add("stopping")

    def count(self, name: str) -> int:
        with self.lock:
            return sum(1 for n, _ in self.calls if n == name)


@dataclass
class Frame:
    """One setpoint frame as decoded from the wire with the DBC."""

    can_id: int
    raw: tuple[int, ...]  # raw pressure values as sent
    bar: tuple[float, ...]
    vent_request: bool


@dataclass
class CycleRecord:
    index: int
    now_ns: int
    state: State  # after the cycle
    faults: int
    frames: list[Frame]

    @property
    def bank_frames(self) -> list[Frame]:
        return [f for f in self.frames if f.can_id != GRIPPER_ID]

    @property
    def wire_bar(self) -> np.ndarray:
        """The chamber pressures of this cycle's (single) bank frame."""
        banks = self.bank_frames
        assert len(banks) == 1, f"cycle {self.index}: expected 1 bank frame, got {len(banks)}"
        return np.array(banks[0].bar[:N_CHAMBERS])

    @property
    def vented(self) -> bool:
        """Every frame of this cycle commands 0 bar (or asks the node to vent)."""
        return bool(self.frames) and all(
            f.vent_request or not any(f.raw) for f in self.frames)


IDS = protocol.node_ids(1, N_CHAMBERS)
GRIPPER_ID = IDS.gripper_setpoint
SETPOINT_IDS = frozenset((*IDS.setpoint, GRIPPER_ID))


def decode_setpoint(msg: can.Message) -> Frame:
    # Node 1's IDs are the DBC's own, so the DBC message decodes the frame directly.
    msg_def = _DB.get_message_by_frame_id(msg.arbitration_id)
    sig = msg_def.decode(bytes(msg.data), decode_choices=False, scaling=False)
    names = ("Gripper",) if msg.arbitration_id == GRIPPER_ID else tuple(
        f"P{k}" for k in range(protocol.CHANNELS_PER_BANK))
    raw = tuple(int(sig[n]) for n in names)
    return Frame(msg.arbitration_id, raw, tuple(r * _SCALE_BAR for r in raw),
                 bool(sig["VentRequest"]))


class WireSpy:
    """A bus on the rig's channel that sees every frame anyone else sends."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.all_frames: list[Frame] = []

    def drain(self) -> list[Frame]:
        out = []
        for _ in range(10_000):
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            if not msg.is_extended_id and msg.arbitration_id in SETPOINT_IDS:
                out.append(decode_setpoint(msg))
        self.all_frames += out
        return out


def hold_trajectory(loop: ControlLoop, target_world: np.ndarray = HOLD_TARGET_WORLD,
                    duration_s: float = 4.0) -> Trajectory:
    """A constant reference (base frame) at `target_world`, for `duration_s`."""
    n = round(duration_s / 1e-3) + 1
    x = np.tile(np.asarray(target_world, float), (n, 1))
    world = Trajectory("hold", 1e-3, x, np.zeros((n, 3)), np.zeros((n, 3)), 0.0)
    return world.to_base(loop.R_wb, loop.p_wb)


def start_trajectory(traj: Trajectory, name: str = "hold"):
    """A loop request that starts `traj` the way the run command's loop side does."""

    def apply(lp: ControlLoop, now: int) -> wc.Reply:
        return ops.run(lp, now, traj, name, {})

    return apply


class Rig:
    def __init__(self, controller, *, cfg: DaemonConfig | None = None,
                 kinematics: ArmModel | None = None, notifier=None,
                 clock: Callable[[], int] | None = None, tag: str = "rig") -> None:
        self.cfg = cfg or DaemonConfig.default()
        self.channel = unique_channel(tag)
        self.fake_clock = FakeClock()
        self.clock = clock or self.fake_clock
        self.driver_bus = can.Bus(interface="virtual", channel=self.channel)
        self.node_bus = can.Bus(interface="virtual", channel=self.channel)
        self.spy = WireSpy(self.channel)
        lim = self.cfg.limits
        self.driver = ValveDriver(ValveBusConfig(
            channel=self.channel, n_chambers=N_CHAMBERS, limit_bar=lim.pressure_max_bar,
            heartbeat_timeout_s=lim.valve_heartbeat_timeout_s), bus=self.driver_bus)
        self.node = ValveNode(self.node_bus, n_chambers=N_CHAMBERS, limit_bar=LIMIT_BAR)
        self.mocap = FakeMocap(controller.n + 1)
        self.mocap_live = True  # publish a fresh frame every cycle
        self.mocap_noise_m = 1e-5  # 0: bit-identical poses (a frozen tracker)
        self.measured_bar: np.ndarray | None = None  # None: ideal valves (measured = setpoint)
        self.hooks: list[Callable[[int], None]] = []  # run before each cycle with its now_ns
        self.notifier = notifier
        self.loop = ControlLoop(self.cfg, valves=self.driver, mocap_source=self.mocap,
                                controller=controller,
                                estimator=ConfigurationEstimator(controller.n),
                                notifier=notifier, clock=self.clock)
        self.handler = CommandHandler(self.loop, kinematics) if kinematics is not None else None
        self.period_ns = self.loop.period_ns
        self.log: list[CycleRecord] = []
        self._pool = ThreadPoolExecutor(1)

    # -- time and the plant side ------------------------------------------------------------
    @property
    def now_ns(self) -> int:
        return self.fake_clock.now_ns

    def plant(self, now_ns: int) -> None:
        """What happens on the far side before a cycle: mocap frame, node step and reports."""
        if self.mocap_live:
            self.mocap.publish(now_ns, noise_m=self.mocap_noise_m)
        for hook in self.hooks:
            hook(now_ns)
        self.node.step(now_ns)
        measured = self.node.setpoints_bar if self.measured_bar is None else self.measured_bar
        self.node.send_feedback(measured, now_ns)

    def cycle(self, n: int = 1) -> CycleRecord:
        """n loop cycles, one period apart; returns the last one's record."""
        for _ in range(n):
            now = self.fake_clock.now_ns
            self.plant(now)
            self.loop.cycle_once(now)
            self.loop.cycle += 1  # run() counts cycles; cycle_once alone does not
            self.record(now)
            self.fake_clock.now_ns += self.period_ns
        return self.log[-1]

    def record(self, now_ns: int) -> CycleRecord:
        rec = CycleRecord(len(self.log), now_ns, self.loop.state, int(self.loop.faults),
                          self.spy.drain())
        self.log.append(rec)
        return rec

    def run(self, n: int, stop: threading.Event | None = None) -> list[Frame]:
        """n cycles through ControlLoop.run() on the fake clock (records like `cycle`);
        returns the frames run() sent after its last cycle (its vent on the way out)."""
        sleeper = SteppedSleeper(self)
        self.loop.run(stop or threading.Event(), sleeper=sleeper,
                      max_cycles=self.loop.cycle + n)
        frames = self.spy.drain()
        k = next((i for i, f in enumerate(frames) if f.vent_request), len(frames))
        if sleeper.calls:
            self.log.append(CycleRecord(len(self.log), sleeper.last_now_ns, self.loop.state,
                                        int(self.loop.faults), frames[:k]))
        return frames[k:]

    # -- commands ---------------------------------------------------------------------------
    def submit(self, apply) -> wc.Reply:
        """A loop request, applied by exactly one cycle."""
        fut: Future = self.loop.submit(apply)
        self.cycle()
        assert fut.done(), "the cycle did not apply the request"
        return fut.result()

    def call(self, cmd: wc.Command) -> wc.Reply:
        """A command through CommandHandler from another thread, as the Zenoh callback does;
        the loop cycles once per request the handler queues (none for early refusals)."""
        assert self.handler is not None, "build the rig with kinematics= to send commands"
        fut = self._pool.submit(_settled, self.handler, cmd)
        deadline = time.monotonic() + REAL_TIME_BOUND_S
        while not fut.done():
            assert time.monotonic() < deadline, f"{cmd} got no reply"
            if not self.loop.requests.empty():
                self.cycle()
            else:
                time.sleep(2e-4)
        return fut.result()

    # -- reaching states --------------------------------------------------------------------
    def to_idle(self) -> None:
        self.loop.transition(State.IDLE, "test start")
        self.cycle(30)  # node ACTIVE, heartbeat and feedback in, mocap live
        assert self.loop.state == State.IDLE

    def to_armed(self) -> None:
        self.to_idle()
        reply = self.call(wc.Arm()) if self.handler else self.submit(_arm_request)
        assert reply.ok, reply.reason
        assert self.loop.state == State.ARMED

    def to_running(self, traj: Trajectory | None = None, settle_cycles: int = 10) -> None:
        """RUNNING on a held target, with non-zero pressures on the wire."""
        self.to_armed()
        reply = self.submit(start_trajectory(traj or hold_trajectory(self.loop)))
        assert reply.ok, reply.reason
        self.cycle(settle_cycles)
        assert self.loop.state == State.RUNNING, self.loop.events
        assert self.log[-1].wire_bar.max() > 0.0, "the held target should need pressure"

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self.driver.close()
        for bus in (self.driver_bus, self.node_bus, self.spy.bus):
            bus.shutdown()


def _settled(handler, cmd: wc.Command) -> wc.Reply:
    """The handler's reply; a run answers through a Future, resolved once its plan is in."""
    reply = handler(cmd)
    return reply.result(timeout=REAL_TIME_BOUND_S) if isinstance(reply, Future) else reply


class SteppedSleeper:
    """run()'s sleeper on the rig's fake clock: records the cycle that just ended, jumps to
    the deadline (or stays, if work already ran past it), then runs the plant."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.calls = 0
        self.last_now_ns = 0

    def sleep_until(self, deadline_ns: int) -> None:
        r = self.rig
        if self.calls:
            r.log.append(CycleRecord(len(r.log), self.last_now_ns, r.loop.state,
                                     int(r.loop.faults), r.spy.drain()))
        self.calls += 1
        clock = r.fake_clock
        clock.now_ns = max(clock.now_ns, deadline_ns)
        self.last_now_ns = clock.now_ns
        r.plant(clock.now_ns)


def _arm_request(lp: ControlLoop, now: int) -> wc.Reply:
    from softarmd.daemon.commands import _arm

    return _arm(lp, now)


def assert_vented_from(rig: Rig, first: int, *, faults: set[str], state: State = State.FAULT,
                       more_cycles: int = 5) -> None:
    """From cycle `first` on (and for `more_cycles` more), the loop is in `state` with `faults`
    named, and every setpoint frame decodes to 0 bar."""
    rig.cycle(more_cycles)
    for rec in rig.log[first:]:
        assert rec.state == state, f"cycle {rec.index}: {rec.state.name}, expected {state.name}"
        assert rec.vented, f"cycle {rec.index}: {rec.frames}"
        assert np.all(rec.wire_bar == 0.0)
    named = set(fault_names(rig.log[-1].faults))
    assert faults <= named, f"faults {named}, expected {faults}"


# -- shared fixtures (imported by the other test_daemon_* files) --------------------------------

@pytest.fixture(scope="module")
def controller() -> Controller:
    # Compiled once (about 10 s on a cold cache, then loaded from the cache).
    return Controller(ArmParams.paper())


@pytest.fixture(scope="module")
def kinematics() -> ArmModel:
    return ArmModel(ArmParams.paper())


@pytest.fixture
def fresh_controller(controller: Controller) -> Controller:
    """The module's controller with its adaptive state, law and gains back to the start."""
    controller.reset_adaptation()
    controller.set_gains(type(controller.gains)(), type(controller.id_gains)())
    return controller


@pytest.fixture
def rig(fresh_controller: Controller, kinematics: ArmModel):
    r = Rig(fresh_controller, kinematics=kinematics)
    yield r
    r.close()


# -- the rig itself -------------------------------------------------------------------------------

def test_rig_decodes_what_the_driver_writes(rig: Rig) -> None:
    p = np.array([0.5, 0.0, 1.2, 0.25, 0.1, 0.3])
    rig.driver.write(p, 0.4)
    frames = rig.spy.drain()
    assert [f.can_id for f in frames] == [IDS.setpoint[0], GRIPPER_ID]
    np.testing.assert_allclose(frames[0].bar, p)
    assert frames[1].bar == pytest.approx((0.4,))
    assert not frames[0].vent_request


def test_rig_node_follows_the_wire_while_running(rig: Rig) -> None:
    rig.to_running()
    rig.cycle()
    rig.node.step(rig.now_ns)  # take in the last cycle's frames
    np.testing.assert_allclose(rig.node.setpoints_bar, rig.log[-1].wire_bar)
    assert rig.node.setpoints_bar.max() > 0.0
