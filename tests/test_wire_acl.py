"""The shipped access-control example, live: only named users may command the daemon."""

import threading
import time

import pytest
from support import free_port, wait_until

from softarmd.wire.commands import Arm, Reply, Status
from softarmd.wire.keys import WireKeys
from softarmd.wire.rpc import CommandClient, CommandServer, NoReplyError
from softarmd.wire.session import ACL_EXAMPLE_CONFIG, CLIENT_CONFIG, SessionError, open_session
from softarmd.wire.telemetry import TelemetryPublisher

KEYS = WireKeys()  # the example is written for the default prefix
USERS = {"operator": "op-secret", "viewer": "view-secret", "mocap": "mocap-secret"}
WAIT_S = 5.0




@pytest.fixture
def acl_daemon(tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    creds.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = open_session(
        ACL_EXAMPLE_CONFIG,
        listen=[endpoint],
        overrides={"transport/auth/usrpwd/dictionary_file": str(creds)},
    )
    opened = []

    def connect(user, password=None):
        auth = (
            {} if user is None else {"transport/auth/usrpwd": {"user": user, "password": password}}
        )
        s = open_session(CLIENT_CONFIG, connect=[endpoint], overrides=auth)
        opened.append(s)
        return s

    try:
        yield daemon, connect
    finally:
        for s in opened:
            s.close()
        daemon.close()


def test_only_operators_may_command_viewers_may_only_ask_status(acl_daemon):
    daemon, connect = acl_daemon
    calls = []
    lock = threading.Lock()

    def handler(cmd):
        with lock:
            calls.append(cmd)
        return Reply(True, "", {"state": "DISARMED"})

    with CommandServer(daemon, KEYS, handler):
        operator = CommandClient(connect("operator", USERS["operator"]), KEYS)
        viewer = CommandClient(connect("viewer", USERS["viewer"]), KEYS)
        assert operator.call("arm").ok
        assert operator.call("status").data == {"state": "DISARMED"}
        assert viewer.call("status").ok
        with pytest.raises(NoReplyError):
            viewer.call("arm", timeout_s=1.0)
        with pytest.raises(NoReplyError):
            viewer.call("estop", timeout_s=1.0)
    assert calls == [Arm(), Status(), Status()]  # the viewer's arm never reached the daemon


def test_unauthenticated_or_wrong_password_cannot_connect(acl_daemon):
    _, connect = acl_daemon
    with pytest.raises(SessionError):
        connect(None)
    with pytest.raises(SessionError):
        connect("operator", "wrong")
    with pytest.raises(SessionError):
        connect("intruder", "op-secret")


def test_only_the_mocap_user_may_publish_poses_and_viewers_can_observe(acl_daemon):
    daemon, connect = acl_daemon
    seen = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            seen.append(sample.payload.to_bytes())

    sub = daemon.declare_subscriber(KEYS.mocap_all, on_sample)
    telemetry = []
    viewer = connect("viewer", USERS["viewer"])
    vsub = viewer.declare_subscriber(KEYS.telemetry, lambda s: telemetry.append(1))
    try:
        mocap = connect("mocap", USERS["mocap"])
        viewer.put(KEYS.mocap("seg1"), b"from-viewer")
        assert wait_until(
            lambda: (mocap.put(KEYS.mocap("seg1"), b"from-mocap"), b"from-mocap" in seen)[1]
        )
        time.sleep(0.2)  # give a (wrongly) permitted viewer sample time to show up
        with lock:
            assert b"from-viewer" not in seen
        with TelemetryPublisher(daemon, KEYS) as tp:
            assert wait_until(lambda: (tp.publish_telemetry({"t": 0.0}), bool(telemetry))[1])
    finally:
        vsub.undeclare()
        sub.undeclare()
