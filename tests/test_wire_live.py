"""Live loopback tests: two Zenoh sessions on tcp/127.0.0.1:<free port>, bounded waits."""

import json
import threading
import time
import tracemalloc
from concurrent.futures import Future

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import free_port, wait_until

from sim_bus.mocap_publisher import MocapPublisher
from softarmd.wire.commands import Arm, Reply, RunStar, SetGains
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import MocapSubscriber
from softarmd.wire.rpc import (
    STATUS_RATE_PER_SESSION,
    CommandClient,
    CommandServer,
    NoReplyError,
    RateLimiter,
)
from softarmd.wire.session import (
    CLIENT_CONFIG,
    DAEMON_CONFIG,
    SessionError,
    build_config,
    open_session,
)
from softarmd.wire.telemetry import TelemetryPublisher

KEYS = WireKeys()
WAIT_S = 5.0




@pytest.fixture
def sessions():
    """(daemon session: router listening, client session connected to it)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = open_session(DAEMON_CONFIG, listen=[endpoint])
    try:
        client = open_session(CLIENT_CONFIG, connect=[endpoint])
        try:
            yield daemon, client
        finally:
            client.close()
    finally:
        daemon.close()


class Recorder:
    def __init__(self, reply=None, exc=None):
        self.calls = []
        self.reply = reply or Reply(True, "", {"state": "IDLE"})
        self.exc = exc

    def __call__(self, cmd):
        self.calls.append(cmd)
        if self.exc:
            raise self.exc
        return self.reply


def test_valid_commands_reach_the_handler_and_get_its_reply(sessions):
    daemon, client = sessions
    handler = Recorder(Reply(True, "ok", {"state": "ARMED", "x": np.zeros(2)}))
    with CommandServer(daemon, KEYS, handler) as server:
        cli = CommandClient(client, KEYS)
        assert cli.call("arm") == Reply(True, "ok", {"state": "ARMED", "x": [0.0, 0.0]})
        assert cli.call("run", trajectory="star", speed="high").ok
        assert cli.call("set_gains", gains={"alpha": 0.75}).ok
        assert handler.calls == [Arm(), RunStar("high"), SetGains((("alpha", 0.75),))]
        assert server.counts["accepted"] == 3


def test_invalid_commands_are_refused_by_the_server_and_change_nothing(sessions):
    daemon, client = sessions
    handler = Recorder()
    with CommandServer(daemon, KEYS, handler) as server:
        cli = CommandClient(client, KEYS)
        r = cli.call("set_gains", gains={"alpha": 2.0})
        assert not r.ok and "gains.alpha" in r.reason
        r = cli.call("run", trajectory="waypoints", points_m=[[0, 0, 0]], times_s=[0, 1])
        assert not r.ok and "times_s" in r.reason
        r = cli.call_raw(KEYS.cmd("arm"), b'{"v": 1, "extra": NaN}')
        assert not r.ok and "extra" in r.reason
        r = cli.call_raw(KEYS.cmd_base + "/launch", b'{"v": 1}')
        assert not r.ok and "unknown verb" in r.reason
        r = cli.call_raw(KEYS.cmd_all, b'{"v": 1}')  # a glob names no command
        assert not r.ok and "concrete" in r.reason
        assert handler.calls == []
        assert server.counts["invalid"] == 5 and server.counts["accepted"] == 0


def test_handler_failures_become_refusals_not_crashes(sessions):
    daemon, client = sessions
    cli = CommandClient(client, KEYS)
    with CommandServer(daemon, KEYS, Recorder(exc=RuntimeError("valves offline"))) as server:
        r = cli.call("arm")
        assert not r.ok and "RuntimeError: valves offline" in r.reason
        assert server.counts["errors"] == 1
    with CommandServer(daemon, KEYS, lambda cmd: "yes"):
        r = cli.call("arm")
        assert not r.ok and "expected Reply" in r.reason
    with CommandServer(daemon, KEYS, lambda cmd: Reply(True, "", {"obj": object()})):
        r = cli.call("status")
        assert not r.ok and "JSON" in r.reason
    # The server keeps answering after all of that.
    with CommandServer(daemon, KEYS, Recorder()):
        assert cli.call("status").ok


def test_client_refuses_unsendable_input_and_times_out_without_server(sessions):
    _, client = sessions
    cli = CommandClient(client, KEYS)
    with pytest.raises(ValueError, match="unknown command verb"):
        cli.call("launch")
    with pytest.raises(ValueError, match="non-finite"):
        cli.call("set_gains", gains={"alpha": float("nan")})
    t0 = time.monotonic()
    with pytest.raises(NoReplyError):
        cli.call("status", timeout_s=0.5)
    assert time.monotonic() - t0 < WAIT_S  # bounded: never hangs


def frame(i: int):
    p = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, -0.15], [0.02, 0.0, -0.3]]) + 1e-4 * i
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    return p, q


def publish_until_received(sub: MocapSubscriber, pub: MocapPublisher, nb: int) -> tuple:
    """Publish frames until the subscription is live (declarations propagate asynchronously),
    then stop and wait for the last one to land: (frames sent, the last one's stamp, the
    subscriber's pos, quat, t_ns, seq)."""
    pos, quat = np.zeros((nb, 3)), np.zeros((nb, 4))
    t_ns, seq = np.zeros(nb, np.int64), np.zeros(nb, np.int64)

    def seq_now():
        sub.read_into(pos, quat, t_ns, seq)
        return seq.copy()

    n, t_last, deadline = 0, 0, time.monotonic() + WAIT_S
    while (seq_now() < 0).any() and time.monotonic() < deadline:
        p, q = frame(n)
        t_last = time.time_ns()
        pub.publish(p, q, t_last)
        n += 1
        time.sleep(0.002)
    assert wait_until(lambda: (seq_now() == n - 1).all()), sub.decoder.rejected
    return n, t_last, pos, quat, t_ns, seq


def test_mocap_publisher_to_subscriber(sessions):
    daemon, client = sessions
    nb = len(KEYS.bodies)
    with (
        MocapSubscriber(daemon, KEYS, KEYS.bodies, stale_s=0.5) as sub,
        MocapPublisher(client, KEYS, KEYS.bodies) as pub,
    ):
        pos, quat = np.zeros((nb, 3)), np.zeros((nb, 4))
        t_ns, seq = np.zeros(nb, np.int64), np.zeros(nb, np.int64)
        rx, lat = np.zeros(nb, np.int64), np.zeros(nb, np.int64)
        sub.read_into(pos, quat, t_ns, seq)
        assert (seq == -1).all() and (quat[:, 0] == 1).all()  # nothing received yet

        n, t_last, *_ = publish_until_received(sub, pub, nb)
        assert pub.next_seq == (n,) * nb
        sub.read_into(pos, quat, t_ns, seq, out_rx_mono_ns=rx, out_latency_ns=lat)
        np.testing.assert_array_equal(pos, frame(n - 1)[0])
        assert (t_ns == t_last).all()
        assert (rx > 0).all() and (rx <= time.monotonic_ns()).all()
        assert (lat >= 0).all()  # same host, same clock
        # The bodies' subscriptions go live one by one: frames sent before the last of them
        # reach only some bodies (partial frames; the last frame sent is whole). Nothing else
        # may be rejected.
        rejected = dict(sub.decoder.rejected)
        assert rejected.pop("partial_frame") < n and sum(rejected.values()) == 0, rejected

        # A stale frame is rejected with its reason and leaves the latest pose untouched.
        p, q = frame(999)
        pub.publish(p, q, time.time_ns() - 10**9)
        assert wait_until(lambda: sub.decoder.rejected["stale"] == nb)
        sub.read_into(pos, quat, t_ns, seq)
        assert (seq == n - 1).all()
        np.testing.assert_array_equal(pos, frame(n - 1)[0])

        # Garbage on a mocap key is counted, never raised in the callback.
        client.put(KEYS.mocap("seg1"), b"\x00garbage")
        client.put(KEYS.mocap("seg1"), json.dumps({"v": 1, "body": "base"}).encode())
        assert wait_until(lambda: sub.decoder.rejected["malformed"] == 1)
        assert wait_until(lambda: sub.decoder.rejected["schema"] == 1)
        counts = sub.received_counts()
        assert (counts >= 1).all() and (counts <= n).all()


def test_read_into_does_not_allocate(sessions):
    daemon, _ = sessions
    with MocapSubscriber(daemon, KEYS, KEYS.bodies) as sub:
        nb = len(KEYS.bodies)
        out = (np.zeros((nb, 3)), np.zeros((nb, 4)), np.zeros(nb, np.int64), np.zeros(nb, np.int64))
        rx = np.zeros(nb, np.int64)
        sub.read_into(*out, out_rx_mono_ns=rx)  # warm up
        tracemalloc.start()
        try:
            before = tracemalloc.get_traced_memory()[0]
            for _ in range(1000):
                sub.read_into(*out, out_rx_mono_ns=rx)
            grown = tracemalloc.get_traced_memory()[0] - before
        finally:
            tracemalloc.stop()
        assert grown < 1024  # bytes; one array per read would be >> 100 kB


def test_subscriber_and_publisher_refuse_bad_arguments(sessions):
    daemon, client = sessions
    with pytest.raises(ValueError, match="unknown body"):
        MocapSubscriber(daemon, KEYS, ["base", "tip"])
    with MocapPublisher(client, KEYS, KEYS.bodies) as pub:
        p, q = frame(0)
        with pytest.raises(ValueError, match=r"\(3, 3\)"):
            pub.publish(p[:2], q, time.time_ns())
        p[1, 2] = np.nan
        with pytest.raises(ValueError, match="seg1"):
            pub.publish(p, q, time.time_ns())
        assert pub.next_seq == (0, 0, 0)  # nothing of the bad frame went out
        pub.publish(frame(0)[0], q, time.time_ns(), mask=np.array([True, False, True]))
        assert pub.next_seq == (1, 0, 1)


def test_telemetry_status_and_events_reach_subscribers(sessions):
    daemon, client = sessions
    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append(json.loads(sample.payload.to_bytes()))

    sub = client.declare_subscriber(KEYS.prefix + "/**", on_sample)
    try:
        with TelemetryPublisher(daemon, KEYS) as tp:
            tel = {"t": 1.5, "state": "RUNNING", "x": np.array([0.01, np.nan, -0.2]), "overruns": 0}

            def publish_until_seen():
                tp.publish_telemetry(tel)
                tp.publish_status({"state": "RUNNING", "faults": []})
                tp.publish_event("fault", "chamber 3 over pressure", {"chamber": 3})
                with lock:
                    return len(got) == 3

            assert wait_until(publish_until_seen)
            with pytest.raises(TypeError, match=r"\$\.x"):
                tp.publish_telemetry({"x": object()})
            with pytest.raises(ValueError, match="event kind"):
                tp.publish_event("Bad Kind", "x")
    finally:
        sub.undeclare()
    t = got[KEYS.telemetry][0]
    assert t["v"] == 1 and t["x"] == [0.01, None, -0.2] and t["state"] == "RUNNING"
    assert isinstance(t["t_pub_ns"], int)
    assert got[KEYS.status][0]["faults"] == []
    e = got[KEYS.event("fault")][0]
    assert (e["kind"], e["message"], e["data"]) == (
        "fault",
        "chamber 3 over pressure",
        {"chamber": 3},
    )


def test_open_session_forces_multicast_off_and_applies_overrides(tmp_path):
    cfg = tmp_path / "z.json5"
    cfg.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: true } },'
        ' listen: { endpoints: ["tcp/127.0.0.1:1"] } }'
    )
    c = build_config(
        cfg, listen=["tcp/127.0.0.1:7000"], mode="client", connect="tcp/127.0.0.1:7001"
    )
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(c.get_json("mode")) == "client"
    c = build_config(overrides={"scouting/multicast/enabled": True})
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    for shipped in (DAEMON_CONFIG, CLIENT_CONFIG):
        c = build_config(shipped)
        assert json.loads(c.get_json("scouting/multicast/enabled")) is False
        assert json.loads(c.get_json("scouting/gossip/enabled")) is False


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"config_path": "/nonexistent/z.json5"}, "does not exist"),
        ({"mode": "server"}, "mode"),
        ({"listen": ["127.0.0.1:7447"]}, "endpoint"),
        ({"connect": ["tcp/"]}, "endpoint"),
        ({"overrides": {"no/such/key": 1}}, "invalid zenoh config"),
    ],
)
def test_session_config_errors_say_what_was_wrong(kwargs, match):
    with pytest.raises(SessionError, match=match):
        build_config(**kwargs)


def test_open_session_reports_an_unreachable_endpoint():
    with pytest.raises(SessionError, match="cannot open"):
        open_session(CLIENT_CONFIG, connect=[f"tcp/127.0.0.1:{free_port()}"])


def test_a_malformed_reply_is_reported_not_raised(sessions):
    daemon, client = sessions

    def rogue(query):
        query.reply(query.key_expr, b"\x00 not a reply")
        query.drop()

    q = daemon.declare_queryable(KEYS.cmd("status"), rogue)
    try:
        r = CommandClient(client, KEYS).call("status")
        assert not r.ok and "malformed reply" in r.reason
    finally:
        q.undeclare()


# -- issue 8: timeouts, deferred replies, status rate limits ------------------------------------


def _resolve_later(delay_s: float, reply: Reply) -> Future:
    fut: Future = Future()
    threading.Timer(delay_s, fut.set_result, (reply,)).start()
    return fut


def test_a_command_slower_than_the_timeout_is_a_timeout_not_a_refusal(sessions):
    daemon, client = sessions
    seen = []

    def handler(cmd):
        seen.append((cmd, time.monotonic_ns()))
        return _resolve_later(1.5, Reply(True, "", {"state": "RUNNING"}))

    with CommandServer(daemon, KEYS, handler):
        cli = CommandClient(client, KEYS)
        t0 = time.monotonic()
        with pytest.raises(NoReplyError, match="state unknown: check status"):
            cli.call("run", timeout_s=0.4, trajectory="circle")
        assert time.monotonic() - t0 < WAIT_S
        (cmd, rx_ns), = seen
        # The requester's timeout arrived with the command, as a deadline from its receipt.
        assert cmd.timeout_s == 0.4
        assert 0 < cmd.deadline_ns - rx_ns <= 400_000_000


def test_a_blocking_handler_past_the_timeout_is_a_timeout_too(sessions):
    daemon, client = sessions

    def handler(cmd):
        time.sleep(1.0)
        return Reply(True)

    with CommandServer(daemon, KEYS, handler):
        with pytest.raises(NoReplyError):
            CommandClient(client, KEYS).call("arm", timeout_s=0.3)


def test_a_deferred_reply_leaves_the_server_free_for_other_commands(sessions):
    daemon, client = sessions
    order = []

    def handler(cmd):
        if isinstance(cmd, RunStar):
            return _resolve_later(1.0, Reply(True, "", {"trajectory": "star-high"}))
        return Reply(True, "", {"state": "ESTOP"})

    with CommandServer(daemon, KEYS, handler) as server:
        cli = CommandClient(client, KEYS)
        box = []
        th = threading.Thread(target=lambda: box.append(
            cli.call("run", timeout_s=5.0, trajectory="star", speed="high")))
        th.start()
        time.sleep(0.1)
        assert cli.call("estop").data == {"state": "ESTOP"}
        order.append("estop")
        th.join(WAIT_S)
        order.append("run")
        assert box and box[0].ok and box[0].data == {"trajectory": "star-high"}
        assert order == ["estop", "run"] and server.counts["accepted"] == 2


def test_status_is_rate_limited_per_session_and_the_reply_says_so():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = open_session(DAEMON_CONFIG, listen=[endpoint])
    a = open_session(CLIENT_CONFIG, connect=[endpoint])
    b = open_session(CLIENT_CONFIG, connect=[endpoint])
    calls = []
    try:
        # A frozen clock: no refill, so the budget is exactly one second's worth.
        with CommandServer(daemon, KEYS, lambda c: calls.append(c) or Reply(True),
                           clock=lambda: 100.0) as server:
            cli = CommandClient(a, KEYS)
            budget = int(STATUS_RATE_PER_SESSION)
            replies = [cli.call("status") for _ in range(budget + 10)]
            answered = [r for r in replies if r.ok]
            limited = [r for r in replies if not r.ok]
            assert len(answered) == budget and len(calls) == budget
            assert all(r.data["rate_limited"] and "rate limited" in r.reason for r in limited)
            assert server.counts["rate_limited"] == 10
            # Another session has its own budget; other verbs are not limited.
            assert CommandClient(b, KEYS).call("status").ok
            assert cli.call("arm").ok
    finally:
        for s in (a, b, daemon):
            s.close()


@settings(max_examples=50, deadline=None)
@given(steps=st.lists(st.tuples(st.sampled_from("abc"), st.floats(0, 0.05)), max_size=300))
def test_rate_limiter_never_admits_more_than_its_rates(steps):
    lim = RateLimiter(per_source_hz=20.0, total_hz=50.0)
    now = 0.0
    admitted: dict[str, int] = {}
    for src, dt in steps:
        now += dt
        if lim.allow(src, now):
            admitted[src] = admitted.get(src, 0) + 1
    for n in admitted.values():
        assert n <= 20.0 * now + 20.0 + 1e-9  # one second of burst, then the rate
    assert sum(admitted.values()) <= 50.0 * now + 50.0 + 1e-9
    assert sum(admitted.values()) + lim.limited == len(steps)


def test_mocap_frames_reach_the_subscriber_as_one_sample_each(sessions):
    daemon, client = sessions
    nb = len(KEYS.bodies)
    got: list[bytes] = []
    spy = daemon.declare_subscriber(KEYS.mocap_frame, lambda s: got.append(s.payload.to_bytes()))
    with (
        MocapSubscriber(daemon, KEYS, KEYS.bodies, stale_s=0.5) as sub,
        MocapPublisher(client, KEYS, KEYS.bodies, frames=True) as pub,
    ):
        n, t_last, pos, _, t_ns, _ = publish_until_received(sub, pub, nb)
        np.testing.assert_array_equal(pos, frame(n - 1)[0])
        assert (t_ns == t_last).all() and sum(sub.decoder.rejected.values()) == 0
        assert wait_until(lambda: len(got) >= n)
        assert [d["body"] for d in json.loads(got[-1])] == list(KEYS.bodies)
        # A dropped body is left out of its frame and keeps its own seq.
        pub.publish(*frame(n), time.time_ns(), mask=np.array([True, False, True]))
        assert pub.next_seq == (n + 1, n, n + 1)
        assert wait_until(lambda: len(got) >= n + 1)
        assert [d["body"] for d in json.loads(got[-1])] == ["base", "seg2"]
    spy.undeclare()
