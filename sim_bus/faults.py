"""Fault injection for the virtual plant: typed fault commands, their JSON form, a queryable.

A fault command is a Zenoh query on ``{prefix}/sim/{fault}`` whose payload is a v1 JSON object
(``{"v": 1, ...fields}``; an empty payload means ``{"v": 1}``), answered with one reply in the
command reply schema ``{"v": 1, "ok": bool, "reason": str, "data": {...}}`` (docs/zenoh.md,
section 5). The same dataclasses are what the plant's methods build, so a fault is validated
by one set of rules whether it comes from a method, the sim configuration or the wire.

Faults and their fields (docs/sim_bus.md has the full table):

    mocap_dropout  on: bool, bodies: [str] (default all)   stop / resume publishing bodies
    mocap_freeze   on: bool                                 republish the last pose, new stamps
    node_silence   on: bool                                 node sends nothing, ignores frames
    can_noise      error_frames_hz, unknown_frames_hz       error frames / unknown IDs on CAN
    payload        kg in [0, 1]                             change the true tip payload now
    clear          -                                        end every fault but the payload
    status         -                                        reply data describes the plant
"""

from collections.abc import Callable
from dataclasses import fields
from typing import Annotated, Any, ClassVar

import zenoh
from pydantic import Field

from softarmd.daemon.config import ConfigError, Flag, Table, checked, number, table, validate
from softarmd.wire.codec import PayloadError, dumps, loads_object
from softarmd.wire.commands import MAX_REASON_CHARS, Refusal, Reply
from softarmd.wire.keys import WireKeys, check_chunk, check_prefix
from softarmd.wire.query_server import QueryServer
from softarmd.wire.rpc import CommandClient

MAX_FAULT_BYTES = 4096
# A 1 Mbit/s bus carries at most ~8000 frames/s; above that a flood is only a CPU burner.
MAX_NOISE_HZ = 20_000.0
MAX_PAYLOAD_KG = 1.0  # ArmPlant's bound: beyond it the hanging arm model is meaningless


@table("mocap_dropout")
class MocapDropout(Table):
    """Stop publishing ``bodies`` (``on``), or resume them; ``()`` means every body."""

    name: ClassVar[str] = "mocap_dropout"
    on: Flag
    bodies: Annotated[tuple[checked(lambda b: check_chunk(b, "body")), ...],
                      Field(max_length=64)] = ()


@table("mocap_freeze")
class MocapFreeze(Table):
    """Republish the last published pose (new timestamps and seq) while ``on``."""

    name: ClassVar[str] = "mocap_freeze"
    on: Flag


@table("node_silence")
class NodeSilence(Table):
    """The valve node sends nothing (no feedback, no heartbeat) and ignores every frame."""

    name: ClassVar[str] = "node_silence"
    on: Flag


@table("can_noise")
class CanNoise(Table):
    """Error frames and frames on IDs nobody owns, at these rates [frames/s] (0 = off)."""

    name: ClassVar[str] = "can_noise"
    error_frames_hz: number(ge=0, le=MAX_NOISE_HZ) = 0.0
    unknown_frames_hz: number(ge=0, le=MAX_NOISE_HZ) = 0.0


@table("payload")
class Payload(Table):
    """Set the true tip payload [kg] now (the controller's model is not told)."""

    name: ClassVar[str] = "payload"
    kg: number(ge=0, le=MAX_PAYLOAD_KG)


@table("clear")
class Clear(Table):
    """End mocap dropout and freeze, node silence and CAN noise (the payload stays)."""

    name: ClassVar[str] = "clear"


@table("status")
class Status(Table):
    """Change nothing; the reply data describes the plant."""

    name: ClassVar[str] = "status"


FaultCommand = MocapDropout | MocapFreeze | NodeSilence | CanNoise | Payload | Clear | Status
FAULT_TYPES: dict[str, type] = {
    c.name: c for c in (MocapDropout, MocapFreeze, NodeSilence, CanNoise, Payload, Clear, Status)
}
FAULT_NAMES = tuple(FAULT_TYPES)


def fault_from_fields(name: Any, obj: dict[str, Any]) -> FaultCommand:
    """Build the fault ``name`` from its fields (no ``"v"``); raises ValueError saying why
    (every problem, ``"payload.kg: must be <= 1, got 2"``)."""
    if not isinstance(name, str) or name not in FAULT_TYPES:
        raise ValueError(f"unknown fault {name!r}; expected one of {', '.join(FAULT_NAMES)}")
    return validate(FAULT_TYPES[name], obj, prefix=name)  # type: ignore[no-any-return]


def parse_fault(name: str, payload: bytes | bytearray | memoryview | str | None
                ) -> FaultCommand | Refusal:
    """Parse a query payload for fault ``name``. Never raises: the fault or a Refusal."""
    try:
        if payload is None or len(payload) == 0:
            obj: dict[str, Any] = {"v": 1}
        else:
            try:
                obj = loads_object(payload, MAX_FAULT_BYTES)
            except PayloadError as e:
                return Refusal(f"{name}: {e}"[:MAX_REASON_CHARS], e.field)
        obj = {k: v for k, v in obj.items() if k != "v"}
        return fault_from_fields(name, obj)
    except ConfigError as e:
        return Refusal("; ".join(e.errors)[:MAX_REASON_CHARS])
    except ValueError as e:
        return Refusal(str(e)[:MAX_REASON_CHARS])
    except Exception as e:  # hostile input must never raise into the Zenoh callback
        return Refusal(f"{name!r}: invalid fault command ({type(e).__name__})")


def fault_fields(cmd: FaultCommand) -> dict[str, Any]:
    """The JSON fields (without ``"v"``) that :func:`parse_fault` turns back into ``cmd``."""
    return {f.name: (list(v) if isinstance(v := getattr(cmd, f.name), tuple) else v)
            for f in fields(cmd)}


def sim_key(prefix: str, fault: str) -> str:
    """``{prefix}/sim/{fault}``: the key of one fault command."""
    check_prefix(prefix)
    if fault not in FAULT_TYPES:
        raise ValueError(f"unknown fault {fault!r}; expected one of {', '.join(FAULT_NAMES)}")
    return f"{prefix}/sim/{fault}"


def sim_key_all(prefix: str) -> str:
    return f"{check_prefix(prefix)}/sim/*"


FaultHandler = Callable[[FaultCommand], Reply]


def _fault_error(cmd: FaultCommand, e: Exception) -> str:
    return f"{cmd.name}: {type(e).__name__}: {e}"


class FaultServer(QueryServer[FaultCommand]):
    """Declares ``{prefix}/sim/*`` and answers every query with one reply (the generic
    QueryServer): invalid fault commands are refused there (the handler never sees them);
    ``handler`` runs in the Zenoh callback thread, serialised, and its exceptions become
    refusals naming the fault."""

    def __init__(self, session: zenoh.Session, prefix: str, handler: FaultHandler) -> None:
        super().__init__(session, f"{check_prefix(prefix)}/sim/", parse_fault, handler,
                         what="fault", error_reason=_fault_error)


def call_fault(session: zenoh.Session, prefix: str, fault: str, /, *, timeout_s: float = 2.0,
               **fields_: Any) -> Reply:
    """Send one fault command and wait (bounded) for the reply.

    Raises softarmd.wire.NoReplyError when nothing answers (no plant on that prefix) and
    ValueError for an unknown fault or fields without a strict JSON form (nothing is sent).
    """
    key = sim_key(prefix, fault)
    try:
        payload = dumps(fields_, strict=True)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{fault}: {e}") from None
    return CommandClient(session, WireKeys(prefix)).call_raw(key, payload, timeout_s=timeout_s)
