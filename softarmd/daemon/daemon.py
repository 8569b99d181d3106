"""`Daemon`: builds every part from the configuration, runs the loop thread, shuts down cleanly.

Start-up order: compiled controller and kinematics (built or loaded from the cache, never in
the loop) -> CAN driver -> Zenoh session, mocap subscriber, command server, telemetry ->
recorder -> loop thread (real-time settings applied there) -> telemetry thread.
Shutdown reverses it; the loop vents the valves on its way out.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
from pathlib import Path

from drivers.valve_driver import ValveBusConfig, ValveDriver
from softarmd.control import Controller
from softarmd.daemon.commands import CommandHandler
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.loop import ControlLoop
from softarmd.daemon.notify import Notifier
from softarmd.daemon.planner import ProcessPlanner
from softarmd.daemon.rt import apply_realtime
from softarmd.daemon.states import STATE_NAMES, State
from softarmd.daemon.telemetry_thread import TelemetryThread
from softarmd.estimate import ConfigurationEstimator
from softarmd.model import ArmModel
from softarmd.recording import CycleLayout, Recorder
from softarmd.wire.keys import WireKeys
from softarmd.wire.mocap import MocapSubscriber
from softarmd.wire.rpc import CommandServer
from softarmd.wire.session import open_session
from softarmd.wire.telemetry import TelemetryPublisher

log = logging.getLogger("softarmd")
SWITCH_INTERVAL_S = 2e-4


class StartupError(RuntimeError):
    """A configured resource is unusable (e.g. the recording directory); nothing is running."""


class Daemon:
    def __init__(self, cfg: DaemonConfig, *, can_bus=None, zenoh_session=None,
                 record_dir: Path | None = None) -> None:
        self.cfg = cfg
        self.notifier = Notifier()
        params = cfg.arm.params()
        n = params.n
        gains, id_gains = cfg.controller_gains()  # a Gamma list is refused by the config
        ac = cfg.controller.ac
        log.info("building the compiled controller (cached after the first run)")
        self.controller = Controller(
            params, dt=cfg.loop.period_s, p_max_bar=cfg.limits.pressure_max_bar,
            gains=gains, id_gains=id_gains, pid_gains=cfg.controller.pid.gains(),
            payload_columns=ac.payload_columns)
        self.kinematics = ArmModel(params)
        est = cfg.estimator
        self.estimator = ConfigurationEstimator(n, meas_std=est.meas_std_rad,
                                                accel_std=est.accel_std_rad_s2)
        self.valves = ValveDriver(ValveBusConfig(
            interface=cfg.can.interface, channel=cfg.can.channel,
            n_chambers=params.n_chambers, node_id=cfg.can.node_id,
            limit_bar=cfg.limits.pressure_max_bar,
            heartbeat_timeout_s=cfg.limits.valve_heartbeat_timeout_s,
            bitrate=cfg.can.bitrate), bus=can_bus)
        self._own_session = zenoh_session is None
        self.session = zenoh_session
        try:
            z = cfg.zenoh
            self.session = zenoh_session or open_session(
                z.config, listen=list(z.listen) or None, connect=list(z.connect) or None,
                mode=z.mode)
            self.keys = WireKeys(z.prefix, n)
            self.mocap = MocapSubscriber(self.session, self.keys, stale_s=cfg.limits.mocap_stale_s,
                                         speed_max_m_s=cfg.limits.mocap_speed_max_m_s)
            self.recorder = None
            rc = cfg.recording
            self.recorder_dir = record_dir or rc.directory
            if rc.enabled:
                layout = CycleLayout(n + 1, 2 * n, params.n_chambers, self.controller.r,
                                     state_names=STATE_NAMES)
                self.recorder = Recorder(self.recorder_dir, layout, queue_len=rc.queue_len,
                                         rotate_bytes=rc.rotate_bytes, rotate_s=rc.rotate_s,
                                         prefix=cfg.arm.name, foxglove_every=5)
            self.loop = ControlLoop(cfg, valves=self.valves, mocap_source=self.mocap,
                                    controller=self.controller, estimator=self.estimator,
                                    recorder=self.recorder, notifier=self.notifier)
            gamma = ac.Gamma if isinstance(ac.Gamma, int | float) else 1.0
            # Runs are planned in a worker process, started now so it is ready for the first.
            self.planner = ProcessPlanner(params, avoid_cpu=cfg.loop.cpu)
            self.handler = CommandHandler(self.loop, gamma_scale=float(gamma),
                                          planner=self.planner)
            self.server = CommandServer(self.session, self.keys, self.handler)
            self.publisher = TelemetryPublisher(self.session, self.keys)
            self.telemetry = TelemetryThread(self.loop, self.publisher, self.handler.status,
                                             self.notifier, cfg.telemetry.rate_hz)
        except BaseException:
            # A half-built daemon must not keep a bus or a session open: either keeps the
            # process alive after main() returns.
            self._close_interfaces()
            raise
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rt_notes: list[str] = []

    def start(self) -> None:
        """Start the recorder, loop and telemetry threads. Raises StartupError, with nothing
        started, when the recording directory cannot be created or written."""
        if self.recorder is not None:
            try:
                self.recorder.start()
            except OSError as e:
                self.recorder = self.loop.recorder = None  # never started: nothing to close
                cause = e.__cause__ if isinstance(e.__cause__, OSError) else e
                raise StartupError(f"recording.directory: cannot write recordings to "
                                   f"{self.recorder_dir}: {cause.strerror or cause}") from None
        # The loop thread must get the interpreter lock back promptly when its deadline
        # comes; with the default 5 ms switch interval a busy thread (Zenoh callbacks, the
        # recorder, an in-process plant) could hold it for a whole 5 ms.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread = threading.Thread(target=self._run_loop, name="softarmd-loop",
                                        daemon=True)
        self._thread.start()
        self.telemetry.start()

    def _run_loop(self) -> None:
        lc = self.cfg.loop
        self.rt_notes = apply_realtime(sched_fifo=lc.sched_fifo, priority=lc.priority,
                                       cpu=lc.cpu, mlockall=lc.mlockall)
        for note in self.rt_notes:
            log.info("real time: %s", note)
        if lc.freeze_gc:
            gc.collect()
            gc.freeze()  # start-up objects leave the collector's view
            gc.disable()  # collections run off the loop (telemetry thread, generation 0)
        try:
            self.loop.run(self._stop)
        finally:
            if lc.freeze_gc:
                gc.enable()

    @property
    def state(self) -> State:
        return self.loop.state

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._stop.wait(timeout_s)

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        """Vent, stop the loop, flush the log, close every interface."""
        self.notifier.stopping()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._thread is not None:
            self.telemetry.stop()
        if self.recorder is not None:
            self.recorder.close()
        self._close_interfaces()

    def _close_interfaces(self) -> None:
        """Undeclare, vent, close the bus and the session; for parts that exist."""
        for name in ("server", "handler", "publisher", "mocap"):
            part = getattr(self, name, None)
            try:
                if part is not None:
                    part.close()
            except Exception as e:
                log.debug("close of %s failed: %s", name, e)
        try:
            self.valves.vent()
        except Exception as e:  # a bus already down: the node vents on its own watchdog
            log.debug("vent on close failed: %s", e)
        finally:
            self.valves.close()
        if self._own_session and self.session is not None:
            self.session.close()

    def __enter__(self) -> Daemon:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
