"""The non-real-time side of the loop: telemetry, status, events, logging, gc, and the systemd
watchdog ping, sent only while the real-time core's cycles keep coming (a dead or stalled core
stops the pings: systemd restarts the service)."""

from __future__ import annotations

import gc
import logging
import threading
import time

log = logging.getLogger("softarmd")
WATCHDOG_EVERY_S = 0.25


class TelemetryThread:
    def __init__(self, loop, publisher, status_fn, notifier=None,
                 rate_hz: float = 50.0) -> None:
        self.loop = loop
        self.publisher = publisher  # TelemetryPublisher or None
        self.status_fn = status_fn
        self.notifier = notifier
        self.period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="softarmd-telemetry", daemon=True)
        self.last_cycle = 0
        self.last_t = time.monotonic()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.drain_events()

    def drain_events(self) -> None:
        ev = self.loop.events
        while ev:
            _t_ns, kind, message, data = ev.popleft()
            level = logging.WARNING if kind == "fault" else logging.INFO
            log.log(level, "%s: %s", kind, message)
            if self.publisher is not None:
                try:
                    self.publisher.publish_event(kind, message, data)
                except Exception as e:  # a telemetry failure never reaches the loop
                    log.debug("event publish failed: %s", e)

    def _run(self) -> None:
        next_status = time.monotonic()
        next_gc = time.monotonic() + 1.0
        next_wd = time.monotonic()
        watchdog_ok = getattr(self.loop, "watchdog_ok", None)  # the core's proxy has it
        while not self._stop.wait(self.period_s):
            self.drain_events()
            lp = self.loop
            with lp.tele_lock:
                snap = dict(lp.tele)
            now = time.monotonic()
            if snap:
                dc = snap.get("cycle", 0) - self.last_cycle
                dt = now - self.last_t
                snap["loop_rate_hz"] = dc / dt if dt > 0 else 0.0
                self.last_cycle, self.last_t = snap.get("cycle", 0), now
                if self.publisher is not None:
                    try:
                        self.publisher.publish_telemetry(snap)
                    except Exception as e:
                        log.debug("telemetry publish failed: %s", e)
            if now >= next_status:
                next_status = now + 1.0
                try:
                    status = self.status_fn()
                    if self.publisher is not None:
                        self.publisher.publish_status(status)
                    if self.notifier is not None:
                        self.notifier.status(
                            f"{status['state']} {status['controller']} "
                            f"{snap.get('loop_rate_hz', 0):.0f} Hz, overruns {lp.overruns}, "
                            f"faults {','.join(status['faults']) or 'none'}")
                except Exception as e:
                    log.debug("status publish failed: %s", e)
            if watchdog_ok is not None and self.notifier is not None and now >= next_wd:
                next_wd = now + WATCHDOG_EVERY_S
                if watchdog_ok():
                    self.notifier.watchdog()
            if now >= next_gc:
                # The loop runs with the collector disabled; young generations are collected
                # here, off the real-time thread, so memory cannot creep.
                next_gc = now + 1.0
                gc.collect(0)
