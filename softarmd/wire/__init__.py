"""Zenoh interface of softarmd: key layout, wire codec, mocap input, commands, telemetry.

docs/zenoh.md describes the keys and payloads; softarmd.wire.keys is their source of truth.
"""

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
