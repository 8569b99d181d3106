"""The daemon and the virtual plant as separate processes on SocketCAN, for the vcan suite.

A `Rig` is what a lab machine runs: `softarmd` (`python -m softarmd.daemon.main`) listening on
a loopback Zenoh port, `softarm-sim` (`python -m sim_bus.main`) connecting to it, both on the
same SocketCAN channel, plus the test's own views of both:

- a Zenoh client session (multicast scouting off, `open_session`) with the command client,
  a telemetry/event subscriber and the plant's fault queries;
- a `CanMonitor` on the channel that sees every frame of the node's ID block (the daemon's
  setpoints, the node's feedback and heartbeat), with kernel receive timestamps.

Every wait is bounded (callers pass `io_timeout_s`); every child writes its stdout/stderr to a
log file (under `$SOFTARM_VCAN_OUT/procs/` when the harness sets it), and failures quote the
tail of the relevant log. `RigTiming` is the only place where the suite's rates and limits
differ between a host vcan0 and the emulated guest (~20x slower for Python, 70-150x for the
compiled numerics; docs/integration.md), and `Pace` says whether a rig keeps real time.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import tomli_w

from drivers import protocol
from drivers.crc8 import frame_crc
from drivers.protocol import COUNTER_MASK, VENT_FLAG, NodeState, VentReason
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.core import START_TIMEOUT_S
from softarmd.wire.commands import Reply
from softarmd.wire.keys import WireKeys
from softarmd.wire.rpc import CommandClient, NoReplyError
from softarmd.wire.session import open_session

from .conftest import in_vcan_guest as in_guest
from .netns_bus import NetnsBus, unix_endpoint

REPO = Path(__file__).resolve().parents[2]
NODE_ID = 1
N_CHAMBERS = 6
_LOG_TAIL_LINES = 40
_HISTORY = 1 << 16  # bounded histories of frames and telemetry samples
# A run's reply waits for its planning, done in a worker at nice 10 (softarmd/daemon/
# planner.py) that a loaded host starves: over 10 s at load 11-16 here.
PLAN_TIMEOUT_S = 60.0


def free_port() -> int:
    """A loopback TCP port nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], Any], timeout_s: float, poll_s: float = 0.05) -> Any:
    """The first truthy value of `pred()` within `timeout_s`, else None (never raises)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        time.sleep(min(poll_s, left))


# ---- rates and limits ------------------------------------------------------------------------


@dataclass(frozen=True)
class RigTiming:
    """Loop rate and the safety limits the suite runs with (everything else: defaults).

    The host values are the product defaults. In the emulated guest the loop runs at 100 Hz
    (the rate of the paper's own code) and the limits that watch for lateness are relaxed as
    far as the measured stalls of the emulation need (their configuration maxima, mostly); see
    docs/integration.md for the figures.
    """

    rate_hz: float = 500.0
    telemetry_rate_hz: float = 50.0
    mocap_stale_s: float = 0.05
    heartbeat_timeout_s: float = 0.2
    max_consecutive_overruns: int = 10
    pressure_tracking_time_s: float = 0.5
    node_watchdog_s: float = protocol.DEFAULT_WATCHDOG_S
    plant_step_s: float = 0.001
    plant_max_catchup_s: float = 0.2
    plant_command_timeout_s: float = 2.0
    mocap_rate_hz: float | None = None  # None: the plant's default (120 Hz)
    # CAN flood of the noise test (frames/s): error frames and frames on unknown IDs.
    flood_error_hz: float = 1000.0
    flood_unknown_hz: float = 4000.0

    @classmethod
    def host(cls) -> RigTiming:
        return cls()

    @classmethod
    def guest(cls, moving: bool = True) -> RigTiming:
        # Measured in the guest (docs/integration.md): the loop ran 30-88 of 100 cycles/s,
        # mocap arrived up to 0.3-3 s apart, heartbeats up to 0.4-3.3 s apart, setpoint frames
        # up to 0.5 s apart. Staleness and heartbeat limits go to their configuration maxima
        # (1 s), the node watchdog to 1 s, and mocap is captured at 30 Hz to spare CPU. The
        # plant steps at 4 ms where the arm may move (the largest step at which its RK4
        # integration stays stable) and at 10 ms where it hangs at rest (cheaper, so closer to
        # real time; at rest with 0 bar nothing excites the unstable mode of that step).
        return cls(rate_hz=100.0, telemetry_rate_hz=10.0, mocap_stale_s=1.0,
                   heartbeat_timeout_s=1.0, max_consecutive_overruns=1_000_000,
                   pressure_tracking_time_s=10.0, node_watchdog_s=1.0,
                   plant_step_s=0.004 if moving else 0.01,
                   plant_max_catchup_s=0.1 if moving else 0.2, mocap_rate_hz=30.0,
                   # A stall of seconds (above) must not fail the rig's plant queries.
                   plant_command_timeout_s=30.0,
                   # 50 frames/s: the daemon's socket queue (~200 frames at the default
                   # rmem) then outlasts a stall of seconds, so every frame can be counted
                   # (at 250/s a starved guest lost 180 of 400 error frames in the kernel).
                   flood_error_hz=10.0, flood_unknown_hz=40.0)

    @classmethod
    def netns(cls) -> RigTiming:
        """The namespace rig: the product's 500 Hz and flood rates; the limits that watch for
        lateness at a few times the lab's, since CI's two cores are shared by daemon, plant,
        the test and the host's other work, and one interpreter stall beyond 50 ms faults a
        run at the lab limits (docs/integration.md; the core process of the real-time issue
        is what meets those on a busy host). Faults themselves are tested in the vcan suite."""
        return cls(mocap_stale_s=0.25, heartbeat_timeout_s=0.5, max_consecutive_overruns=100,
                   node_watchdog_s=0.25)

    @classmethod
    def current(cls, moving: bool = True) -> RigTiming:
        """The host's defaults, or the guest's relaxed limits; `moving`: whether the module
        may move the arm (it picks the guest plant's step)."""
        return cls.guest(moving) if in_guest() else cls.host()


def daemon_config(*, channel: str, listen: str, prefix: str, record_dir: Path,
                  timing: RigTiming, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """The daemon's configuration for the rig, validated like a file."""
    table: dict[str, Any] = {
        "loop": {"rate_hz": timing.rate_hz,
                 "max_consecutive_overruns": timing.max_consecutive_overruns},
        "limits": {"mocap_stale_s": timing.mocap_stale_s,
                   "valve_heartbeat_timeout_s": timing.heartbeat_timeout_s,
                   "pressure_tracking_time_s": timing.pressure_tracking_time_s},
        "can": {"interface": "socketcan", "channel": channel, "node_id": NODE_ID},
        "zenoh": {"listen": [listen], "connect": [], "prefix": prefix},
        "recording": {"enabled": True, "directory": str(record_dir)},
        "telemetry": {"rate_hz": timing.telemetry_rate_hz},
    }
    cfg = DaemonConfig.default().with_overrides(table)
    return cfg.with_overrides(overrides) if overrides else cfg


def sim_config_toml(timing: RigTiming, *, seed: int = 1) -> str:
    """The plant's own settings (node watchdog, step) for the rig."""
    return tomli_w.dumps({
        "node": {"watchdog_s": timing.node_watchdog_s},
        "timing": {"step_s": timing.plant_step_s, "max_catchup_s": timing.plant_max_catchup_s,
                   "command_timeout_s": timing.plant_command_timeout_s},
        "mocap": {"seed": seed}})


def log_root(default: Path) -> Path:
    """Where children's logs go: the harness's run directory when it sets one."""
    out = os.environ.get("SOFTARM_VCAN_OUT")
    return Path(out) / "procs" if out else default


# ---- child processes -------------------------------------------------------------------------


class ChildProcess:
    """A child with its stdout and stderr collected line by line (and copied to log files)."""

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path) -> None:
        self.name = name
        self.argv = list(argv)
        log_dir.mkdir(parents=True, exist_ok=True)
        self.out_path = log_dir / f"{name}.out.log"
        self.err_path = log_dir / f"{name}.err.log"
        self._lines: list[tuple[str, str]] = []  # (stream, line)
        self._cond = threading.Condition()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.started_mono = time.monotonic()
        self.proc = subprocess.Popen(self.argv, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     errors="replace")
        self.pid = self.proc.pid
        self._pumps = [threading.Thread(target=self._pump, args=(s, tag, path), daemon=True,
                                        name=f"{name}-{tag}")
                       for s, tag, path in ((self.proc.stdout, "out", self.out_path),
                                            (self.proc.stderr, "err", self.err_path))]
        for t in self._pumps:
            t.start()

    def _pump(self, stream, tag: str, path: Path) -> None:
        with open(path, "a", encoding="utf-8") as log:
            for line in stream:
                log.write(line)
                log.flush()
                with self._cond:
                    self._lines.append((tag, line.rstrip("\n")))
                    self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def lines(self, stream: str | None = None) -> list[str]:
        with self._cond:
            return [ln for tag, ln in self._lines if stream is None or tag == stream]

    def wait_line(self, pred: Callable[[str], bool], timeout_s: float,
                  stream: str | None = None) -> str | None:
        """The first line (old or new) matching `pred`; None on timeout or exit."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                lines = self._lines
                for tag, ln in lines[seen:]:
                    if (stream is None or tag == stream) and pred(ln):
                        return ln
                seen = len(lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None
                                 and not any(t.is_alive() for t in self._pumps)):
                    return None
                self._cond.wait(min(left, 0.5))

    def tail(self, n: int = _LOG_TAIL_LINES) -> str:
        lines = self.lines()
        rc = self.returncode
        head = f"--- {self.name} (pid {self.pid}, {'running' if rc is None else f'exit {rc}'}"
        return head + f", logs {self.err_path}) ---\n" + "\n".join(lines[-n:])

    def send_signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def wait(self, timeout_s: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float) -> int | None:
        """SIGTERM, wait; SIGKILL if it does not exit in time. The exit code (None: not even
        after SIGKILL, which only a wedged kernel does)."""
        self.send_signal(signal.SIGTERM)
        rc = self.wait(timeout_s)
        if rc is None:
            self.send_signal(signal.SIGKILL)
            rc = self.wait(timeout_s)
        self.join_pumps(timeout_s)
        return rc

    def join_pumps(self, timeout_s: float) -> None:
        for t in self._pumps:
            t.join(timeout_s)


def daemon_argv(config: Path, can_spec: str, listen: str, record_dir: Path) -> list[str]:
    return [sys.executable, "-m", "softarmd.daemon.main", "--config", str(config),
            "--can", can_spec, "--listen", listen,
            "--record-dir", str(record_dir)]


def plant_argv(config: Path, sim_config: Path, can_spec: str, connect: str,
               payload_g: float, mocap_rate_hz: float | None = None) -> list[str]:
    argv = [sys.executable, "-m", "sim_bus.main", "--config", str(config),
            "--sim-config", str(sim_config), "--can", can_spec,
            "--connect", connect, "--payload-g", repr(float(payload_g))]
    if mocap_rate_hz is not None:
        argv += ["--mocap-rate-hz", repr(float(mocap_rate_hz))]
    return argv


# ---- the CAN view ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SetpointFrame:
    t_s: float  # kernel receive timestamp (CLOCK_REALTIME) [s]
    can_id: int
    raw: tuple[int, ...]  # bytes 0..5
    counter: int
    vent: bool
    crc_ok: bool


@dataclass(frozen=True)
class NodeStatusFrame:
    t_s: float
    state: NodeState
    vent_reason: VentReason
    faults: int


@dataclass(frozen=True)
class FeedbackFrame:
    t_s: float
    vented: bool
    pressures_bar: tuple[float, ...]


class CanMonitor:
    """Every frame of the node's ID block on the channel, decoded with drivers.protocol.

    Setpoint frames are the daemon's unless the test announced them with `expect_injected`
    (SocketCAN loops a socket's frames to every other socket, so the monitor sees the test's
    own injections too). The highest setpoint raw value ever seen on a daemon frame is kept,
    however long the history.
    """

    def __init__(self, channel: str, node_id: int = NODE_ID, n_chambers: int = N_CHAMBERS):
        lay = protocol.layout()
        self.ids = protocol.node_ids(node_id, n_chambers)
        self.scale_bar = lay.pressure_scale_bar
        self.wire_limit_raw = lay.wire_limit_raw
        self._setpoint_ids = frozenset((*self.ids.setpoint, self.ids.gripper_setpoint))
        self._feedback_ids = frozenset(self.ids.feedback)
        base = protocol.base_id(node_id)
        # Kernel filter: only the node's 32-ID block, standard IDs, no error frames.
        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_rx_error_frames=True,
                           can_filters=[{"can_id": base, "can_mask": 0x7E0, "extended": False}])
        self._lock = threading.Lock()
        self.setpoints: deque[SetpointFrame] = deque(maxlen=_HISTORY)
        self.statuses: deque[NodeStatusFrame] = deque(maxlen=_HISTORY)
        self.feedback: deque[FeedbackFrame] = deque(maxlen=_HISTORY)
        self.setpoint_frames = 0  # daemon setpoint frames seen in total
        self.max_setpoint_raw = 0
        self.over_limit: list[SetpointFrame] = []  # daemon frames above the wire limit (kept)
        self._injected: Counter[tuple[int, bytes]] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-monitor", daemon=True)
        self._thread.start()

    def expect_injected(self, can_id: int, data: bytes) -> None:
        """Announce a frame the test is about to send, so it is not taken for the daemon's."""
        with self._lock:
            self._injected[(can_id, bytes(data))] += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.2)
            except (can.CanError, OSError, ValueError):
                if self._stop.is_set():
                    return
                continue
            if msg is not None:
                self._handle(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cid, data = msg.arbitration_id, bytes(msg.data)
        with self._lock:
            key = (cid, data)
            if self._injected.get(key):
                self._injected[key] -= 1
                return
            if len(data) != protocol.FRAME_DLC:
                return
            crc_ok = frame_crc(cid, data) == data[7]
            if cid in self._setpoint_ids:
                f = SetpointFrame(msg.timestamp, cid, tuple(data[:6]), data[6] & COUNTER_MASK,
                                  bool(data[6] & VENT_FLAG), crc_ok)
                self.setpoints.append(f)
                self.setpoint_frames += 1
                top = max(f.raw)
                if top > self.max_setpoint_raw:
                    self.max_setpoint_raw = top
                if top > self.wire_limit_raw and len(self.over_limit) < 100:
                    self.over_limit.append(f)
            elif cid == self.ids.status and crc_ok:
                state, reason = data[0] & 0x0F, data[0] >> 4
                if state < len(NodeState) and reason < len(VentReason):
                    self.statuses.append(NodeStatusFrame(msg.timestamp, NodeState(state),
                                                         VentReason(reason), data[1]))
            elif cid in self._feedback_ids and crc_ok:
                p = tuple(math.nan if b == protocol.RAW_SENSOR_INVALID else b * self.scale_bar
                          for b in data[:6])
                self.feedback.append(FeedbackFrame(msg.timestamp, bool(data[6] & VENT_FLAG), p))

    @property
    def max_setpoint_bar(self) -> float:
        return self.max_setpoint_raw * self.scale_bar

    def last_status(self) -> NodeStatusFrame | None:
        with self._lock:
            return self.statuses[-1] if self.statuses else None

    def statuses_since(self, t_s: float) -> list[NodeStatusFrame]:
        with self._lock:
            return [s for s in self.statuses if s.t_s >= t_s]

    def feedback_since(self, t_s: float) -> list[FeedbackFrame]:
        with self._lock:
            return [f for f in self.feedback if f.t_s >= t_s]

    def setpoints_since(self, t_s: float) -> list[SetpointFrame]:
        with self._lock:
            return [f for f in self.setpoints if f.t_s >= t_s]

    def last_setpoint(self) -> SetpointFrame | None:
        with self._lock:
            return self.setpoints[-1] if self.setpoints else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


# ---- the Zenoh view --------------------------------------------------------------------------


class TelemetryLog:
    """Telemetry samples and events of the daemon, as JSON dicts, with their receive time."""

    def __init__(self, session, keys: WireKeys) -> None:
        self._cond = threading.Condition()
        self.count = 0  # telemetry samples received in total
        self.samples: deque[tuple[int, float, dict]] = deque(maxlen=_HISTORY)
        self.events: deque[tuple[float, dict]] = deque(maxlen=4096)
        self._subs = [session.declare_subscriber(keys.telemetry, self._on_telemetry),
                      session.declare_subscriber(keys.events_all, self._on_event)]

    @staticmethod
    def _decode(sample) -> dict | None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except ValueError:
            return None
        return obj if isinstance(obj, dict) else None

    def _on_telemetry(self, sample) -> None:
        obj = self._decode(sample)
        if obj is not None:
            with self._cond:
                self.count += 1
                self.samples.append((self.count, time.monotonic(), obj))
                self._cond.notify_all()

    def _on_event(self, sample) -> None:
        obj = self._decode(sample)
        if obj is not None:
            with self._cond:
                self.events.append((time.monotonic(), obj))
                self._cond.notify_all()

    def latest(self) -> dict | None:
        with self._cond:
            return self.samples[-1][2] if self.samples else None

    def since(self, t_mono: float) -> list[dict]:
        with self._cond:
            return [s for _, t, s in self.samples if t >= t_mono]

    def timed_since(self, t_mono: float) -> list[tuple[float, dict]]:
        """(receive time, sample) of the telemetry received since `t_mono`."""
        with self._cond:
            return [(t, s) for _, t, s in self.samples if t >= t_mono]

    def events_since(self, t_mono: float) -> list[dict]:
        with self._cond:
            return [e for t, e in self.events if t >= t_mono]

    def wait_for(self, pred: Callable[[dict], bool], timeout_s: float) -> dict | None:
        """The first telemetry sample arriving from now on for which `pred` holds."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seen = self.count
            while True:
                for n, _, s in list(self.samples):
                    if n > seen:
                        seen = n
                        if pred(s):
                            return s
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.5))

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


# ---- the rig ---------------------------------------------------------------------------------


class RigError(AssertionError):
    """Something the rig needs did not happen in time; the message quotes the logs."""


@dataclass(frozen=True)
class Pace:
    """How close to real time the rig runs, measured over a window of wall-clock time."""

    plant_factor: float  # simulated plant time / wall time (1.0: the plant keeps up)
    loop_rate_hz: float  # daemon cycles per second of its own clock
    rate_hz: float  # the configured loop rate

    @property
    def realtime(self) -> bool:
        """Both keep up: closed-loop behaviour means what it would on the rig."""
        return self.plant_factor >= 0.9 and self.loop_rate_hz >= 0.9 * self.rate_hz

    def describe(self) -> str:
        return (f"the plant simulated {self.plant_factor:.0%} of real time and the loop ran "
                f"{self.loop_rate_hz:.0f} of {self.rate_hz:.0f} cycles/s")


@dataclass
class Rig:
    """One daemon and one plant process on SocketCAN and loopback Zenoh, and the test's views.

    Each daemon start records into its own directory (`recordings[i]`), so one run's log is
    never mixed with the next one's. With `netns` both children run inside that private
    network namespace on its udp_multicast bus (`channel` is then its group), Zenoh on a Unix
    socket the test reaches from outside, and there is no `CanMonitor` (netns_bus.py).
    """

    channel: str
    timing: RigTiming
    io_timeout_s: float
    workdir: Path
    log_dir: Path
    prefix: str
    payload_g: float = 0.0
    daemon_overrides: dict[str, Any] = field(default_factory=dict)
    netns: NetnsBus | None = None

    def __post_init__(self) -> None:
        self.keys = WireKeys(self.prefix)
        self.workdir.mkdir(parents=True, exist_ok=True)
        if self.netns is None:
            self.port = free_port()
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
            self.can_spec = f"socketcan:{self.channel}"
        else:
            self.endpoint = unix_endpoint(self.workdir / "zenoh.sock")
            self.can_spec = self.netns.can_spec
        self.config_path = self.workdir / "softarm.toml"
        self.sim_path = self.workdir / "sim.toml"
        self.config = daemon_config(channel=self.channel, listen=self.endpoint,
                                    prefix=self.prefix, record_dir=self.workdir / "recording",
                                    timing=self.timing, overrides=self.daemon_overrides)
        self.config_path.write_text(self.config.to_toml())
        self.sim_path.write_text(sim_config_toml(self.timing))
        self.recordings: list[Path] = []
        self.daemon: ChildProcess | None = None
        self.plant: ChildProcess | None = None
        self.session: Any = None
        self.client: CommandClient | None = None
        self.telemetry: TelemetryLog | None = None
        self.monitor: CanMonitor | None = None
        self.pace: Pace | None = None

    # -- lifetime ------------------------------------------------------------------------------

    def start(self) -> Rig:
        """Both processes at once (the plant's peer keeps retrying until the daemon listens),
        then the test's views; returns once the daemon sees mocap and the node's heartbeat."""
        if self.netns is None:
            self.monitor = CanMonitor(self.channel)
        self._spawn_daemon()
        self.plant = ChildProcess(
            "plant", self._argv(plant_argv(self.config_path, self.sim_path, self.can_spec,
                                           self.endpoint, self.payload_g,
                                           self.timing.mocap_rate_hz)), self.log_dir)
        self._await_daemon()
        if self.plant.wait_line(lambda ln: '"event":"ready"' in ln, self.io_timeout_s,
                                stream="out") is None:
            raise RigError("the plant never printed its ready line\n" + self.plant.tail())
        self.await_live()
        return self

    @property
    def record_dir(self) -> Path:
        """The current (last started) daemon's recording."""
        return self.recordings[-1]

    def _spawn_daemon(self) -> None:
        n = len(self.recordings) + 1
        self.recordings.append(self.workdir / f"recording{n}")
        self.daemon = ChildProcess(f"daemon{n}",
                                   self._argv(daemon_argv(self.config_path, self.can_spec,
                                                          self.endpoint, self.record_dir)),
                                   self.log_dir)

    def _argv(self, argv: list[str]) -> list[str]:
        return argv if self.netns is None else self.netns.wrap(argv, realtime=True)

    def _await_daemon(self) -> None:
        """Waits for the daemon's 'running at' log line, then opens the test's session."""
        d = self.daemon
        # The core's first start may compile and, in the emulated guest beside other work,
        # took over 120 s to import: the daemon's own start-up limit (core.START_TIMEOUT_S).
        if d.wait_line(lambda ln: "running at" in ln,
                       max(self.io_timeout_s, START_TIMEOUT_S)) is None:
            raise RigError("the daemon did not start\n" + d.tail())
        self._open_views()

    def _open_views(self) -> None:
        self._close_views()
        self.session = open_session(connect=[self.endpoint], mode="client")
        self.client = CommandClient(self.session, self.keys)
        self.telemetry = TelemetryLog(self.session, self.keys)

    def await_live(self) -> dict:
        """Status once the daemon has complete mocap frames (the hanging tip well below the
        base: the pose before the first frame is all zeros) and the node's heartbeat, and the
        plant answers its fault queries (its Zenoh link to the daemon is up)."""
        def live() -> dict | None:
            tele = self.telemetry.latest()
            x = None if tele is None else tele.get("x")
            if x is None or x[2] is None or not x[2] < -0.1:
                return None
            st = self.status(quiet=True)
            vc = (st or {}).get("valve_counters", {})
            return st if st and vc.get("heartbeats", 0) > 0 else None

        st = wait_until(live, self.io_timeout_s, poll_s=0.5)
        if st is None:
            raise RigError("daemon never saw mocap and the node's heartbeat\n" + self.tails())
        self.plant_status()
        return st

    def measure_pace(self, window_s: float = 3.0) -> Pace:
        """How close to real time plant and loop run now (kept in `pace`)."""
        a = self.plant_status()["stats"]
        rate, _ = self.cycle_rate_hz(window_s)
        b = self.plant_status()["stats"]
        sim = (b["ticks"] - a["ticks"]) * b["step_s"]
        wall = b["wall_time_s"] - a["wall_time_s"]
        self.pace = Pace(sim / wall if wall > 0 else 0.0, rate, self.timing.rate_hz)
        return self.pace

    def restart_daemon(self) -> None:
        """A new daemon process on the same configuration and port (the old one must be gone)."""
        if self.daemon is not None and self.daemon.alive():
            raise RigError("restart_daemon: the old daemon still runs")
        self._close_views()
        self._spawn_daemon()
        self._await_daemon()
        self.await_live()

    def _close_views(self) -> None:
        if self.telemetry is not None:
            self.telemetry.close()
            self.telemetry = None
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
        self.client = None

    def stop_daemon(self, sig: int = signal.SIGTERM) -> int | None:
        """Signals the daemon and waits for its exit; its exit code."""
        d = self.daemon
        d.send_signal(sig)
        rc = d.wait(self.io_timeout_s)
        if rc is None:
            d.send_signal(signal.SIGKILL)
            rc = d.wait(self.io_timeout_s)
        d.join_pumps(self.io_timeout_s)
        return rc

    def stopped_after_cycles(self) -> int | None:
        """N from the daemon's last log line 'stopped after N cycles', if it logged one."""
        for ln in reversed(self.daemon.lines("err")):
            m = re.search(r"stopped after (\d+) cycles", ln)
            if m:
                return int(m.group(1))
        return None

    def close(self) -> None:
        self._close_views()
        for child in (self.daemon, self.plant):
            if child is not None and child.alive():
                child.stop(self.io_timeout_s)
        if self.monitor is not None:
            self.monitor.close()

    def tails(self) -> str:
        return "\n".join(c.tail() for c in (self.daemon, self.plant) if c is not None)

    # -- commands and queries ------------------------------------------------------------------

    def command(self, verb: str, timeout_s: float | None = None, **fields: Any) -> Reply:
        try:
            return self.client.call(verb, timeout_s=timeout_s or self.io_timeout_s, **fields)
        except NoReplyError as e:
            raise RigError(f"{verb}: {e}\n{self.tails()}") from None

    def command_raw(self, key: str, payload: bytes | None) -> Reply:
        """A query with an arbitrary payload on an arbitrary key; NoReplyError passes through."""
        return self.client.call_raw(key, payload, timeout_s=self.io_timeout_s)

    def status(self, quiet: bool = False) -> dict | None:
        try:
            reply = self.client.call("status", timeout_s=self.io_timeout_s)
        except NoReplyError:
            if quiet:
                return None
            raise RigError("status: no reply\n" + self.tails()) from None
        return reply.data if reply.ok else None

    def fault(self, name: str, **fields: Any) -> Reply:
        """A sim/<fault> query to the plant. Retried while nobody answers at once: a query no
        queryable matches ends immediately, as it does until the plant's link is up."""
        from sim_bus.faults import call_fault

        deadline = time.monotonic() + self.io_timeout_s
        while True:
            try:
                return call_fault(self.session, self.prefix, name,
                                  timeout_s=self.io_timeout_s, **fields)
            except NoReplyError as e:
                if (time.monotonic() >= deadline or not self.plant.alive()
                        or not self.daemon.alive()):  # the route to the plant is the daemon
                    raise RigError(f"sim/{name}: {e}\n{self.tails()}") from None
                time.sleep(0.5)

    def plant_status(self) -> dict:
        reply = self.fault("status")
        if not reply.ok:
            raise RigError(f"sim/status refused: {reply.reason}")
        return reply.data

    def wait_state(self, *states: str, timeout_s: float | None = None) -> dict:
        """Status once the daemon's state is one of `states`; RigError otherwise."""
        last: list[dict | None] = [None]

        def reached() -> dict | None:
            last[0] = self.status(quiet=True)
            return last[0] if last[0] and last[0]["state"] in states else None

        st = wait_until(reached, timeout_s or self.io_timeout_s, poll_s=0.2)
        if st is None:
            raise RigError(f"state never became {states}; last status {last[0]}\n"
                           + self.tails())
        return st

    def arm(self) -> None:
        """IDLE -> ARMED, retrying while mocap or the heartbeat is not live (start-up, or a
        starved guest)."""
        replies: list[Reply] = []

        def armed() -> bool:
            replies.append(self.command("arm"))
            if replies[-1].ok:
                return True
            # An earlier try whose reply came too late for its timeout may have armed it.
            st = self.status(quiet=True)
            return bool(st and st["state"] == "ARMED")

        if not wait_until(armed, self.io_timeout_s, poll_s=0.5):
            raise RigError(f"arm refused: {replies[-1].reason if replies else '?'}\n"
                           + self.tails())

    def run(self, trajectory: str, **fields: Any) -> dict:
        """ARMED -> RUNNING on `trajectory`; the reply data (duration_s, path_start_s)."""
        reply = self.command("run", timeout_s=max(self.io_timeout_s, PLAN_TIMEOUT_S),
                             trajectory=trajectory, **fields)
        if not reply.ok:
            raise RigError(f"run {trajectory} refused: {reply.reason}\n{self.tails()}")
        return reply.data

    def run_hold(self, point_m: Sequence[float], hold_s: float) -> dict:
        """A waypoint trajectory that approaches `point_m` and holds it for `hold_s`."""
        p = [float(c) for c in point_m]
        return self.run("waypoints", points_m=[p, p], times_s=[0.0, float(hold_s)])

    def recover(self) -> None:
        """Back to IDLE from whatever a test left: plant faults cleared, daemon reset."""
        self.fault("clear")
        for _ in range(4):
            st = self.status()
            state = st["state"]
            if state == "IDLE":
                return
            if state == "RUNNING":
                self.command("stop")
            elif state in ("FAULT", "ESTOP"):
                self.command("reset")
            elif state == "ARMED":
                self.command("disarm")
        self.wait_state("IDLE")

    def cycle_rate_hz(self, window_s: float) -> tuple[float, int]:
        """Loop cycles per second of daemon time over the telemetry of the next `window_s`
        seconds (cycle counter and daemon clock both from telemetry); and the sample count."""
        t0 = time.monotonic()
        time.sleep(window_s)
        samples = [s for s in self.telemetry.since(t0) if "cycle" in s and "t" in s]
        if len(samples) < 2:
            return math.nan, len(samples)
        a, b = samples[0], samples[-1]
        return (b["cycle"] - a["cycle"]) / (b["t"] - a["t"]), len(samples)


# A point the paper's arm reaches comfortably (on the circle's radius and height, world frame):
# holding it needs 0.3-0.6 bar in most chambers.
HOLD_POINT_M = (0.10, 0.0, -0.23)


def go_active(rig: Rig, hold_s: float = 90.0, attempts: int = 3) -> str:
    """Puts the daemon where a test starts from and returns that state's name.

    On a rig that keeps real time: RUNNING, holding HOLD_POINT_M, with non-zero pressures
    commanded (for `hold_s` after the approach: both within limits.trajectory_duration_max_s).
    Where it does not (the emulated guest): ARMED, the loop checking every limit with the
    valves at 0 bar, since closed-loop motion needs a plant that keeps up (and the
    `run` command's planning, seconds of CPU there, starves the loop into stale mocap).
    A limit tripped by the start itself (a starved guest) is reset and retried.
    """
    pace = rig.pace or rig.measure_pace()
    last = ""
    for _ in range(attempts):
        rig.recover()
        rig.arm()
        if not pace.realtime:
            st = rig.status()
            if st["state"] == "ARMED":
                return "ARMED"
            last = f"{st['state']} {st['faults']}"
            continue
        rig.run_hold(HOLD_POINT_M, hold_s)
        # (A sample taken before the run may still arrive: ARMED is not an answer.)
        tele = rig.telemetry.wait_for(
            lambda s: s["state"] in ("IDLE", "FAULT", "ESTOP")
            or (s["state"] == "RUNNING" and max(s["p_cmd_bar"]) > 0.05), rig.io_timeout_s)
        if tele is not None and tele["state"] == "RUNNING":
            return "RUNNING"
        last = "no telemetry" if tele is None else f"{tele['state']} {tele['faults']}"
    raise RigError(f"could not get RUNNING/ARMED without a fault ({last})\n{rig.tails()}")


def contiguous(cycles: np.ndarray) -> bool:
    """Cycle indices +1 each (the loop numbers every period it runs; recorded all of them)."""
    c = cycles.astype(np.int64)
    return c.size > 0 and bool(np.all(np.diff(c) == 1))


def select(cycles: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """The rows of a read_cycles() result where `mask` holds (name tables kept whole)."""
    n = len(cycles["cycle"])
    return {k: v if k.endswith("_names") or len(v) != n else v[mask] for k, v in cycles.items()}


def read_until(record_dir: Path, t_mono_ns: int, timeout_s: float):
    """The recording once it holds a cycle at or after `t_mono_ns` (the writer flushes about
    once a second); RigError if it never does."""
    from softarmd.recording import read_log

    box: list[Any] = [None]

    def covered() -> bool:
        try:
            box[0] = read_log(record_dir)
        except FileNotFoundError:
            return False
        t = box[0].cycles.get("t_mono_ns")
        return t is not None and len(t) > 0 and int(t[-1]) >= t_mono_ns

    if not wait_until(covered, timeout_s, poll_s=1.0):
        raise RigError(f"{record_dir}: no cycle at or after t={t_mono_ns} ns within "
                       f"{timeout_s:g} s")
    return box[0]


# ---- CAN flood -------------------------------------------------------------------------------

# A stdlib-only sender (no site-packages: starts in well under a second even in the guest):
# error frames and frames on IDs outside the node's block, paced in 10 ms bursts.
_FLOOD_SCRIPT = r"""
import socket, struct, sys, time
channel = sys.argv[1]
err_hz, unk_hz, duration_s = (float(a) for a in sys.argv[2:5])
CAN_ERR_FLAG = 0x20000000
s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
s.bind((channel,))
err = struct.pack("=IB3x8s", CAN_ERR_FLAG | 0x008 | 0x080, 8, bytes(8))
ids = [i for i in range(0x011, 0x7F0, 0x1D) if not 0x220 <= i < 0x240]
unk = [struct.pack("=IB3x8s", cid, k % 9, bytes((k * 37 + j) & 0xFF for j in range(8)))
       for k, cid in enumerate(ids)]
sent = errors = 0
sent_kind = [0, 0]  # error frames, unknown-ID frames
acc_e = acc_u = 0.0
k = 0
t0 = time.monotonic()
next_t = t0
while True:
    now = time.monotonic()
    if now - t0 >= duration_s:
        break
    if now < next_t:
        time.sleep(next_t - now)
        continue
    next_t += 0.01
    acc_e += err_hz * 0.01
    acc_u += unk_hz * 0.01
    while acc_e >= 1 or acc_u >= 1:
        for kind, take, frame in ((0, acc_e >= 1, err), (1, acc_u >= 1, unk[k % len(unk)])):
            if not take:
                continue
            try:
                s.send(frame)
                sent += 1
                sent_kind[kind] += 1
            except OSError:
                errors += 1
        if acc_u >= 1:
            acc_u -= 1
            k += 1
        if acc_e >= 1:
            acc_e -= 1
print(f"flood sent={sent} sent_error={sent_kind[0]} sent_unknown={sent_kind[1]} "
      f"errors={errors} seconds={time.monotonic() - t0:.3f}", flush=True)
"""


def flood_argv(channel: str, error_hz: float, unknown_hz: float, duration_s: float) -> list[str]:
    return [sys.executable, "-S", "-c", _FLOOD_SCRIPT, channel, repr(error_hz),
            repr(unknown_hz), repr(duration_s)]

