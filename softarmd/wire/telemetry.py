"""TelemetryPublisher: telemetry, status and events from the daemon's non-real-time thread.

Each payload is a v1 JSON object stamped with ``t_pub_ns`` (CLOCK_REALTIME ns at publish).
Documented fields are listed below (docs/zenoh.md repeats them with examples); producers may
add fields, consumers must ignore fields they do not know. numpy arrays become lists and
non-finite floats become null (strict JSON).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from typing import Any

import zenoh

from softarmd.daemon.states import STATE_NAMES
from softarmd.wire.codec import (
    MIME,
    SCHEMA_EVENT,
    SCHEMA_STATUS,
    SCHEMA_TELEMETRY,
    dumps,
)
from softarmd.wire.keys import WireKeys, check_chunk

# name -> (type, unit/meaning). The one list of telemetry fields (softarmctl watch reads it).
TELEMETRY_FIELDS: dict[str, tuple[str, str]] = {
    "t": ("float", "s, daemon CLOCK_MONOTONIC time of the control cycle"),
    "state": ("str", f"daemon state machine state: {', '.join(STATE_NAMES)}"),
    "controller": ("str", "active controller: AC (adaptive sliding mode) or ID (inverse dyn.)"),
    "tip_error_m": ("float", "m, |x - x_d| of the last segment tip"),
    "x": ("list[3]", "m, measured tip position, world frame"),
    "x_d": ("list[3]", "m, desired tip position, world frame"),
    "q": ("list[float]", "configuration vector of the arm model"),
    "p_cmd_bar": ("list[6]", "bar gauge, commanded chamber pressures, seg1 c1..c3, seg2 c1..c3"),
    "p_meas_bar": ("list[6]", "bar gauge, measured chamber pressures, same order"),
    "loop_rate_hz": ("float", "Hz, control-loop rate measured over the telemetry window"),
    "wake_latency_us": ("float", "us, worst wake-up latency over the telemetry window"),
    "work_time_us": ("float", "us, worst compute time of one cycle over the window"),
    "mocap_to_can_ms": ("float|null", "ms, worst over the window of a mocap frame's capture "
                        "stamp to the CAN frame answering it (wall clock); null: no new frame"),
    "overruns": ("int", "cycles that missed their deadline since start"),
    "faults": ("list[str]", "active fault codes (empty when healthy)"),
}

STATUS_FIELDS: dict[str, tuple[str, str]] = {
    "state": ("str", "daemon state, as in telemetry"),
    "controller": ("str", "AC or ID"),
    "armed": ("bool", "valves enabled"),
    "trajectory": ("str|null", "running trajectory (circle, star, waypoints) or null"),
    "queued": ("str|null", "the run queued to start when the running one ends, or null"),
    "planning": ("str|null", "the run being planned, or null"),
    "faults": ("list[str]", "active fault codes"),
    "uptime_s": ("float", "s since daemon start"),
    "gains": ("object", "current gains by name (see commands.GAIN_SPECS)"),
    "mocap_rejected": ("object", "mocap rejection counts by reason"),
}

EVENT_FIELDS: dict[str, tuple[str, str]] = {
    "kind": ("str", "event kind, also the last key chunk: fault, state, command, warning, info"),
    "message": ("str", "human-readable one-line description"),
    "data": ("object", "kind-specific details"),
}

MAX_EVENT_KINDS = 32


class TelemetryPublisher:
    """Publishes on ``{prefix}/telemetry``, ``{prefix}/status`` and ``{prefix}/events/{kind}``.

    Thread-safe. Raises TypeError (naming the field) for values with no JSON form and
    ValueError for an invalid event kind; nothing is published then.
    """

    def __init__(self, session: zenoh.Session, keys: WireKeys) -> None:
        self._session = session
        self._keys = keys
        self._lock = threading.Lock()
        # Telemetry is a stream: drop under congestion rather than block the publishing thread.
        self._telemetry = session.declare_publisher(
            keys.telemetry,
            encoding=zenoh.Encoding(MIME).with_schema(SCHEMA_TELEMETRY),
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._status = session.declare_publisher(
            keys.status,
            encoding=zenoh.Encoding(MIME).with_schema(SCHEMA_STATUS),
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._events: dict[str, zenoh.Publisher] = {}

    def publish_telemetry(self, fields: Mapping[str, Any]) -> None:
        self._telemetry.put(self._encode(fields))

    def publish_status(self, fields: Mapping[str, Any]) -> None:
        self._status.put(self._encode(fields))

    def publish_event(self, kind: str, message: str, data: Mapping[str, Any] | None = None) -> None:
        """Events are rare and matter (faults): sent reliably, blocking under congestion."""
        check_chunk(kind, "event kind")
        payload = self._encode({"kind": kind, "message": str(message), "data": dict(data or {})})
        with self._lock:
            pub = self._events.get(kind)
            if pub is None:
                if len(self._events) >= MAX_EVENT_KINDS:
                    raise ValueError(f"more than {MAX_EVENT_KINDS} distinct event kinds")
                pub = self._session.declare_publisher(
                    self._keys.event(kind),
                    encoding=zenoh.Encoding(MIME).with_schema(SCHEMA_EVENT),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH,
                )
                self._events[kind] = pub
        pub.put(payload)

    @staticmethod
    def _encode(fields: Mapping[str, Any]) -> bytes:
        if not isinstance(fields, Mapping):
            raise TypeError(f"fields must be a mapping, got {type(fields).__name__}")
        body = dict(fields)
        body["t_pub_ns"] = time.time_ns()
        return dumps(body)

    def close(self) -> None:
        with self._lock:
            pubs = [self._telemetry, self._status, *self._events.values()]
            self._events = {}
        for pub in pubs:
            try:
                pub.undeclare()
            except Exception:
                pass  # session already closed

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
