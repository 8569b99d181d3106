"""Zenoh interface of softarmd: key layout, wire codec, mocap input, commands, telemetry.

docs/zenoh.md describes the keys and payloads; softarmd.wire.keys is their source of truth.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from softarmd.lazy import lazy_exports

# Imported on first use: the recorder and the log reader take body names from wire.keys and
# must not load Zenoh for them.
_EXPORTS = {
    **dict.fromkeys(("REJECT_REASONS", "WIRE_VERSION", "PoseDecoder", "PoseSample"),
                    "softarmd.wire.codec"),
    **dict.fromkeys(("GAIN_SPECS", "Refusal", "Reply", "parse_command"),
                    "softarmd.wire.commands"),
    **dict.fromkeys(("DEFAULT_PREFIX", "QUAT_ORDER", "VERBS", "WireKeys"), "softarmd.wire.keys"),
    "MocapSubscriber": "softarmd.wire.mocap",
    **dict.fromkeys(("CommandClient", "CommandServer", "NoReplyError"), "softarmd.wire.rpc"),
    **dict.fromkeys(("SessionError", "open_session"), "softarmd.wire.session"),
    **dict.fromkeys(("TELEMETRY_FIELDS", "TelemetryPublisher"), "softarmd.wire.telemetry"),
}

if TYPE_CHECKING:
    from softarmd.wire.codec import REJECT_REASONS, WIRE_VERSION, PoseDecoder, PoseSample
    from softarmd.wire.commands import GAIN_SPECS, Refusal, Reply, parse_command
    from softarmd.wire.keys import DEFAULT_PREFIX, QUAT_ORDER, VERBS, WireKeys
    from softarmd.wire.mocap import MocapSubscriber
    from softarmd.wire.rpc import CommandClient, CommandServer, NoReplyError
    from softarmd.wire.session import SessionError, open_session
    from softarmd.wire.telemetry import TELEMETRY_FIELDS, TelemetryPublisher

__all__ = [
    "DEFAULT_PREFIX",
    "GAIN_SPECS",
    "QUAT_ORDER",
    "REJECT_REASONS",
    "TELEMETRY_FIELDS",
    "VERBS",
    "WIRE_VERSION",
    "CommandClient",
    "CommandServer",
    "MocapSubscriber",
    "NoReplyError",
    "PoseDecoder",
    "PoseSample",
    "Refusal",
    "Reply",
    "SessionError",
    "TelemetryPublisher",
    "WireKeys",
    "open_session",
    "parse_command",
]


__getattr__ = lazy_exports(__name__, _EXPORTS)
