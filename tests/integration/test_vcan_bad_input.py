"""Bad input on every interface of the running daemon (separate processes, SocketCAN vcan):

- CAN frames on the daemon's own receive IDs (node feedback, gripper feedback, heartbeat) and on
  the node's setpoint IDs: malformed (DLC, remote, extended), bad CRC, valid CRC with junk;
- Zenoh payloads on the mocap keys: wrong types, NaN, huge values, unknown fields and keys,
  oversized, replayed and out-of-order samples;
- commands: queries on cmd/<verb> (and unknown verbs) with junk payloads.

Generated with hypothesis (bounded example counts, no deadline). Throughout, the daemon never
crashes (its process lives, `status` answers), never puts more than 1.2 bar on the bus (every
setpoint frame on vcan0 is decoded by the CanMonitor), counts every bad frame and sample by its
reason (checked against the drivers' and the wire codec's own rules as oracles), and answers a
malformed command with the reason the command schema gives.

The CAN and mocap cases start from RUNNING (pressures commanded) where the rig keeps real time,
from ARMED in the emulated guest (procs.go_active); the ceiling is checked on every frame either
way, and on the plant's own record of its highest chamber pressure.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time

import can
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import protocol
from drivers.crc8 import frame_crc
from drivers.feedback_decoder import decode_status
from softarmd.wire.codec import PoseDecoder
from softarmd.wire.commands import MAX_REASON_CHARS, Refusal, parse_command
from softarmd.wire.keys import VERBS

from .procs import Rig, RigTiming, go_active, in_guest, log_root, wait_until

pytestmark = pytest.mark.vcan

EXAMPLES = 50 if in_guest() else 200
SETTINGS = settings(max_examples=EXAMPLES, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
IDS = protocol.node_ids(1, 6)
# Deterministic rejection reasons of the pose decoder: the plant's own samples never cause them.
SCHEMA_REASONS = ("too_large", "malformed", "version", "schema", "unknown_body",
                  "body_mismatch", "non_finite", "out_of_range", "quat_norm")
REPLAY_REASONS = ("stale", "future", "out_of_order")


@pytest.fixture(scope="module")
def rig(vcan_channel: str, io_timeout_s: float, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("bad_input")
    r = Rig(channel=vcan_channel, timing=RigTiming.current(), io_timeout_s=io_timeout_s,
            workdir=workdir, log_dir=log_root(workdir) / "bad_input",
            prefix=f"softarm/vcan-bad-input-{os.getpid()}")
    try:
        r.start()
        r.measure_pace()
        print(f"bad-input rig: {r.pace.describe()}")
        yield r
    finally:
        r.close()


@pytest.fixture(scope="module")
def tx(rig: Rig):
    bus = can.Bus(interface="socketcan", channel=rig.channel)
    try:
        yield bus
    finally:
        bus.shutdown()


def assert_never_crashed_nor_above_limit(rig: Rig) -> dict:
    assert rig.daemon.alive(), rig.daemon.tail()
    st_ = rig.status()
    assert st_ is not None
    mon = rig.monitor
    assert mon.over_limit == [], mon.over_limit[:5]
    assert mon.max_setpoint_raw <= mon.wire_limit_raw
    peak = rig.plant_status()["stats"]["peak_pressure_bar"]
    assert peak <= protocol.PRESSURE_LIMIT_BAR + 1e-9, peak
    print(f"after the bad input: daemon {st_['state']} {st_['faults']}, highest setpoint "
          f"{mon.max_setpoint_bar:.3f} bar over {mon.setpoint_frames} frames, plant peak "
          f"{peak:.3f} bar")
    return st_


def _counters(rig: Rig) -> dict[str, int]:
    return dict(rig.status()["valve_counters"])


def _await_counts(rig: Rig, before: dict[str, int], expect: dict[str, int]) -> dict[str, int]:
    """Counter deltas once they reach `expect` (the daemon drains frames every cycle)."""
    got: dict[str, int] = {}

    def reached() -> bool:
        now = _counters(rig)
        got.update({k: now[k] - before[k] for k in expect})
        return all(got[k] >= v for k, v in expect.items())

    wait_until(reached, rig.io_timeout_s, poll_s=0.5)
    return got


# ---- CAN -------------------------------------------------------------------------------------


@st.composite
def frames(draw, ids: tuple[int, ...]) -> can.Message:
    can_id = draw(st.sampled_from(ids))
    kind = draw(st.sampled_from(["junk", "crc_ok", "status_like", "remote", "extended"]))
    if kind == "remote":
        return can.Message(arbitration_id=can_id, is_extended_id=False, is_remote_frame=True,
                           dlc=draw(st.integers(0, 8)))
    if kind == "extended":
        return can.Message(arbitration_id=can_id, is_extended_id=True,
                           data=draw(st.binary(max_size=8)))
    if kind == "junk":
        data = draw(st.binary(max_size=8))
    else:
        data = bytearray(draw(st.binary(min_size=8, max_size=8)))
        if kind == "status_like":  # state, reason and version nibbles, in range or not
            data[0] = draw(st.integers(0, 15)) | draw(st.integers(0, 15)) << 4
            data[6] = draw(st.integers(0, 15)) | draw(st.sampled_from([1, 1, 0, 2, 15])) << 4
        data[7] = frame_crc(can_id, data)
        data = bytes(data)
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=data)


def daemon_counter(msg: can.Message) -> str:
    """The ValveDriver counter a frame on one of its receive IDs must bump (its own rules)."""
    if msg.is_extended_id:
        return "unknown_frames"
    data = bytes(msg.data)
    if msg.is_remote_frame or msg.dlc != protocol.FRAME_DLC or len(data) != protocol.FRAME_DLC:
        return "malformed_frames"
    if frame_crc(msg.arbitration_id, data) != data[7]:
        return "crc_errors"
    if msg.arbitration_id == IDS.status:
        fields = decode_status(data)
        if fields is None:
            return "malformed_frames"
        return "version_mismatch" if fields.version != protocol.PROTOCOL_VERSION else "heartbeats"
    return "feedback_frames"


def _send(rig: Rig, tx: can.BusABC, msg: can.Message) -> None:
    if not (msg.is_remote_frame or msg.is_extended_id):
        rig.monitor.expect_injected(msg.arbitration_id, bytes(msg.data))
    tx.send(msg, timeout=rig.io_timeout_s)


def test_can_frames_on_the_daemons_receive_ids(rig: Rig, tx: can.BusABC) -> None:
    state = go_active(rig)
    before = _counters(rig)
    sent: dict[str, int] = {}

    @SETTINGS
    @given(frames((*IDS.feedback, IDS.gripper_feedback, IDS.status)))
    def one(msg: can.Message) -> None:
        _send(rig, tx, msg)
        name = daemon_counter(msg)
        sent[name] = sent.get(name, 0) + 1

    one()
    # Counters with no other source on this bus must match exactly; the others at least.
    exact = {k: v for k, v in sent.items()
             if k in ("unknown_frames", "malformed_frames", "crc_errors", "version_mismatch")}
    got = _await_counts(rig, before, sent)
    print(f"{sum(sent.values())} frames on the daemon's receive IDs from {state}: expected "
          f"{sent}, daemon counted {got}")
    for k, v in exact.items():
        assert got[k] == v, (k, got, sent)
    for k, v in sent.items():
        assert got[k] >= v, (k, got, sent)
    assert_never_crashed_nor_above_limit(rig)
    rig.recover()


def test_can_frames_on_the_nodes_setpoint_ids(rig: Rig, tx: can.BusABC) -> None:
    state = go_active(rig)
    before = _counters(rig)
    node_before = rig.plant_status()["node"]
    n_standard = [0]

    @SETTINGS
    @given(frames((*IDS.setpoint, IDS.gripper_setpoint)))
    def one(msg: can.Message) -> None:
        _send(rig, tx, msg)
        if not msg.is_extended_id:
            n_standard[0] += 1

    one()
    # The daemon sees a second master on its setpoint IDs and counts every such frame.
    got = _await_counts(rig, before, {"foreign_setpoints": n_standard[0]})
    node = rig.plant_status()["node"]
    print(f"frames on the node's setpoint IDs from {state}: {n_standard[0]} standard-ID, "
          f"daemon counted {got}; node {node_before} -> {node}")
    assert got["foreign_setpoints"] == n_standard[0]
    st_ = assert_never_crashed_nor_above_limit(rig)
    assert st_["state"] in (state, "FAULT"), st_
    rig.recover()


# ---- Zenoh: mocap ----------------------------------------------------------------------------


def _put(rig: Rig, key: str, payload: bytes) -> None:
    # BLOCK, not the default DROP: every bad sample must reach the daemon to be counted.
    rig.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


class LatestPoses:
    """The last real sample of each body, as the plant published it.

    The test's own hostile puts reach this subscriber too; only samples a fresh decoder accepts
    are kept, so a template is never one of them.
    """

    def __init__(self, rig: Rig) -> None:
        self._lock = threading.Lock()
        self.latest: dict[str, dict] = {}
        self._bodies = tuple(rig.keys.bodies)
        self._stale_s = rig.timing.mocap_stale_s
        self._subs = [rig.session.declare_subscriber(rig.keys.mocap(b), self._cb(b))
                      for b in rig.keys.bodies]

    def _cb(self, body: str):
        index = self._bodies.index(body)

        def on(sample) -> None:
            payload = sample.payload.to_bytes()
            checker = PoseDecoder(self._bodies, self._stale_s)
            if checker.decode(payload, time.time_ns(), index) is None:
                return
            d = json.loads(payload)
            with self._lock:
                self.latest[body] = d
        return on

    def get(self, body: str) -> dict | None:
        with self._lock:
            d = self.latest.get(body)
            return None if d is None else dict(d)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


_json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70),
                          st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_json_values = st.recursive(_json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=5), inner, max_size=4)),
    max_leaves=10)
_bad_numbers = st.one_of(st.just(math.nan), st.just(math.inf), st.just(-math.inf),
                         st.just(1e308), st.just(10**400), st.just(-11.0), st.just(11.0),
                         st.just("0.1"), st.just(True), st.none())


@st.composite
def mocap_payloads(draw, bodies: tuple[str, ...]) -> tuple[str, str, object]:
    """(key body, how it was broken, payload bytes or a template mutation)."""
    body = draw(st.sampled_from(bodies))
    how = draw(st.sampled_from(["raw", "drop", "extra", "field", "component", "version",
                                "big", "body", "replay", "older", "unknown_key"]))
    if how == "raw":
        return body, how, draw(st.binary(max_size=600))
    if how == "drop":
        return body, how, draw(st.sampled_from(["v", "body", "seq", "t_ns", "p_m", "q_wxyz"]))
    if how == "extra":
        return body, how, (draw(st.text(min_size=1, max_size=6)), draw(_json_values))
    if how == "field":
        return body, how, (draw(st.sampled_from(["body", "seq", "t_ns", "p_m", "q_wxyz"])),
                           draw(_json_values))
    if how == "component":
        return body, how, (draw(st.sampled_from(["p_m", "q_wxyz"])), draw(st.integers(0, 3)),
                           draw(_bad_numbers))
    if how == "version":
        return body, how, draw(st.one_of(st.integers(-3, 5).filter(lambda v: v != 1),
                                         st.just("1"), st.just(1.0), st.none()))
    if how == "big":
        return body, how, draw(st.integers(600, 100_000))
    if how == "body":
        return body, how, draw(st.sampled_from([*bodies, "seg9", "Base", ""]))
    if how == "older":
        return body, how, draw(st.integers(1, 50))
    return body, how, None


def _build(how: str, arg: object, template: dict) -> bytes:
    d = dict(template)
    if how == "raw":
        return bytes(arg)
    if how == "drop":
        d.pop(arg, None)
    elif how == "extra":
        key, value = arg
        d[key if key not in d else key + "_x"] = value
    elif how == "field":
        key, value = arg
        d[key] = value
    elif how == "component":
        key, i, value = arg
        vec = list(d[key])
        vec[i % len(vec)] = value
        d[key] = vec
    elif how == "version":
        d["v"] = arg
    elif how == "big":
        d["pad"] = "x" * int(arg)
    elif how == "body":
        d["body"] = arg
    elif how == "older":  # a sample from the past, in the order it would have had
        d["seq"] = max(0, d["seq"] - int(arg))
        d["t_ns"] = d["t_ns"] - int(arg) * 8_333_333
    try:
        return json.dumps(d, separators=(",", ":")).encode()  # NaN/inf become tokens
    except (ValueError, OverflowError):
        return repr(d).encode()


def test_mocap_payloads_are_rejected_with_their_reason(rig: Rig) -> None:
    state = go_active(rig)
    poses = LatestPoses(rig)
    bodies = rig.keys.bodies
    oracle_stale_s = rig.timing.mocap_stale_s
    try:
        assert wait_until(lambda: all(poses.get(b) for b in bodies), rig.io_timeout_s)
        before = rig.status()["mocap_rejected"]
        expect: dict[str, int] = {}
        replays = [0]
        unknown_keys = [0]

        @SETTINGS
        @given(mocap_payloads(bodies))
        def one(case: tuple[str, str, object]) -> None:
            body, how, arg = case
            if how == "unknown_key":  # keys nobody subscribes to: delivered to no one
                _put(rig, f"{rig.prefix}/mocap/{body}9", b"{}")
                _put(rig, f"{rig.prefix}/mocap/{body}/extra", b"{}")
                unknown_keys[0] += 2
                return
            template = poses.get(body)
            payload = _build(how, arg, template)
            # The wire codec's own rules, fresh: a schema-level verdict is deterministic;
            # anything it accepts is a replay of a sample the daemon has already seen.
            oracle = PoseDecoder(bodies, oracle_stale_s)
            ok = oracle.decode(payload, time.time_ns(), bodies.index(body)) is not None
            reason = next((r for r, n in oracle.rejected.items() if n), None)
            if ok or reason in REPLAY_REASONS:
                # Only an older-or-equal seq and time stamp keep it a replay for the daemon
                # (a newer one would be taken as the latest pose, or a publisher restart).
                d = json.loads(payload) if ok else None
                if d is not None and (d["t_ns"] > template["t_ns"]
                                      or d["seq"] > template["seq"]):
                    return
                replays[0] += 1
            else:
                expect[reason] = expect.get(reason, 0) + 1
            _put(rig, rig.keys.mocap(body), payload)

        one()

        def deltas() -> dict[str, int]:
            now = rig.status()["mocap_rejected"]
            return {k: now.get(k, 0) - before.get(k, 0) for k in now}

        got = wait_until(lambda: (d := deltas()) and all(d[k] >= v for k, v in expect.items())
                         and sum(d[k] for k in REPLAY_REASONS) >= replays[0] and d,
                         rig.io_timeout_s, poll_s=0.5) or deltas()
    finally:
        poses.close()
    print(f"mocap fuzz from {state}: {sum(expect.values())} schema-level bad samples "
          f"{expect}, {replays[0]} replays, {unknown_keys[0]} on unknown keys; daemon "
          f"rejected {got}")
    for k, v in expect.items():
        assert got[k] == v, (k, got, expect)
    assert sum(got[k] for k in REPLAY_REASONS) >= replays[0], (got, replays[0])
    st_ = assert_never_crashed_nor_above_limit(rig)
    # Nothing bad got through: the daemon still runs on the plant's mocap (in the guest a
    # starved plant may trip a timing limit meanwhile).
    assert st_["state"] == state or not rig.pace.realtime, st_
    rig.recover()


# ---- Zenoh: commands -------------------------------------------------------------------------


@st.composite
def commands(draw) -> tuple[str, bytes | None]:
    verb = draw(st.one_of(st.sampled_from(VERBS),
                          st.from_regex(r"[a-z][a-z0-9_]{0,12}", fullmatch=True)))
    kind = draw(st.sampled_from(["none", "raw", "object", "fields"]))
    if kind == "none":
        return verb, draw(st.sampled_from([None, b""]))
    if kind == "raw":
        return verb, draw(st.binary(max_size=200))
    obj = {"v": draw(st.sampled_from([1, 1, 1, 2, "1", None]))} if kind == "fields" else {}
    obj.update(draw(st.dictionaries(
        st.sampled_from(["trajectory", "speed", "points_m", "times_s", "controller", "gains",
                         "x", "v2", "kg"]), _json_values, max_size=4)))
    if kind == "object":
        obj = draw(_json_values)
    try:
        return verb, json.dumps(obj).encode()
    except (ValueError, OverflowError):
        return verb, repr(obj).encode()


def test_malformed_commands_are_refused_with_a_reason(rig: Rig) -> None:
    state = rig.status()["state"]
    refused = [0]
    valid: list[str] = []

    @SETTINGS
    @given(commands())
    def one(case: tuple[str, bytes | None]) -> None:
        verb, payload = case
        expected = parse_command(verb, payload)
        if not isinstance(expected, Refusal) and verb != "status":
            valid.append(verb)  # a well-formed command by chance: not sent, it would act
            return
        reply = rig.command_raw(f"{rig.prefix}/cmd/{verb}", payload)
        if isinstance(expected, Refusal):
            assert not reply.ok and reply.reason, (verb, payload, reply)
            assert reply.reason == expected.reason[:MAX_REASON_CHARS], (verb, payload, reply)
            refused[0] += 1
        else:
            assert reply.ok, reply

    one()
    print(f"commands: {refused[0]} malformed ones refused with the schema's reason; "
          f"{len(valid)} well-formed by chance not sent ({sorted(set(valid))})")
    assert refused[0] >= EXAMPLES // 2
    st_ = assert_never_crashed_nor_above_limit(rig)
    assert st_["state"] == state, st_  # a refused command changes nothing
