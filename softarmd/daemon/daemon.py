"""`Daemon`: the companion process; builds every part, starts the real-time core, shuts down.

Start-up order: the real-time core (softarmd/daemon/core.py: compiled controller, estimator and
CAN driver, built in its own process, or in a thread for the in-process `virtual` bus) and the
shared segment -> Zenoh session, mocap subscriber, command server, telemetry -> recorder ->
the core's loop (real-time settings applied there) -> telemetry thread. Shutdown reverses it;
the core vents the valves on its way out and the recorder gets every cycle it left.
"""

from __future__ import annotations

import logging
import sys
import threading
from pathlib import Path

from softarmd.daemon.commands import CommandHandler
from softarmd.daemon.companion import CoreLink, CoreProxy, SharedMocapSubscriber
from softarmd.daemon.config import DaemonConfig
from softarmd.daemon.notify import Notifier
from softarmd.daemon.planner import ProcessPlanner
from softarmd.daemon.rt import process_avoid_cpu, process_fifo
from softarmd.daemon.states import State
from softarmd.daemon.telemetry_thread import TelemetryThread
from softarmd.recording import Recorder
from softarmd.wire.keys import WireKeys
from softarmd.wire.rpc import CommandServer
from softarmd.wire.session import open_session
from softarmd.wire.telemetry import TelemetryPublisher

log = logging.getLogger("softarmd")
SWITCH_INTERVAL_S = 2e-4
# With loop.sched_fifo the companion's threads run SCHED_FIFO too, far below the core
# (loop.priority) and a plant: the mocap frames reach the core through its Zenoh callbacks,
# which a loaded host otherwise delayed past the 50 ms staleness limit (docs/realtime.md).
COMPANION_FIFO_PRIORITY = 10


class StartupError(RuntimeError):
    """A configured resource is unusable (e.g. the recording directory); nothing is running."""


class Daemon:
    def __init__(self, cfg: DaemonConfig, *, zenoh_session=None, record_dir: Path | None = None,
                 core_in_thread: bool | None = None) -> None:
        """`core_in_thread`: None chooses by CAN interface (a thread for `virtual` only)."""
        self.cfg = cfg
        self.notifier = Notifier()
        params = cfg.arm.params()
        n = params.n
        ac = cfg.controller.ac
        log.info("starting the real-time core (the compiled controller is cached after the "
                 "first run)")
        self.core = CoreLink(cfg, in_thread=core_in_thread)
        self._own_session = zenoh_session is None
        self.session = zenoh_session
        try:
            z = cfg.zenoh
            self.session = zenoh_session or open_session(
                z.config, listen=list(z.listen) or None, connect=list(z.connect) or None,
                mode=z.mode)
            self.keys = WireKeys(z.prefix, n)
            self.mocap = SharedMocapSubscriber(self.session, self.keys, n_bodies=n + 1,
                                               stale_s=cfg.limits.mocap_stale_s,
                                               speed_max_m_s=cfg.limits.mocap_speed_max_m_s)
            self.mocap.seqlock = self.core.mocap
            self.recorder = None
            rc = cfg.recording
            self.recorder_dir = record_dir or rc.directory
            if rc.enabled:
                self.recorder = Recorder(self.recorder_dir, self.core.shape.cycle_layout(),
                                         queue_len=rc.queue_len, rotate_bytes=rc.rotate_bytes,
                                         rotate_s=rc.rotate_s, prefix=cfg.arm.name,
                                         foxglove_every=5)
            self.loop = CoreProxy(cfg, self.core, self.mocap)
            gamma = ac.Gamma if isinstance(ac.Gamma, int | float) else 1.0
            # Runs are planned in a worker process, started now so it is ready for the first.
            self.planner = ProcessPlanner(params, avoid_cpu=cfg.loop.cpu,
                                          realtime=cfg.loop.sched_fifo)
            self.handler = CommandHandler(self.loop, gamma_scale=float(gamma),
                                          planner=self.planner)
            self.server = CommandServer(self.session, self.keys, self.handler)
            self.publisher = TelemetryPublisher(self.session, self.keys)
            self.telemetry = TelemetryThread(self.loop, self.publisher, self.handler.status,
                                             self.notifier, cfg.telemetry.rate_hz)
        except BaseException:
            # A half-built daemon must not keep the core or a session: either keeps the
            # process alive after main() returns.
            self._close_interfaces()
            raise
        self._stop = threading.Event()
        self._started = False
        self._core_dropped = 0
        self.rt_notes: list[str] = []

    def start(self) -> None:
        """Start the recorder, the core's loop and the telemetry thread. Raises StartupError,
        with nothing started, when the recording directory cannot be created or written."""
        if self.recorder is not None:
            try:
                self.recorder.start()
            except OSError as e:
                self.recorder = None  # never started: nothing to close
                cause = e.__cause__ if isinstance(e.__cause__, OSError) else e
                raise StartupError(f"recording.directory: cannot write recordings to "
                                   f"{self.recorder_dir}: {cause.strerror or cause}") from None
            self.core.on_event = self.recorder.event
            self.core.record_sink = self._record
        # The thread the mocap arrives on (a Zenoh callback) must get the interpreter lock
        # promptly from the recorder's, telemetry's and the mailbox's threads: every frame
        # waits for it before the core can see it (the default switch interval is 5 ms). So
        # must an in-process core's thread (virtual bus) at its deadline.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._started = True
        self.core.start()
        self.rt_notes = list(self.core.rt_notes)
        lc = self.cfg.loop
        if lc.sched_fifo and not self.core.in_thread and lc.priority > COMPANION_FIFO_PRIORITY:
            self.rt_notes.append(process_fifo(COMPANION_FIFO_PRIORITY))
        if lc.cpu >= 0 and not self.core.in_thread:  # the core's CPU is the core's alone
            self.rt_notes.append(process_avoid_cpu(lc.cpu))
        for note in self.rt_notes:
            log.info("real time: %s", note)
        self.notifier.ready()
        self.telemetry.start()

    def _record(self, row) -> None:
        """One cycle record from the core's ring into the recorder's (companion side)."""
        rec = self.recorder
        lost = int(self.core.records.dropped[0])  # the core's ring was full: count those too
        if lost != self._core_dropped:
            rec.dropped += lost - self._core_dropped
            self._core_dropped = lost
        slot = rec.slot()
        if slot is None:
            return
        slot.setfield(row, row.dtype)  # one copy; commit() then sets its dropped_total
        rec.commit()

    @property
    def state(self) -> State:
        return self.loop.state

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._stop.wait(timeout_s)

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        """Vent, stop the core, flush the log, close every interface."""
        self.notifier.stopping()
        self._stop.set()
        self.core.stop()  # the core vents and records its last cycle; drained here
        if self._started:
            self.telemetry.stop()
        if self.recorder is not None:
            self.recorder.close()
        self._close_interfaces()

    def _close_interfaces(self) -> None:
        """Undeclare, stop the core, close the session; for parts that exist."""
        for name in ("server", "handler", "publisher", "mocap"):
            part = getattr(self, name, None)
            try:
                if part is not None:
                    part.close()
            except Exception as e:
                log.debug("close of %s failed: %s", name, e)
        self.core.close()
        if self._own_session and self.session is not None:
            self.session.close()

    def __enter__(self) -> Daemon:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
