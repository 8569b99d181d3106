"""The shipped access-control example, live, with the project's own parts in every role.

The daemon side is a session opened from softarmd/config/zenoh-acl-example.json5 (in the file's
router mode and in the peer mode the daemon's default config opens it with) carrying the
daemon's MocapSubscriber, CommandServer and TelemetryPublisher. Users connect as clients with
user/password authentication: the mocap user with sim_bus's MocapPublisher (declared
publishers), operators and viewers with softarmctl and with subscribers, publishers and
queryables of their own, as an attacker would.
"""

import json
import threading
import time

import numpy as np
import pytest
import zenoh
from support import free_port, wait_until

from sim_bus.mocap_publisher import MocapPublisher
from softarmd.cli.softarmctl import EXIT_NO_REPLY, EXIT_OK
from softarmd.cli.softarmctl import main as softarmctl
from softarmd.wire.commands import Arm, Reply, Status
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import MocapSubscriber
from softarmd.wire.rpc import CommandClient, CommandServer, NoReplyError
from softarmd.wire.session import ACL_EXAMPLE_CONFIG, CLIENT_CONFIG, SessionError, open_session
from softarmd.wire.telemetry import TelemetryPublisher

KEYS = WireKeys()  # the example is written for the default prefix
USERS = {"operator": "op-secret", "viewer": "view-secret", "mocap": "mocap-secret"}
FRAMES = 10
SETTLE_S = 0.3  # time for a (wrongly) permitted sample or declaration to show up
DAEMON_STATUS = {"state": "IDLE", "from": "daemon"}


class AclRig:
    """The daemon's session under the ACL, with its real subscribers and command server."""

    def __init__(self, tmp_path, mode: str) -> None:
        creds = tmp_path / "credentials.txt"
        creds.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
        creds.chmod(0o600)
        self.tmp_path = tmp_path
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_session(
            ACL_EXAMPLE_CONFIG, listen=[self.endpoint], mode=mode,
            overrides={"transport/auth/usrpwd/dictionary_file": str(creds)})
        self.calls: list = []
        self._lock = threading.Lock()
        self.mocap = MocapSubscriber(self.session, KEYS, stale_s=1.0)
        self.server = CommandServer(self.session, KEYS, self._handle)
        self.publisher = TelemetryPublisher(self.session, KEYS)
        self._opened: list = []

    def _handle(self, cmd):
        with self._lock:
            self.calls.append(cmd)
        return Reply(True, "", DAEMON_STATUS)

    def connect(self, user: str | None, password: str | None = None):
        auth = {} if user is None else {
            "transport/auth/usrpwd": {"user": user, "password": password or USERS[user]}}
        s = open_session(CLIENT_CONFIG, connect=[self.endpoint], overrides=auth)
        self._opened.append(s)
        return s

    def client_config(self, user: str) -> str:
        """A softarmctl --config file with this user's credentials."""
        path = self.tmp_path / f"zenoh-{user}.json5"
        path.write_text(json.dumps({
            "mode": "client", "connect": {"endpoints": [self.endpoint]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": user, "password": USERS[user]}}}}))
        return str(path)

    def close(self) -> None:
        for s in self._opened:
            s.close()
        for part in (self.server, self.publisher, self.mocap):
            part.close()
        self.session.close()


@pytest.fixture(params=["router", "peer"])
def rig(request, tmp_path):
    r = AclRig(tmp_path, request.param)
    try:
        yield r
    finally:
        r.close()


def publish_frames(pub: MocapPublisher, n: int = FRAMES) -> None:
    nb = len(pub.bodies)
    q = np.tile([0.0, 1.0, 0.0, 0.0], (nb, 1))
    for i in range(n):
        pos = np.zeros((nb, 3))
        pos[:, 2] = -0.1 * np.arange(nb) + 1e-4 * i
        pub.publish(pos, q, time.time_ns())
        time.sleep(0.01)


def test_the_declared_mocap_publisher_is_delivered_to_the_daemon(rig):
    pub = MocapPublisher(rig.connect("mocap"), KEYS)
    time.sleep(SETTLE_S)  # the publisher learns of the daemon's subscribers
    publish_frames(pub)
    assert wait_until(lambda: (rig.mocap.received_counts() == FRAMES).all())
    pub.close()


@pytest.mark.parametrize("user", ["operator", "viewer"])
def test_only_the_mocap_user_may_publish_poses(rig, user):
    rogue = MocapPublisher(rig.connect(user), KEYS)
    time.sleep(SETTLE_S)
    publish_frames(rogue, 3)
    rig.connect(user).put(KEYS.mocap(KEYS.bodies[0]), b"{}")
    time.sleep(SETTLE_S)
    assert (rig.mocap.received_counts() == 0).all()
    assert sum(rig.mocap.decoder.rejected.values()) == 0  # nothing arrived at all
    rogue.close()


@pytest.mark.parametrize("user", ["operator", "viewer", "mocap"])
def test_no_user_can_spoof_the_daemons_outputs(rig, user):
    watcher = rig.connect("viewer")
    seen: list[str] = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            seen.append(sample.payload.to_bytes().decode())

    subs = [watcher.declare_subscriber(k, on_sample)
            for k in (KEYS.telemetry, KEYS.status, KEYS.events_all)]
    spoofer = TelemetryPublisher(rig.connect(user), KEYS)
    time.sleep(SETTLE_S)
    for _ in range(3):
        spoofer.publish_telemetry({"t": -1.0, "state": "SPOOFED"})
        spoofer.publish_status({"state": "SPOOFED"})
        spoofer.publish_event("fault", "SPOOFED", {})
    time.sleep(SETTLE_S)
    with lock:
        assert not any("SPOOFED" in s for s in seen), seen
    # The watcher does receive the daemon's own outputs.
    assert wait_until(lambda: (rig.publisher.publish_status({"state": "IDLE"}), bool(seen))[1])
    spoofer.close()
    for s in subs:
        s.undeclare()


@pytest.mark.parametrize("user", ["operator", "viewer", "mocap"])
def test_no_user_can_answer_commands_in_the_daemons_place(rig, user):
    rogue_calls: list = []
    rogue = CommandServer(rig.connect(user), KEYS,
                          lambda cmd: rogue_calls.append(cmd) or Reply(True, "", {"from": user}))
    # And one on exactly cmd/status (an ACL key that is a superset of cmd/status, cmd/**, is
    # not matched by a rule on cmd/status).
    exact = rig.connect(user).declare_queryable(KEYS.cmd("status"),
                                                lambda q: rogue_calls.append(q.key_expr))
    time.sleep(SETTLE_S)
    try:
        operator = CommandClient(rig.connect("operator"), KEYS)
        viewer = CommandClient(rig.connect("viewer"), KEYS)
        for client in (operator, viewer):
            assert client.call("status").data == DAEMON_STATUS
        assert operator.call("arm").data == DAEMON_STATUS
        # Asked of every queryable, not only the best match, the answers are still the daemon's.
        for asker in ("operator", "viewer"):
            replies = rig.connect(asker).get(KEYS.cmd("status"), payload=b'{"v": 1}',
                                             target=zenoh.QueryTarget.ALL, timeout=1.0)
            answers = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
            assert answers and all(a.get("data") == DAEMON_STATUS for a in answers), answers
        time.sleep(SETTLE_S)  # a rogue queryable that got a query would have been called
        assert rogue_calls == []
    finally:
        exact.undeclare()
        rogue.close()


def test_softarmctl_in_each_role(rig, capsys):
    def ctl(user, *argv):
        return softarmctl(["--config", rig.client_config(user), "--timeout", "1", *argv])

    assert ctl("operator", "arm") == EXIT_OK
    assert ctl("operator", "status") == EXIT_OK
    assert ctl("viewer", "status") == EXIT_OK
    assert ctl("viewer", "arm") == EXIT_NO_REPLY  # denied: the query never reaches the daemon
    assert ctl("viewer", "estop") == EXIT_NO_REPLY
    assert ctl("mocap", "status") == EXIT_NO_REPLY
    assert rig.calls == [Arm(), Status(), Status()]
    capsys.readouterr()


def test_viewers_observe_the_daemons_telemetry(rig):
    received: list[int] = []
    viewer = rig.connect("viewer")
    sub = viewer.declare_subscriber(KEYS.telemetry, lambda s: received.append(1))
    assert wait_until(
        lambda: (rig.publisher.publish_telemetry({"t": 0.0}), bool(received))[1])
    sub.undeclare()


def test_unauthenticated_or_wrong_password_cannot_connect(rig):
    with pytest.raises(SessionError):
        rig.connect(None)
    with pytest.raises(SessionError):
        rig.connect("operator", "wrong")
    with pytest.raises(SessionError):
        rig.connect("intruder", "op-secret")


def test_viewer_commands_other_than_status_never_reach_the_daemon(rig):
    viewer = CommandClient(rig.connect("viewer"), KEYS)
    with pytest.raises(NoReplyError):
        viewer.call("arm", timeout_s=1.0)
    assert rig.calls == []
