"""Virtual plant on its real interfaces: python-can virtual bus (a unique channel per test) and
Zenoh on a free loopback port; the daemon's side is a ValveDriver and a Zenoh router session.

Waits are bounded (WAIT_S) and poll conditions; assertions are on states, counters, simulated
times and source timestamps, never on how fast this host runs.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import free_port, wait_until

from drivers.protocol import NodeState, VentReason
from drivers.valve_driver import ValveBusConfig, ValveDriver
from sim_bus.config import (
    NodeSettings,
    ScheduledFault,
    SimConfig,
    as_sim_config,
    load_sim_config,
    parse_sim,
)
from sim_bus.faults import (
    FAULT_NAMES,
    MocapFreeze,
    NodeSilence,
    Payload,
    call_fault,
    parse_fault,
    sim_key,
    sim_key_all,
)
from sim_bus.plant import MocapConfig
from sim_bus.virtual_plant import VirtualPlant
from softarmd.daemon.config import CanConfig, ConfigError, DaemonConfig, ZenohConfig
from softarmd.wire.codec import PoseDecoder
from softarmd.wire.commands import Refusal
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import MocapSubscriber
from softarmd.wire.rpc import CommandClient, NoReplyError
from softarmd.wire.session import DAEMON_CONFIG, open_session

WAIT_S = 5.0
REPO = Path(__file__).resolve().parents[1]
_seq = itertools.count()
R_WB = np.diag([1.0, -1.0, -1.0])  # default base_to_world [0, 1, 0, 0]: the arm hangs
TIP_STRAIGHT = np.array([0.0, 0.0, -0.27])  # two segments of 0.135 m
# Tests not about the watchdog give it slack: a loaded test host can stall the writer thread
# for more than 50 ms, which would vent the node (correctly) and upset what they check.
TOLERANT = NodeSettings(watchdog_s=1.0)




def channel() -> str:
    return f"test-virtual-plant-{os.getpid()}-{next(_seq)}"


class Writer:
    """A ValveDriver writing setpoints every 2 ms from its own thread, as the daemon does."""

    MAX_S = 30.0  # safety bound on any test's writing

    def __init__(self, ch: str, p: np.ndarray) -> None:
        self.driver = ValveDriver(ValveBusConfig(channel=ch))
        self.p = np.asarray(p, float)
        self.cycles = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        for k in range(int(self.MAX_S / 0.002)):
            if self._stop.is_set():
                return
            delay = t0 + k * 0.002 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.driver.write(self.p)
            self.driver.poll(time.monotonic_ns())
            self.cycles += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def close(self) -> None:
        self.stop()
        self.driver.close()


class PoseLog:
    """Every pose payload the router session receives, per body, with the receive wall clock."""

    def __init__(self, session: zenoh.Session, keys: WireKeys) -> None:
        self.keys = keys
        self._lock = threading.Lock()
        self._items: dict[str, list[tuple[int, bytes]]] = {b: [] for b in keys.bodies}
        self._subs = [session.declare_subscriber(keys.mocap(b), self._callback(b))
                      for b in keys.bodies]

    def _callback(self, body: str):
        def on_sample(sample: zenoh.Sample) -> None:
            rx = time.time_ns()
            with self._lock:
                self._items[body].append((rx, sample.payload.to_bytes()))
        return on_sample

    def count(self, body: str) -> int:
        with self._lock:
            return len(self._items[body])

    def raw(self, body: str) -> list[tuple[int, bytes]]:
        with self._lock:
            return list(self._items[body])

    def poses(self, body: str) -> list[dict]:
        return [json.loads(p) for _, p in self.raw(body)]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class Rig:
    """A plant connected to a router session (the daemon's side) on a free loopback port."""

    def __init__(self, **sim: object) -> None:
        self.channel = channel()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_session(DAEMON_CONFIG, listen=[self.endpoint])
        self.config = SimConfig(can=CanConfig(channel=self.channel),
                                zenoh=ZenohConfig(connect=(self.endpoint,), listen=()), **sim)
        self.keys = WireKeys(self.config.zenoh.prefix)
        self.poses = PoseLog(self.router, self.keys)
        self.plant = VirtualPlant(self.config)
        self.writers: list[Writer] = []

    def writer(self, p: np.ndarray) -> Writer:
        w = Writer(self.channel, p)
        self.writers.append(w)
        return w

    def wait_connected(self) -> None:
        """Until poses arrive and the fault queryable answers (declarations propagate
        asynchronously after the plant's session has connected)."""
        assert wait_until(lambda: self.poses.count("base") > 0), "plant never reached the router"

        def answers() -> bool:
            try:
                return call_fault(self.router, self.keys.prefix, "status", timeout_s=0.2).ok
            except NoReplyError:
                return False

        assert wait_until(answers), "the plant's fault queryable never answered"

    def wait_sim(self, t_s: float) -> None:
        assert wait_until(lambda: self.plant.snapshot().t_s >= t_s), "plant is not stepping"

    def close(self) -> None:
        for w in self.writers:
            w.close()
        self.plant.close()
        self.poses.close()
        self.router.close()


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(start: bool = True, **sim: object) -> Rig:
        r = Rig(**sim)
        rigs.append(r)
        if start:
            r.plant.start()
        return r

    yield make
    for r in rigs:
        r.close()


def pressurize(chamber: int, bar: float = 0.6) -> np.ndarray:
    p = np.zeros(6)
    p[chamber] = bar
    return p


def wait_active(r: Rig, w: Writer) -> None:
    assert wait_until(lambda: r.plant.node_state().state is NodeState.ACTIVE), \
        f"node never became ACTIVE: {r.plant.node_transitions()}"
    assert wait_until(lambda: w.driver.node_state is NodeState.ACTIVE)


# ---- the arm, the valves and the node --------------------------------------------------------

def test_without_setpoints_the_node_stays_vented_and_the_arm_hangs_straight(make_rig) -> None:
    r = make_rig()
    r.wait_sim(0.3)
    node = r.plant.node_state()
    assert node.state is NodeState.INIT and node.vent_reason is VentReason.BOOT
    assert np.all(node.setpoints_bar == 0)
    np.testing.assert_array_equal(r.plant.chamber_pressures_bar(), 0.0)
    np.testing.assert_allclose(r.plant.true_q(), 0.0, atol=1e-12)
    np.testing.assert_allclose(r.plant.tip_position_world(), TIP_STRAIGHT, atol=1e-9)
    with MocapSubscriber(r.router, r.keys) as sub:
        nb = len(r.keys.bodies)
        pos, quat = np.zeros((nb, 3)), np.zeros((nb, 4))
        t_ns, seq = np.zeros(nb, np.int64), np.full(nb, -1, np.int64)

        def all_seen() -> bool:
            sub.read_into(pos, quat, t_ns, seq)
            return bool((seq >= 0).all())

        assert wait_until(all_seen), f"no pose for every body: seq={seq}"
    np.testing.assert_allclose(pos[-1], TIP_STRAIGHT, atol=2e-3)  # mocap noise 0.2 mm
    np.testing.assert_allclose(pos[0], 0.0, atol=2e-3)
    np.testing.assert_allclose(np.abs(quat[0]), [0, 1, 0, 0], atol=1e-2)  # base: z down


@pytest.mark.parametrize(("chamber", "plant"), [(0, "pcc"), (4, "pcc"), (0, "rod"), (4, "rod")])
def test_setpoints_at_500_hz_make_pressures_follow_and_bend_the_arm_away(make_rig, chamber: int,
                                                                         plant: str) -> None:
    r = make_rig(node=TOLERANT, plant=plant)
    w = r.writer(pressurize(chamber))
    wait_active(r, w)
    assert wait_until(lambda: abs(r.plant.chamber_pressures_bar()[chamber] - 0.6) < 0.01)
    p = r.plant.chamber_pressures_bar()
    assert np.all(np.delete(p, chamber) == 0)
    # The node's feedback frames report the valve pressures to the driver.
    assert wait_until(lambda: abs(w.driver.measured_bar[chamber] - 0.6) < 0.011)
    assert not w.driver.node_reports_vented
    # Chamber j sits at psi = 2 pi j / 3 and bends its segment toward psi + pi (base frame).
    psi = 2 * math.pi * (chamber % 3) / 3 + math.pi
    want = (R_WB @ [math.cos(psi), math.sin(psi), 0.0])[:2]
    assert wait_until(lambda: np.linalg.norm(r.plant.tip_position_world()[:2]) > 0.02)
    xy = r.plant.tip_position_world()[:2]
    assert float(xy @ want) / np.linalg.norm(xy) > 0.99, (xy, want)


def test_the_watchdog_vents_within_50_ms_after_the_driver_stops(make_rig) -> None:
    r = make_rig()
    w = r.writer(pressurize(0))
    wait_active(r, w)
    assert wait_until(lambda: r.plant.chamber_pressures_bar()[0] > 0.5)
    w.stop()
    assert wait_until(lambda: r.plant.node_state().state is NodeState.VENTED)
    t_vent, state, reason = r.plant.node_transitions()[-1]
    assert (state, reason) == (NodeState.VENTED, VentReason.TIMEOUT)
    t_last = r.plant.snapshot().last_rx_t_s
    watchdog_s, step_s = r.config.node.watchdog_s, r.config.timing.step_s
    # Simulated time: the node trips on the first step more than watchdog_s after a stream's
    # last frame, i.e. 50 ms + at most one 1 ms step. t_last is the step of the last frame of
    # any stream; one cycle's frames (one per stream) may fall in two adjacent steps.
    assert watchdog_s - step_s - 1e-9 < t_vent - t_last <= watchdog_s + step_s + 1e-9
    assert np.all(r.plant.node_state().setpoints_bar == 0)
    assert wait_until(lambda: r.plant.chamber_pressures_bar().max() < 0.02)  # exhausted

    def driver_sees_vented() -> bool:
        w.driver.poll(time.monotonic_ns())
        return w.driver.node_reports_vented

    assert wait_until(driver_sees_vented)


def test_stop_vents_and_close_releases_the_plant(make_rig) -> None:
    r = make_rig(node=TOLERANT)
    w = r.writer(pressurize(1))
    wait_active(r, w)
    assert wait_until(lambda: r.plant.chamber_pressures_bar()[1] > 0.5)
    r.plant.stop()
    assert not r.plant.running and r.plant.error is None
    np.testing.assert_array_equal(r.plant.chamber_pressures_bar(), 0.0)
    np.testing.assert_array_equal(r.plant.snapshot().setpoints_bar, 0.0)
    r.plant.close()
    r.plant.close()  # idempotent
    with pytest.raises(RuntimeError, match="cannot be restarted"):
        r.plant.start()


def test_a_failing_arm_stops_the_loop_vented_and_says_why(make_rig, monkeypatch) -> None:
    r = make_rig(start=False, node=TOLERANT)
    w = r.writer(pressurize(0))
    arm = r.plant._plant
    step = arm.step

    def failing_step(p, dt):
        if p[0] > 0.3:  # once pressurised
            raise FloatingPointError("plant state became non-finite")
        step(p, dt)

    monkeypatch.setattr(arm, "step", failing_step)
    r.plant.start()
    assert wait_until(lambda: not r.plant.running)
    assert isinstance(r.plant.error, FloatingPointError)
    assert r.plant.stats()["peak_pressure_bar"] > 0.3  # it was pressurised before failing
    np.testing.assert_array_equal(r.plant.chamber_pressures_bar(), 0.0)
    assert "FloatingPointError" in r.plant.status()["error"]
    w.stop()


def test_caller_owned_bus_and_session_stay_open_and_faults_apply_before_start() -> None:
    import can

    ch, ep = channel(), f"tcp/127.0.0.1:{free_port()}"
    bus = can.Bus(interface="virtual", channel=ch)
    session = open_session(DAEMON_CONFIG, listen=[ep])
    cfg = SimConfig(can=CanConfig(channel=ch), zenoh=ZenohConfig(connect=(ep,), listen=()))
    try:
        plant = VirtualPlant(cfg, can_bus=bus, zenoh_session=session)
        plant.set_payload(0.012)  # not running: applied at once
        plant.set_node_silent(True)
        assert plant.payload_kg == 0.012 and plant.node_state().silent
        plant.close()
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01"))  # still open
        assert session.declare_publisher("softarm/test").put(b"x") is None
    finally:
        bus.shutdown()
        session.close()


# ---- mocap -------------------------------------------------------------------------------------

def test_mocap_poses_arrive_at_120_hz_stamped_at_capture_and_decode(make_rig) -> None:
    r = make_rig(mocap=MocapConfig(dropout_prob=0.0))
    assert wait_until(lambda: min(r.poses.count(b) for b in r.keys.bodies) >= 60)
    decoder = PoseDecoder(r.keys.bodies)
    latency_ns = r.config.mocap.latency_s * 1e9
    for i, body in enumerate(r.keys.bodies):
        raw = r.poses.raw(body)
        samples = []
        for rx, payload in raw:
            s = decoder.decode(payload, json.loads(payload)["t_ns"] + 1_000_000, i)
            assert s is not None, (body, payload, decoder.rejected)
            samples.append(s)
            # Published only once the mocap latency has passed since the capture instant.
            assert rx - s.t_ns >= latency_ns - 0.5e6, (body, rx - s.t_ns)
        seq = np.array([s.seq for s in samples])
        t = np.array([s.t_ns for s in samples], dtype=np.int64)
        np.testing.assert_array_equal(seq, np.arange(seq[0], seq[0] + len(seq)))
        assert np.all(np.diff(t) > 0)
        # Captures fall on the 1 ms step grid (8 or 9 ms apart); a loaded host may make the
        # plant skip one (a gap of two periods), which says nothing about the rate: leave gaps out.
        d = np.diff(t) * 1e-6
        d = d[d < 1.5 * 1000 / 120]
        assert len(d) >= 30, np.diff(t)
        period_ms = float(d.mean())
        assert 1000 / 120 - 0.15 < period_ms < 1000 / 120 + 0.15, period_ms
        assert abs(t[-1] - time.time_ns()) < 10e9  # CLOCK_REALTIME, not CLOCK_MONOTONIC
    # The publication log has every frame received, by its source stamp, handed to the
    # publisher once its latency had passed and before it arrived.
    log = r.plant.publication_log()
    assert np.all(np.diff(log[:, 0]) > 0), log[:5]
    published_at = dict(log.tolist())
    for rx, payload in r.poses.raw("seg2"):
        t_ns = json.loads(payload)["t_ns"]
        assert t_ns in published_at, t_ns
        assert latency_ns - 0.5e6 <= published_at[t_ns] - t_ns <= rx - t_ns, \
            (published_at[t_ns] - t_ns, rx - t_ns)


def test_with_the_frame_wire_each_capture_is_one_sample_the_subscriber_takes(make_rig) -> None:
    from sim_bus.config import MocapSettings

    r = make_rig(mocap=MocapSettings(dropout_prob=0.0, wire="frame"))
    frames: list[bytes] = []
    spy = r.router.declare_subscriber(r.keys.mocap_frame,
                                      lambda s: frames.append(s.payload.to_bytes()))
    sub = MocapSubscriber(r.router, r.keys, stale_s=1.0)
    try:
        assert wait_until(lambda: len(frames) >= 30)
        assert r.poses.count("seg2") == 0  # nothing on the per-body keys
        decoder = PoseDecoder(r.keys.bodies, stale_s=1.0)
        for payload in frames[-20:]:
            got = decoder.decode_frame(payload, time.time_ns())
            assert [s.body_index for s in got] == [0, 1, 2], decoder.rejected
            assert len({s.t_ns for s in got}) == 1  # one capture instant
        assert wait_until(lambda: (sub.received_counts() >= 30).all())
        assert sum(sub.decoder.rejected.values()) == 0, sub.decoder.rejected
    finally:
        sub.close()
        spy.undeclare()


def test_the_plants_own_clock_spaces_its_captures_by_its_steps(make_rig) -> None:
    """timing.clock_ppm: captures fall on the plant's step grid, each step 1 ms + 1000 ppm of
    the host's clock (1.001 ms), not on the host's 1 ms grid."""
    from sim_bus.config import TimingSettings

    r = make_rig(mocap=MocapConfig(dropout_prob=0.0), timing=TimingSettings(clock_ppm=1000.0))
    assert wait_until(lambda: r.plant.stats()["mocap_frames_published"] >= 40)
    stamps = r.plant.publication_log()[:, 0]
    d = np.diff(stamps[-35:]).astype(float)  # 8 or 9 steps apart (120 Hz)
    off = [np.median(np.abs(d - np.round(d / tick) * tick)) for tick in (1.001e6, 1.0e6)]
    assert off[0] < 2e3 < off[1], off  # ns: on the 1.001 ms grid, 8-9 us off the 1 ms one


def test_the_publication_log_keeps_the_newest_frames_in_order(make_rig, monkeypatch) -> None:
    import sim_bus.virtual_plant as vp

    monkeypatch.setattr(vp, "PUBLICATIONS_KEPT", 8)  # read when the plant is built
    r = make_rig(mocap=MocapConfig(dropout_prob=0.0))
    assert wait_until(lambda: r.plant.stats()["mocap_frames_published"] >= 20)
    r.plant.stop()
    log = r.plant.publication_log()
    assert log.shape == (8, 2)
    assert np.all(np.diff(log[:, 0]) > 0) and np.all(log[:, 1] >= log[:, 0])
    newest = max(json.loads(p)["t_ns"] for _, p in r.poses.raw("seg2"))
    assert wait_until(lambda: max(json.loads(p)["t_ns"] for _, p in r.poses.raw("seg2"))
                      == log[-1, 0]), (newest, log[-1, 0])


def test_mocap_model_drops_frames_at_its_dropout_rate(make_rig) -> None:
    r = make_rig(mocap=MocapConfig(dropout_prob=0.5, seed=7))
    assert wait_until(lambda: r.poses.count("seg2") >= 40)
    poses = r.poses.poses("seg2")
    seq = [p["seq"] for p in poses]
    assert seq == list(range(seq[0], seq[0] + len(seq)))  # dropped frames are never sent
    t = np.array([p["t_ns"] for p in poses], dtype=np.int64)
    period_ms = (t[-1] - t[0]) / (len(t) - 1) * 1e-6
    assert 12.0 < period_ms < 30.0, period_ms  # about 2 capture periods per sample
    stats = r.plant.stats()
    assert stats["mocap_frames_published"] < 0.8 * stats["mocap_captures"]


def test_mocap_dropout_fault_stops_bodies_and_resumes(make_rig) -> None:
    r = make_rig()
    assert wait_until(lambda: r.poses.count("seg2") >= 5)
    r.plant.set_mocap_dropout(True)
    time.sleep(0.05)  # frames already on the wire
    before = {b: r.poses.count(b) for b in r.keys.bodies}
    suppressed = r.plant.stats()["mocap_frames_suppressed"]
    r.wait_sim(r.plant.snapshot().t_s + 0.25)
    assert {b: r.poses.count(b) for b in r.keys.bodies} == before
    assert r.plant.stats()["mocap_frames_suppressed"] >= suppressed + 20
    # Resume everything but seg2 (which stays dropped throughout).
    r.plant.set_mocap_dropout(False, ["base", "seg1"])
    assert r.plant.fault_state()["mocap_dropout"] == ["seg2"]
    assert wait_until(lambda: r.poses.count("base") >= before["base"] + 10)
    assert r.poses.count("seg2") == before["seg2"]
    r.plant.clear_faults()
    assert wait_until(lambda: r.poses.count("seg2") >= before["seg2"] + 5)


def test_frozen_poses_repeat_with_new_timestamps_and_seq(make_rig) -> None:
    r = make_rig(mocap=MocapConfig(dropout_prob=0.0))
    assert wait_until(lambda: r.poses.count("seg2") >= 3)
    live = r.poses.poses("seg2")
    assert live[-1]["p_m"] != live[-2]["p_m"]  # noise: consecutive live samples differ
    r.plant.set_mocap_frozen(True)
    n0 = r.poses.count("seg2")
    # Frames captured before the freeze can still be on their way (mocap latency, Zenoh):
    # judge the last six of at least ten received since.
    assert wait_until(lambda: r.poses.count("seg2") >= n0 + 10)
    frozen = r.poses.poses("seg2")[-6:]
    assert all(p["p_m"] == frozen[0]["p_m"] and p["q_wxyz"] == frozen[0]["q_wxyz"]
               for p in frozen)
    assert all(b["t_ns"] > a["t_ns"] and b["seq"] == a["seq"] + 1
               for a, b in itertools.pairwise(frozen))
    r.plant.set_mocap_frozen(False)
    n1 = r.poses.count("seg2")
    assert wait_until(lambda: r.poses.count("seg2") >= n1 + 3)
    after = r.poses.poses("seg2")[n1:]
    assert after[-1]["p_m"] != after[-2]["p_m"]


# ---- CAN faults ------------------------------------------------------------------------------

def test_node_silence_stops_feedback_heartbeat_and_ignores_setpoints(make_rig) -> None:
    r = make_rig(node=NodeSettings(watchdog_s=0.25))
    w = r.writer(pressurize(0))
    wait_active(r, w)
    r.plant.set_node_silent(True)
    time.sleep(0.02)
    c0, rx0 = dict(w.driver.counters), r.plant.node_state().counters["rx_frames"]
    assert wait_until(lambda: r.plant.node_state().state is NodeState.VENTED)
    assert r.plant.node_state().vent_reason is VentReason.TIMEOUT  # it heard nothing
    assert wait_until(lambda: not w.driver.node_alive(time.monotonic_ns()))
    c1 = w.driver.counters
    assert wait_until(lambda: c1["tx_ok"] > c0["tx_ok"] + 40)  # the driver keeps writing
    assert (c1["feedback_frames"], c1["heartbeats"]) == (c0["feedback_frames"], c0["heartbeats"])
    assert r.plant.node_state().counters["rx_frames"] == rx0
    assert r.plant.stats()["node_ignored_frames"] > 20
    r.plant.set_node_silent(False)
    wait_active(r, w)
    assert wait_until(lambda: w.driver.node_alive(time.monotonic_ns()))


def test_can_noise_reaches_both_ends_and_does_not_vent(make_rig) -> None:
    r = make_rig(node=TOLERANT)
    w = r.writer(pressurize(2, 0.3))
    wait_active(r, w)
    r.plant.set_can_noise(error_frames_hz=1000, unknown_frames_hz=2000)
    d = w.driver.counters
    assert wait_until(lambda: d["error_frames"] >= 50 and d["unknown_frames"] >= 100)
    assert d["bus_errors"] >= 50  # error class from the frame: protocol / bus error
    node = r.plant.node_state()
    assert node.counters["error_frames"] >= 50 and node.counters["unknown_frames"] >= 100
    assert node.state is NodeState.ACTIVE  # noise is counted, not a reason to vent
    r.plant.set_can_noise(0, 0)
    time.sleep(0.02)
    n = d["error_frames"]
    r.wait_sim(r.plant.snapshot().t_s + 0.1)
    assert d["error_frames"] == n


def test_payload_change_mid_run_lowers_the_bent_tip(make_rig) -> None:
    r = make_rig(node=TOLERANT)
    w = r.writer(pressurize(0))
    wait_active(r, w)
    assert wait_until(lambda: r.plant.tip_position_world()[0] < -0.095)  # about -0.105 m
    r.plant.set_payload(0.1)
    assert r.plant.payload_kg == 0.1 and r.plant.fault_state()["payload_kg"] == 0.1
    assert wait_until(lambda: r.plant.tip_position_world()[0] > -0.085)  # about -0.06 m


def test_faults_scheduled_by_configuration_apply_at_their_time(make_rig) -> None:
    r = make_rig(faults=(ScheduledFault(0.3, NodeSilence(True)),
                         ScheduledFault(0.2, Payload(0.025))))
    assert [f.at_s for f in r.config.faults] == [0.2, 0.3]  # kept in time order
    assert r.plant.payload_kg == 0.0
    r.wait_sim(0.35)
    assert r.plant.payload_kg == 0.025 and r.plant.node_state().silent


# ---- fault commands over Zenoh ------------------------------------------------------------------

def test_fault_commands_over_zenoh_apply_and_reply(make_rig) -> None:
    r = make_rig()
    r.wait_connected()
    prefix = r.keys.prefix
    reply = call_fault(r.router, prefix, "payload", kg=0.012)
    assert reply.ok and reply.data["payload_kg"] == 0.012 and r.plant.payload_kg == 0.012
    reply = call_fault(r.router, prefix, "mocap_dropout", on=True, bodies=["seg1"])
    assert reply.ok and reply.data["mocap_dropout"] == ["seg1"]
    assert call_fault(r.router, prefix, "mocap_freeze", on=True).data["mocap_freeze"]
    assert call_fault(r.router, prefix, "can_noise", unknown_frames_hz=10).ok
    assert call_fault(r.router, prefix, "node_silence", on=True).data["node_silence"]
    status = call_fault(r.router, prefix, "status")
    assert status.ok and status.data["node"]["silent"] and status.data["running"]
    assert status.data["tip_world_m"] == pytest.approx(TIP_STRAIGHT.tolist(), abs=1e-9)
    assert status.data["stats"]["ticks"] > 0
    cleared = call_fault(r.router, prefix, "clear").data
    assert cleared == {"mocap_dropout": [], "mocap_freeze": False, "node_silence": False,
                       "can_noise": {"error_frames_hz": 0.0, "unknown_frames_hz": 0.0},
                       "payload_kg": 0.012}


MALFORMED = [
    ("payload", b'{"v":1,"kg":-1}', "payload.kg: must be >= 0, got -1"),
    ("payload", b'{"v":1,"kg":2}', "payload.kg: must be <= 1, got 2"),
    ("payload", b'{"v":1}', "payload.kg: missing (required)"),
    ("payload", b'{"v":1,"kg":true}', "payload.kg: expected a number, got boolean"),
    ("payload", b'{"v":1,"kg":1e999}', "finite number"),
    ("payload", b'{"v":1,"kg":"0.1"}', "payload.kg: expected a number, got string"),
    ("payload", b'{"v":1,"g":25}', "payload.g: unknown key; did you mean 'kg'?"),
    ("mocap_freeze", b'{"v":1,"on":1}', "mocap_freeze.on: expected true or false, got integer 1"),
    ("mocap_freeze", b'{"v":2,"on":true}', "wire version"),
    ("mocap_freeze", b'{"on":true}', 'missing field "v"'),
    ("mocap_freeze", b"not json", "not valid UTF-8 JSON"),
    ("mocap_freeze", b"[true]", "must be a JSON object"),
    ("mocap_freeze", b"\xff\xfe", "not valid UTF-8 JSON"),
    ("mocap_dropout", b'{"v":1,"on":true,"bodies":["seg9"]}', "unknown body 'seg9'"),
    ("mocap_dropout", b'{"v":1,"on":true,"bodies":"base"}', "bodies: expected an array"),
    ("mocap_dropout", b'{"v":1,"on":true,"bodies":["Bad Name"]}', "not a valid key chunk"),
    ("can_noise", b'{"v":1,"error_frames_hz":1e6}', "error_frames_hz: must be <= 20000"),
    ("can_noise", b'{"v":1,"unknown_frames_hz":-1}', "unknown_frames_hz: must be >= 0"),
    ("node_silence", b'{"v":1,"on":true,"extra":1}', "node_silence.extra: unknown key"),
    ("node_silence", b"{" * 5000, "limit is 4096"),
    ("explode", b"", "unknown fault 'explode'"),
]


def test_malformed_fault_commands_are_refused_and_change_nothing(make_rig) -> None:
    r = make_rig()
    r.wait_connected()
    before = r.plant.fault_state()
    client = CommandClient(r.router, r.keys)
    for name, payload, reason in MALFORMED:
        reply = client.call_raw(f"{r.keys.prefix}/sim/{name}", payload)
        assert not reply.ok and reason in reply.reason, (name, payload, reply)
    glob = client.call_raw(sim_key_all(r.keys.prefix), b"")
    assert not glob.ok and "concrete" in glob.reason
    assert r.plant.fault_state() == before and r.plant.running


@pytest.mark.parametrize(("call", "match"), [
    (lambda p: p.set_payload(-0.1), r"^payload\.kg: must be >= 0, got -0\.1$"),
    (lambda p: p.set_payload(float("nan")), "payload.kg: must be a finite number"),
    (lambda p: p.set_payload("0.1"), "payload.kg: expected a number, got string"),
    (lambda p: p.set_can_noise(-1.0), "can_noise.error_frames_hz: must be >= 0"),
    (lambda p: p.set_can_noise(0, math.inf), "can_noise.unknown_frames_hz: must be a finite"),
    (lambda p: p.set_mocap_dropout(True, ["tip"]), "unknown body 'tip'"),
    (lambda p: p.set_mocap_dropout("yes"), "mocap_dropout.on: expected true or false"),
    (lambda p: p.set_mocap_frozen(1), "mocap_freeze.on: expected true or false"),
    (lambda p: p.set_node_silent(None), "node_silence.on: expected true or false"),
])
def test_fault_methods_refuse_bad_input(make_rig, call, match: str) -> None:
    r = make_rig()
    before = r.plant.fault_state()
    with pytest.raises(ValueError, match=match):
        call(r.plant)
    assert r.plant.fault_state() == before and r.plant.running


def test_a_fault_command_the_stalled_loop_cannot_apply_fails_after_the_timeout(
        make_rig, monkeypatch) -> None:
    from sim_bus.config import TimingSettings
    from sim_bus.faults import Status

    r = make_rig(timing=TimingSettings(command_timeout_s=0.3))
    r.wait_sim(0.05)
    stall = threading.Event()
    real = r.plant._tick

    def stalled(t_ns: int) -> None:  # the loop stops between two steps until released
        stall.wait(5.0)
        real(t_ns)

    monkeypatch.setattr(r.plant, "_tick", stalled)
    time.sleep(0.05)  # the loop is now inside a stalled step
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=r"within 0.3 s \(timing.command_timeout_s\)"):
        r.plant.inject(Status())
    assert 0.3 <= time.monotonic() - t0 < 3.0
    stall.set()
    monkeypatch.setattr(r.plant, "_tick", real)
    assert r.plant.inject(Status()) == r.plant.fault_state()  # answered again, in time


def test_inject_refuses_what_is_not_a_fault(make_rig) -> None:
    r = make_rig(start=False)
    with pytest.raises(TypeError, match="expected a fault command"):
        r.plant.inject({"name": "payload", "kg": 0.1})


def test_parse_fault_round_trips_every_fault() -> None:
    from sim_bus.faults import CanNoise, Clear, MocapDropout, Status, fault_fields
    from softarmd.wire.codec import dumps

    cmds = [MocapDropout(True, ("base", "seg2")), MocapFreeze(False), NodeSilence(True),
            CanNoise(5.0, 7.5), Payload(0.025), Clear(), Status()]
    assert sorted(c.name for c in cmds) == sorted(FAULT_NAMES)
    for cmd in cmds:
        assert parse_fault(cmd.name, dumps(fault_fields(cmd))) == cmd
    assert parse_fault("clear", None) == Clear()
    assert isinstance(parse_fault("payload", None), Refusal)
    assert sim_key("softarm/arm0", "payload") == "softarm/arm0/sim/payload"
    with pytest.raises(ValueError, match="unknown fault"):
        sim_key("softarm/arm0", "everything")


# ---- configuration -------------------------------------------------------------------------------

def test_sim_config_follows_the_daemon_config() -> None:
    daemon = DaemonConfig().with_overrides({
        "arm": {"payload_kg": 0.012, "base_to_world": {"position": [0.1, 0.0, 1.0]}},
        "can": {"interface": "virtual", "channel": "arm-bus", "node_id": 3},
        "zenoh": {"listen": ["tcp/0.0.0.0:7450", "tcp/127.0.0.1:0"], "prefix": "lab/arm1"},
    })
    cfg = as_sim_config(daemon)
    assert cfg.can.channel == "arm-bus" and cfg.can.node_id == 3
    assert cfg.zenoh.prefix == "lab/arm1" and cfg.zenoh.listen == ()
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7450",)  # wildcard -> loopback, port 0 skipped
    assert cfg.true_payload_kg == 0.012
    assert cfg.arm.base_to_world.position == (0.1, 0.0, 1.0)
    router = DaemonConfig().with_overrides({"zenoh": {"connect": ["tcp/127.0.0.1:7460"]}})
    assert as_sim_config(router).zenoh.connect == ("tcp/127.0.0.1:7460",)
    with pytest.raises(TypeError, match="SimConfig or DaemonConfig"):
        as_sim_config({"arm": {}})


def test_plant_from_a_daemon_config_uses_its_base_pose_and_channel() -> None:
    ch, port = channel(), free_port()
    daemon = DaemonConfig().with_overrides({
        "arm": {"base_to_world": {"position": [0.0, 0.0, 1.0]}},
        "can": {"channel": ch}, "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}})
    router = open_session(DAEMON_CONFIG, listen=[f"tcp/127.0.0.1:{port}"])
    try:
        with VirtualPlant(daemon) as plant:
            np.testing.assert_allclose(plant.tip_position_world(), [0.0, 0.0, 0.73], atol=1e-9)
            w = Writer(ch, pressurize(0, 0.2))
            try:
                assert wait_until(lambda: w.driver.node_state is NodeState.ACTIVE)
            finally:
                w.close()
    finally:
        router.close()


@pytest.mark.parametrize(("change", "match"), [
    ({"mocap": MocapConfig(rate_hz=0.0)}, r"^mocap\.rate_hz: must be > 0, got 0\.0$"),
    ({"mocap": MocapConfig(dropout_prob=1.5)}, r"mocap\.dropout_prob: must be <= 1, got 1\.5"),
    ({"mocap": MocapConfig(seed=-1)}, r"mocap\.seed: must be >= 0, got -1"),
    ({"mocap": {"wire": "udp"}}, r"mocap\.wire: must be one of 'bodies', 'frame', got 'udp'"),
    ({"payload_kg": 2.0}, r"^payload_kg: must be <= 1, got 2\.0$"),
    ({"payload_kg": math.nan}, "payload_kg: must be a finite number"),
    ({"mismatch": "yes"}, "mismatch: expected true or false"),
    ({"plant": "cosserat"}, "plant: must be one of 'pcc', 'rod', got 'cosserat'"),
    ({"zenoh": ZenohConfig(connect=(), listen=())}, "zenoh.listen: zenoh.connect is empty too"),
    ({"faults": ("payload",)}, r"faults\[0\]: expected a table, got string 'payload'"),
])
def test_sim_config_refuses_bad_values(change: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        SimConfig(**change)


def test_sim_config_sections_refuse_bad_values() -> None:
    from sim_bus.config import NodeSettings, TimingSettings, ValveSettings

    with pytest.raises(ConfigError, match=r"^valves\.tau_s: must be > 0, got 0\.0$"):
        ValveSettings(tau_s=0.0)
    with pytest.raises(ConfigError, match=r"^node\.limit_bar: must be <= 1\.2, got 1\.5$"):
        NodeSettings(limit_bar=1.5)
    with pytest.raises(ConfigError, match=r"^timing\.step_s: must be <= 0\.01, got 0\.5$"):
        TimingSettings(step_s=0.5)
    with pytest.raises(ConfigError, match=r"^timing\.clock_ppm: must be <= 1000, got 5000\.0$"):
        TimingSettings(clock_ppm=5000.0)
    with pytest.raises(ConfigError, match=r"^faults\[\]\.at_s: must be >= 0, got -1\.0$"):
        ScheduledFault(-1.0, Payload(0.0))


def test_sim_toml_is_parsed_and_every_mistake_named(tmp_path: Path) -> None:
    path = tmp_path / "sim.toml"
    path.write_text("""
payload_kg = 0.025
plant = "rod"
[mocap]
rate_hz = 240.0
dropout_prob = 0.0
[valves]
tau_s = 0.02
[timing]
step_s = 0.0005
[zenoh]
connect = ["tcp/127.0.0.1:7555"]
config = "client.json5"
[[faults]]
at_s = 1.5
fault = "mocap_dropout"
on = true
bodies = ["seg2"]
[[faults]]
at_s = 0.5
fault = "payload"
kg = 0.0
""")
    cfg = load_sim_config(DaemonConfig(), path)
    assert cfg.true_payload_kg == 0.025 and cfg.mocap.rate_hz == 240.0
    assert cfg.plant == "rod" and load_sim_config(DaemonConfig()).plant == "pcc"
    assert cfg.mocap.latency_s == MocapConfig().latency_s  # untouched fields keep defaults
    assert cfg.valves.tau_s == 0.02 and cfg.timing.step_s == 0.0005
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7555",) and cfg.zenoh.listen == ()
    assert cfg.zenoh.config == tmp_path / "client.json5"
    assert [(f.at_s, f.fault.name) for f in cfg.faults] == [(0.5, "payload"),
                                                           (1.5, "mocap_dropout")]
    daemon = DaemonConfig().with_overrides({"zenoh": {"prefix": "lab/arm1"}})
    assert parse_sim({}, daemon).zenoh.prefix == "lab/arm1"  # the daemon's, with or without
    assert parse_sim({"zenoh": {"mode": "client"}}, daemon).zenoh.prefix == "lab/arm1"
    bad = [
        ({"colour": 1}, "colour: unknown key"),
        ({"can": {"channel": "x"}}, "can: comes from the daemon's configuration"),
        ({"plant": "cosserat"}, "plant: must be one of 'pcc', 'rod'"),
        ({"mocap": {"rate": 100}}, "mocap.rate: unknown key"),
        ({"mocap": {"rate_hz": -5}}, "mocap.rate_hz: must be > 0, got -5"),
        ({"valves": {"tau_s": "fast"}}, "valves.tau_s: expected a number, got string"),
        ({"zenoh": {"prefix": "x"}}, "zenoh.prefix: comes from the daemon"),
        ({"zenoh": {"listen": ["tcp/nowhere"]}}, "zenoh.listen[0]: must be tcp/HOST:PORT"),
        ({"zenoh": {"mode": "router", "connect": [], "listen": []}},
         "zenoh.listen: zenoh.connect is empty too"),
        ({"faults": [{"at_s": 1.0, "fault": "explode"}]}, "faults[0]: unknown fault"),
        ({"faults": [{"at_s": 1.0, "fault": "payload", "kg": 5}]}, "faults[0]: payload.kg"),
        ({"faults": [{"fault": "payload", "kg": 0.1}]}, "faults[0]: needs at_s and fault"),
        ({"faults": [{"at_s": 0, "fault": "status"}]}, "faults[0]: 'status' changes nothing"),
        ({"faults": {"at_s": 0}}, "faults: expected an array"),
        ({"faults": [{"at_s": -1, "fault": "clear"}]}, "faults[0].at_s: must be >= 0, got -1"),
    ]
    for data, match in bad:
        with pytest.raises(ConfigError) as e:
            parse_sim(data, daemon)
        assert any(match in m for m in e.value.errors), (data, e.value.errors)
    path.write_text("[mocap\n")
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_sim_config(daemon, path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_sim_config(daemon, tmp_path / "missing.toml")


def test_plant_refuses_transports_it_cannot_open() -> None:
    import can

    from softarmd.wire.session import SessionError

    cfg = SimConfig(can=CanConfig(interface="socketcan", channel="no-such-can9"))
    with pytest.raises(can.CanInitializationError, match="no-such-can9"):
        VirtualPlant(cfg)
    cfg = replace(SimConfig(can=CanConfig(channel=channel())),
                  zenoh=ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",),
                                    listen=()))
    with pytest.raises(SessionError, match="cannot open zenoh session"):
        VirtualPlant(cfg)


# ---- the process -----------------------------------------------------------------------------

def _lines(proc: subprocess.Popen) -> queue.Queue:
    q: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _next_json(q: queue.Queue, event: str, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        line = q.get(timeout=left)
        if line is None:
            break
        obj = json.loads(line)
        if obj.get("event") == event:
            return obj
    raise AssertionError(f"no {event!r} line from softarm-sim")


@pytest.mark.parametrize(("sig", "plant"), [(signal.SIGTERM, "pcc"), (signal.SIGINT, "rod")])
def test_process_publishes_answers_faults_and_exits_0_on_signal(tmp_path: Path, sig,
                                                                plant: str) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    daemon_toml = tmp_path / "softarm.toml"
    daemon_toml.write_text('[can]\nchannel = "in-process-only"\n')
    router = open_session(DAEMON_CONFIG, listen=[ep])
    keys = WireKeys()
    log = PoseLog(router, keys)
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bus.main", "--config", str(daemon_toml), "--connect", ep,
         "--payload-g", "25", "--duration", "60", "--plant", plant,
         "--publication-log", str(tmp_path / "publications.npy")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = _lines(proc)
        ready = _next_json(lines, "ready")
        assert ready["payload_kg"] == 0.025 and ready["connect"] == [ep]
        assert ready["plant"] == plant
        assert ready["can"] == "virtual:in-process-only"
        assert wait_until(lambda: log.count("seg2") >= 10, 10.0)
        reply = call_fault(router, keys.prefix, "status")
        assert reply.ok and reply.data["payload_kg"] == 0.025
        assert not call_fault(router, keys.prefix, "payload", kg=-1).ok
        if sig == signal.SIGTERM:  # the command-line client, once
            tool = [sys.executable, "-m", "sim_bus.main", "fault", "--config", str(daemon_toml),
                    "--connect", ep]
            done = subprocess.run([*tool, "mocap_freeze", '{"on": true}'], cwd=REPO,
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, done.stderr
            assert json.loads(done.stdout)["data"]["mocap_freeze"] is True
            done = subprocess.run([*tool, "payload", '{"kg": 5}'], cwd=REPO,
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode == 1 and "payload.kg" in json.loads(done.stdout)["reason"]
        proc.send_signal(sig)
        assert proc.wait(timeout=15) == 0, proc.stderr.read()
        out = _next_json(lines, "exit")
        assert out["signal"] == sig and out["ticks"] > 0 and out["mocap_frames_published"] > 0
        pubs = np.load(tmp_path / "publications.npy")
        assert pubs.shape == (out["mocap_frames_published"], 2), pubs.shape
        assert np.all(pubs[:, 1] >= pubs[:, 0])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        router.close()


@pytest.mark.parametrize(("args", "message"), [
    (["--can", "vcan0"], "--can: expected INTERFACE:CHANNEL"),
    (["--can", "udp_multicast:x"], "multicast"),
    (["--payload-g", "5000"], "payload_kg: must be <= 1, got 5.0"),
    (["--connect", "nowhere"], "zenoh.connect[0]"),
    (["--duration", "-1"], "--duration: must be a positive number"),
    (["--config", "/nonexistent/softarm.toml"], "cannot read"),
    (["fault", "payload", "{nope"], "fields: not JSON"),
    (["fault", "payload", "[1]"], "fields: expected a JSON object"),
    (["fault", "status", "--connect", "tcp/127.0.0.1:1"], "cannot open zenoh session"),
])
def test_process_refuses_bad_arguments_with_exit_2(args: list[str], message: str,
                                                   capsys) -> None:
    from sim_bus.main import main

    assert main(args) == 2  # refused before any bus, session or signal handler is touched
    assert message in capsys.readouterr().err
