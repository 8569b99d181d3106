"""softarmctl against a fake daemon: in-process main() and one real subprocess."""

import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from softarmd.cli.softarmctl import (
    EXIT_NO_REPLY,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_USAGE,
    main,
    render_telemetry,
    watch,
)
from softarmd.wire.commands import Reply, RunCircle, RunWaypoints, SelectController, SetGains
from softarmd.wire.keys import WireKeys
from softarmd.wire.rpc import CommandServer
from softarmd.wire.session import CLIENT_CONFIG, DAEMON_CONFIG, open_session
from softarmd.wire.telemetry import TelemetryPublisher

KEYS = WireKeys()
REPO = Path(__file__).resolve().parents[1]
TELEMETRY = {
    "t": 12.5,
    "state": "RUNNING",
    "controller": "AC",
    "tip_error_m": 0.0032,
    "x": np.array([0.01, 0.0, -0.2]),
    "x_d": [0.011, 0.0, -0.2],
    "q": [0.1] * 6,
    "p_cmd_bar": np.full(6, 0.5),
    "p_meas_bar": np.full(6, 0.49),
    "loop_rate_hz": 499.9,
    "wake_latency_us": 42.0,
    "work_time_us": 310.0,
    "overruns": 2,
    "faults": ["mocap_stale"],
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def daemon():
    """A fake daemon: router session + CommandServer recording what it was asked."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(DAEMON_CONFIG, listen=[endpoint])
    calls = []

    def handler(cmd):
        calls.append(cmd)
        if isinstance(cmd, SelectController) and cmd.controller == "ID":
            return Reply(False, "controller ID not calibrated")
        return Reply(True, "", {"state": "IDLE", "controller": "AC"})

    server = CommandServer(session, KEYS, handler)
    try:
        yield session, endpoint, calls
    finally:
        server.close()
        session.close()


def ctl(endpoint, *argv):
    return main(["--connect", endpoint, "--timeout", "2", *argv])


def test_accepted_command_exits_0_and_prints_the_reply(daemon, capsys):
    _, ep, calls = daemon
    assert ctl(ep, "status") == EXIT_OK
    out = capsys.readouterr().out
    assert "accepted" in out and "IDLE" in out
    assert ctl(ep, "run", "circle") == EXIT_OK
    assert ctl(ep, "set-gains", "alpha=0.7", "Lambda=2") == EXIT_OK
    assert calls[1:] == [RunCircle("low"), SetGains((("Lambda", 2.0), ("alpha", 0.7)))]
    assert ctl(ep, "--json", "status") == EXIT_OK
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["data"]["state"] == "IDLE"


@pytest.mark.parametrize(
    "argv",
    [
        ["arm"],
        ["disarm"],
        ["stop"],
        ["estop"],
        ["reset"],
        ["reset-adaptation"],
        ["controller", "AC"],
    ],
)
def test_every_simple_command_is_sent(daemon, argv):
    _, ep, calls = daemon
    assert ctl(ep, *argv) == EXIT_OK
    verb = {"reset-adaptation": "reset_adaptation", "controller": "select_controller"}
    assert calls[-1].verb == verb.get(argv[0], argv[0])


def test_refusals_exit_1_with_the_reason(daemon, capsys):
    _, ep, calls = daemon
    assert ctl(ep, "controller", "ID") == EXIT_REFUSED  # refused by the handler
    assert "not calibrated" in capsys.readouterr().err
    assert ctl(ep, "set-gains", "alpha=2") == EXIT_REFUSED  # refused by the server
    assert "gains.alpha" in capsys.readouterr().err
    assert ctl(ep, "set-gains", "alpha=nan") == EXIT_REFUSED  # refused before sending
    assert "non-finite" in capsys.readouterr().err
    assert calls == [SelectController("ID")]  # server and client refusals reached no handler


def test_waypoints_from_points_json_and_csv(daemon, tmp_path):
    _, ep, calls = daemon
    assert (
        ctl(
            ep,
            "run",
            "waypoints",
            "--point",
            "0",
            "0",
            "0",
            "-0.2",
            "--point",
            "1",
            "0.01",
            "0",
            "-0.2",
        )
        == 0
    )
    expected = RunWaypoints(((0.0, 0.0, -0.2), (0.01, 0.0, -0.2)), (0.0, 1.0))
    assert calls[-1] == expected
    js = tmp_path / "wp.json"
    js.write_text(json.dumps({"points_m": [[0, 0, -0.2], [0.01, 0, -0.2]], "times_s": [0, 1]}))
    assert ctl(ep, "run", "waypoints", "--file", str(js)) == EXIT_OK
    assert calls[-1] == expected
    csv = tmp_path / "wp.csv"
    csv.write_text("t,x,y,z\n0,0,0,-0.2\n# comment\n1,0.01,0,-0.2\n")
    assert ctl(ep, "run", "waypoints", "--file", str(csv)) == EXIT_OK
    assert calls[-1] == expected
    csv.write_text("t,x,y,z\n1,1,1,1\n0,0,0,0\n")  # decreasing times: the daemon refuses
    assert ctl(ep, "run", "waypoints", "--file", str(csv)) == EXIT_REFUSED


@pytest.mark.parametrize(
    "argv",
    [
        ["controller", "MPC"],
        ["set-gains", "alpha"],
        ["set-gains", "alpha=fast"],
        ["run", "square"],
        ["run", "star", "--speed", "warp"],
        ["run", "waypoints", "--file", "/nonexistent.csv"],
        ["frobnicate"],
        [],
    ],
)
def test_usage_errors_exit_64(daemon, argv, capsys):
    _, ep, calls = daemon
    assert ctl(ep, *argv) == EXIT_USAGE
    assert capsys.readouterr().err
    assert calls == []


def test_no_daemon_exits_2(capsys):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(DAEMON_CONFIG, listen=[endpoint])  # reachable, but nobody answers
    try:
        assert ctl(endpoint, "--timeout", "0.5", "arm") == EXIT_NO_REPLY
        assert "no reply" in capsys.readouterr().err
    finally:
        router.close()
    assert ctl(endpoint, "status") == EXIT_NO_REPLY  # nothing listening at all
    assert "cannot open" in capsys.readouterr().err


def feed_telemetry(session, stop: threading.Event, max_samples=500):
    with TelemetryPublisher(session, KEYS) as tp:
        for i in range(max_samples):
            if stop.is_set():
                break
            tp.publish_telemetry({**TELEMETRY, "t": i * 0.02})
            if i == 3:
                tp.publish_event("fault", "mocap stale", {"body": "seg2"})
            time.sleep(0.01)


def test_watch_shows_telemetry_and_stops_after_count(daemon, capsys):
    session, ep, _ = daemon
    stop = threading.Event()
    th = threading.Thread(target=feed_telemetry, args=(session, stop))
    th.start()
    try:
        assert ctl(ep, "watch", "--count", "20", "--duration", "10") == EXIT_OK
    finally:
        stop.set()
        th.join(timeout=10)
    out = capsys.readouterr().out
    assert "state RUNNING" in out and "3.20 mm" in out and "overruns 2" in out
    assert "mocap_stale" in out and "[fault] mocap stale" in out


def test_watch_without_telemetry_exits_2_after_duration(daemon, capsys):
    _, ep, _ = daemon
    t0 = time.monotonic()
    assert ctl(ep, "watch", "--duration", "0.3") == EXIT_NO_REPLY
    assert time.monotonic() - t0 < 5
    assert "no telemetry" in capsys.readouterr().err


class FakeTty(io.StringIO):
    def isatty(self):
        return True


def test_watch_refreshes_in_place_on_a_terminal(daemon):
    session, endpoint, _ = daemon
    client = open_session(CLIENT_CONFIG, connect=[endpoint])
    stop = threading.Event()
    th = threading.Thread(target=feed_telemetry, args=(session, stop))
    th.start()
    out = FakeTty()
    try:
        assert watch(client, KEYS, count=5, duration=10, out=out) == EXIT_OK
    finally:
        stop.set()
        th.join(timeout=10)
        client.close()
    text = out.getvalue()
    n_lines = len(render_telemetry(TELEMETRY, KEYS.prefix, 1, ""))
    assert f"\x1b[{n_lines}F\x1b[J" in text  # cursor back over the previous frame


def test_render_telemetry_tolerates_missing_and_null_fields():
    lines = render_telemetry({"x": [0.1, None, 0.2], "tip_error_m": None}, "p", 1, "")
    text = "\n".join(lines)
    assert "null" in text and "tip error" in text and "faults none" in text


def test_subprocess_exit_codes(daemon):
    _, ep, _ = daemon
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "softarmd.cli.softarmctl", "--connect", ep]
    ok = subprocess.run(
        [*cmd, "status"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert ok.returncode == EXIT_OK, ok.stderr
    assert "IDLE" in ok.stdout
    bad = subprocess.run(
        [*cmd, "set-gains", "Psi=-1"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == EXIT_REFUSED and "gains.Psi" in bad.stderr


def test_a_timed_out_command_exits_2_and_says_the_state_is_unknown(capsys):
    """Issue 8 item 3: `--timeout 1 run waypoints` read 'refused: error reply: Timeout'."""
    from concurrent.futures import Future

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(DAEMON_CONFIG, listen=[endpoint])
    seen = []

    def slow(cmd):
        seen.append(cmd)
        fut: Future = Future()
        threading.Timer(1.5, fut.set_result, (Reply(True, "", {"trajectory": "waypoints"}),)
                        ).start()
        return fut

    server = CommandServer(session, KEYS, slow)
    try:
        rc = main(["--connect", endpoint, "--timeout", "0.5", "run", "waypoints",
                   "--point", "0", "0", "0", "-0.25", "--point", "1200", "0", "0", "-0.25"])
        err = capsys.readouterr().err
        assert rc == EXIT_NO_REPLY
        assert "timed out" in err and "state unknown: check status" in err
        assert "refused" not in err
        assert seen and seen[0].timeout_s == 0.5  # the daemon was told when to give up
    finally:
        server.close()
        session.close()
