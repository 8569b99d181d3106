"""`python -m softarmd.daemon.main`: configuration errors exit 2 naming the field; SIGTERM vents,
flushes the recording and exits 0."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from softarmd.daemon import main as daemon_main
from softarmd.recording import read_cycles, read_log

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 30.0  # a cold compiled-controller cache needs ~10 s
STOP_TIMEOUT_S = 15.0

BAD_CONFIGS = [
    ("[loop]\nrate_hz = -3\n", ["loop.rate_hz", "must be > 0"]),
    ('[loop]\nrate_hz = "fast"\n', ["loop.rate_hz", "expected a number"]),
    ("[limits]\npressure_max_bar = 1.5\n", ["limits.pressure_max_bar", "1.2"]),
    ("[limits]\nmocap_stale = 0.05\n", ["limits.mocap_stale", "mocap_stale_s"]),
    ("[limits]\nmocap_stale_s = 0.001\n", ["limits.mocap_stale_s", "loop period"]),
    ('[can]\ninterface = "udp_multicast"\n', ["can.interface", "multicast"]),
    ('[zenoh]\nlisten = ["tcp/127.0.0.1:99999"]\n', ["zenoh.listen[0]"]),
    ("[loop]\nrate_hz = 0\n[limits]\npressure_max_bar = 2.0\n",
     ["loop.rate_hz", "limits.pressure_max_bar"]),  # every problem, in one report
    ("[loop\nrate_hz = 500\n", ["TOML syntax error"]),
]


@pytest.mark.parametrize(("text", "expect"), BAD_CONFIGS,
                         ids=[e[0] for _, e in BAD_CONFIGS])
def test_invalid_config_exits_2_naming_the_field(tmp_path: Path, capsys, text: str,
                                                 expect: list[str]) -> None:
    path = tmp_path / "softarm.toml"
    path.write_text(text)
    assert daemon_main.main(["--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "invalid configuration" in err
    for needle in expect:
        assert needle in err, err
    if "TOML" in expect[0]:
        assert str(path) in err  # which file


def test_missing_config_file_exits_2(tmp_path: Path, capsys) -> None:
    path = tmp_path / "nope.toml"
    assert daemon_main.main(["--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "cannot read" in err


def test_bad_can_override_is_a_usage_error(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        daemon_main.main(["--can", "vcan0"])
    assert exc.value.code == 2
    assert "--can" in capsys.readouterr().err


@pytest.mark.parametrize("level", ["BOGUS", "", "INFO2", "warn"])
def test_bad_log_level_is_a_usage_error_without_traceback(capsys, level: str) -> None:
    with pytest.raises(SystemExit) as exc:
        daemon_main.main(["--log-level", level])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--log-level" in err and "DEBUG, INFO, WARNING, ERROR, CRITICAL" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("flag", ["--listen", "--connect"])
def test_endpoint_override_with_a_non_ascii_port_is_a_config_error(capsys, flag: str) -> None:
    assert daemon_main.main([flag, "tcp/127.0.0.1:7447\u00b2"]) == 2
    err = capsys.readouterr().err
    assert "invalid configuration" in err and "ASCII" in err and "Traceback" not in err


def test_log_level_is_case_insensitive() -> None:
    assert daemon_main.build_parser().parse_args(["--log-level", "debug"]).log_level == "DEBUG"


def test_superscript_port_exits_2_without_traceback(tmp_path: Path) -> None:
    path = tmp_path / "softarm.toml"
    path.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7447\u00b2"]\n', encoding="utf-8")
    proc = subprocess.run(_daemon_cmd(path), cwd=ROOT, capture_output=True, text=True,
                          timeout=START_TIMEOUT_S)
    assert proc.returncode == 2, proc.stderr
    assert "zenoh.listen[0]" in proc.stderr and "ASCII" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_unwritable_recording_directory_exits_2_promptly(tmp_path: Path) -> None:
    """The recorder fails in start(), after the bus and session are open: those must be closed
    too, or the process outlives main() (it used to, deaf to SIGTERM, until SIGKILL)."""
    config = tmp_path / "softarm.toml"
    config.write_text(
        "[can]\n"
        'interface = "virtual"\n'
        f'channel = "test-daemon-recdir-{os.getpid()}"\n'
        "[zenoh]\n"
        f'listen = ["tcp/127.0.0.1:{free_port()}"]\n'
        "[recording]\n"
        'directory = "/proc/softarm-rec"\n')
    proc = subprocess.Popen(_daemon_cmd(config), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        _, err = proc.communicate(timeout=START_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate(timeout=STOP_TIMEOUT_S)
        pytest.fail(f"the daemon did not exit by itself: {err}")
    assert proc.returncode == 2, err
    assert "recording.directory" in err and "/proc/softarm-rec" in err
    assert "Traceback" not in err


def _daemon_cmd(config: Path) -> list[str]:
    return [sys.executable, "-m", "softarmd.daemon.main", "--config", str(config)]


def test_invalid_config_exit_code_of_the_module(tmp_path: Path) -> None:
    path = tmp_path / "softarm.toml"
    path.write_text("[limits]\nvalve_heartbeat_timeout_s = -1\n")
    proc = subprocess.run(_daemon_cmd(path), cwd=ROOT, capture_output=True, text=True,
                          timeout=START_TIMEOUT_S)
    assert proc.returncode == 2
    assert "limits.valve_heartbeat_timeout_s" in proc.stderr


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class StderrLines:
    """Collects a child's stderr lines in a thread, so waiting on one never blocks."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self.cond = threading.Condition()
        self.thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stderr:
            with self.cond:
                self.lines.append(line)
                self.cond.notify_all()

    def wait_for(self, needle: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not any(needle in ln for ln in self.lines):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True

    def text(self) -> str:
        with self.cond:
            return "".join(self.lines)


def test_sigterm_vents_flushes_the_recording_and_exits_0(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    config = tmp_path / "softarm.toml"
    config.write_text(
        "[can]\n"
        'interface = "virtual"\n'
        f'channel = "test-daemon-sigterm-{os.getpid()}"\n'
        "[zenoh]\n"
        f'listen = ["tcp/127.0.0.1:{free_port()}"]\n'
        f'prefix = "softarm/test-sigterm-{os.getpid()}"\n'
        "[recording]\n"
        f'directory = "{runs}"\n')
    proc = subprocess.Popen(_daemon_cmd(config), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    err = StderrLines(proc)
    try:
        # Up: the loop has left INIT (the telemetry thread logs the transition).
        assert err.wait_for("INIT -> IDLE", START_TIMEOUT_S), err.text()
        time.sleep(0.3)  # some cycles into the recording
        assert proc.poll() is None, err.text()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=STOP_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=STOP_TIMEOUT_S)
        err.thread.join(STOP_TIMEOUT_S)
    text = err.text()
    assert rc == 0, text
    assert "SIGTERM" in text and "venting" in text and "stopped after" in text
    assert "Traceback" not in text

    log = read_log(runs)
    assert log.files and log.truncated == []  # closed cleanly, footer written
    cycles = read_cycles(runs)
    n = len(cycles["cycle"])
    assert n >= 10
    assert np.all(np.diff(cycles["cycle"]) > 0)
    last = cycles["pressure_cmd_bar"][-10:]
    assert last.shape == (10, 6) and np.all(last == 0.0)
    names = cycles["state_names"]
    assert {str(names[s]) for s in cycles["state"][-10:]} == {"IDLE"}
    assert any(e["kind"] == "state" and "INIT -> IDLE" in e["message"] for e in log.events)
