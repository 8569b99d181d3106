"""Command schema: JSON query payloads -> frozen typed dataclasses, or a Refusal saying why.

Every command is a Zenoh query on ``{prefix}/cmd/{verb}`` whose payload is a JSON object with
``"v": 1`` plus the verb's fields (an empty payload means "no fields"). Validation is total:
wrong types, NaN/inf, values outside the documented ranges, unknown or missing fields, unknown
verbs and oversized waypoint lists are all refused, and a refused command reaches no handler,
so it changes nothing. Ranges of gains are softarmd.control.gain_bounds', the ones the config
file and the controller apply too: sanity bounds, not tuning advice.

Each verb's payload is declared once as a pydantic model (`_SCHEMAS`) that builds the command;
the commands themselves are plain frozen dataclasses, since code that builds one directly is not
a client (and the daemon still checks what it applies, gains by the controller's validate()).
"""

from __future__ import annotations

import json
import reprlib
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Annotated, Any, ClassVar, Literal, get_args

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    TypeAdapter,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic_core import PydanticCustomError

from softarmd.control.gain_bounds import AC_BOUNDS, GAMMA_SCALE_BOUND, ID_BOUNDS, Bound
from softarmd.control.names import CONTROLLERS
from softarmd.wire.codec import PayloadError, loads_object
from softarmd.wire.keys import VERBS

MAX_COMMAND_BYTES = 256 * 1024
MAX_WAYPOINTS = 1000
# Sanity bound on a waypoint coordinate (world frame); reachability is the planner's job.
MAX_ABS_WAYPOINT_M = 2.0
MAX_TRAJECTORY_DURATION_S = 3600.0
MAX_REASON_CHARS = 500
MAX_COMMAND_TIMEOUT_S = 3600.0

Speed = Literal["low", "high"]
Controller = str  # one of CONTROLLERS (softarmd.control.names)
SPEEDS: tuple[str, ...] = get_args(Speed)


@dataclass(frozen=True)
class GainSpec:
    """A gain settable on the wire: its bound (control.gain_bounds), controller and meaning."""

    bound: Bound
    controller: Controller
    doc: str

    def admits(self, x: float) -> bool:
        return self.bound.admits(x)

    def interval(self, name: str) -> str:
        return self.bound.interval(name)


# The settable gains, by wire name. AC = adaptive sliding-mode, ID = inverse dynamics.
GAIN_SPECS: dict[str, GainSpec] = {
    "Lambda": GainSpec(AC_BOUNDS["Lambda"], "AC",
                       "gain of the sliding surface s = e' + Lambda sig^alpha(e)"),
    "alpha": GainSpec(AC_BOUNDS["alpha"], "AC", "exponent of sig^alpha(e) = |e|^alpha sign(e)"),
    "K_D": GainSpec(AC_BOUNDS["K_D"], "AC", "gain on the sliding variable s in the law"),
    "Gamma_scale": GainSpec(GAMMA_SCALE_BOUND, "AC",
                            "scale applied to every adaptation gain Gamma of a_hat"),
    "Psi": GainSpec(AC_BOUNDS["Psi"], "AC", "adaptation gain of the robust term b_hat"),
    "boundary_layer": GainSpec(AC_BOUNDS["boundary"], "AC",
                               "thickness Phi of sat(s / Phi) replacing sign(s), rad/s"),
    "Kp": GainSpec(ID_BOUNDS["Kp"], "ID", "proportional gain, 1/s^2"),
    "Kd": GainSpec(ID_BOUNDS["Kd"], "ID", "derivative gain, 1/s"),
}


@dataclass(frozen=True)
class Refusal:
    """Why a command was refused; ``reason`` names the offending field."""

    reason: str
    field: str = ""


@dataclass(frozen=True)
class Reply:
    """The answer to a command: accepted (ok) or refused, why, and optional result data."""

    ok: bool
    reason: str = ""
    data: dict[str, Any] = field(default_factory=dict)


# --- command types -----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class _Command:
    """Fields every command may carry; not part of a command's identity (equality).

    A subclass names its verb (``class Arm(_Command, verb="arm")``); one without fields of its
    own needs no decorator: it inherits the frozen dataclass (equality by class and fields).
    """

    verb: ClassVar[str]
    # The requester's timeout [s], optional wire field "timeout_s": the daemon starts nothing
    # for a command after the requester has given up (docs/zenoh.md, "Timeouts").
    timeout_s: float | None = field(default=None, compare=False)
    # Set by the command server on receipt: CLOCK_MONOTONIC ns after which the command must
    # not start. None: no deadline.
    deadline_ns: int | None = field(default=None, compare=False, repr=False)

    def __init_subclass__(cls, verb: str = "", **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if verb:
            cls.verb = verb


class Arm(_Command, verb="arm"):
    """IDLE -> ARMED, if mocap and the valve node are healthy (valves stay vented until a run)."""


class Disarm(_Command, verb="disarm"):
    """ARMED -> IDLE."""


@dataclass(frozen=True)
class _Loop(_Command, verb="run"):
    """A closed path (circle or star) at a named speed."""

    speed: Speed = "low"


class RunCircle(_Loop):
    """The paper's circle."""


class RunStar(_Loop):
    """The paper's five-pointed star."""


@dataclass(frozen=True)
class RunWaypoints(_Command, verb="run"):
    """Tip waypoints in the world frame (m), reached at strictly increasing times (s)."""

    points_m: tuple[tuple[float, float, float], ...]
    times_s: tuple[float, ...]

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in m and (N,) times in s, as fresh float64 arrays."""
        return np.array(self.points_m, dtype=float), np.array(self.times_s, dtype=float)


class Stop(_Command, verb="stop"):
    """Finish the current motion gracefully (hold position); stays armed."""


class EStop(_Command, verb="estop"):
    """Emergency stop: vent to safe pressures and latch ESTOP until ``reset``."""


class Reset(_Command, verb="reset"):
    """Leave FAULT/ESTOP (back to IDLE)."""


@dataclass(frozen=True)
class SelectController(_Command, verb="select_controller"):
    controller: Controller


@dataclass(frozen=True)
class SetGains(_Command, verb="set_gains"):
    """A non-empty set of named gains; names and ranges from :data:`GAIN_SPECS`."""

    gains: tuple[tuple[str, float], ...]  # sorted by name, so equal sets compare equal

    def as_dict(self) -> dict[str, float]:
        return dict(self.gains)

    def get(self, name: str, default: float | None = None) -> float | None:
        return self.as_dict().get(name, default)


class ResetAdaptation(_Command, verb="reset_adaptation"):
    """Reset the adaptive controller's estimates (a_hat, b_hat)."""


class Status(_Command, verb="status"):
    """Change nothing; the reply data is the status object."""


Command = (Arm | Disarm | RunCircle | RunStar | RunWaypoints | Stop | EStop | Reset
           | SelectController | SetGains | ResetAdaptation | Status)
_TRAJECTORY_OF: dict[type, str] = {RunCircle: "circle", RunStar: "star", RunWaypoints: "waypoints"}


# --- payload schemas ---------------------------------------------------------------------


def _show(x: Any) -> str:
    """A JSON value as the client wrote it, short."""
    return json.dumps(x) if x is None or isinstance(x, bool) else reprlib.repr(x)


def _refuse(message: str, at: tuple[str | int, ...] = ()) -> Any:
    """Refuse a value with `message`; `at` is the offending part's path below the validated one."""
    raise PydanticCustomError("refused", "{message}", {"message": message, "at": at})


def _within(bound: Bound, name: str, unit: str = "") -> Any:
    """A finite number (an integer will do, a boolean will not) that `bound` admits."""

    def check(x: float) -> float:
        if not bound.admits(x):
            _refuse(f"must satisfy {bound.interval(name)}{unit}, got {x!r}")
        return x

    return Annotated[float, Strict(), AfterValidator(check)]


def _increasing(times: list[float]) -> list[float]:
    for i in range(1, len(times)):
        if times[i] <= times[i - 1]:
            _refuse(f"times must be strictly increasing, got {times[i]!r} after {times[i - 1]!r}",
                    (i,))
    return times


Coordinate = _within(Bound(-MAX_ABS_WAYPOINT_M, MAX_ABS_WAYPOINT_M), "coordinate", " m")
Point = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]  # [x, y, z] in m
Time = _within(Bound(0.0, MAX_TRAJECTORY_DURATION_S), "t", " s")
Timeout = _within(Bound(0.0, MAX_COMMAND_TIMEOUT_S, lo_open=True), "timeout_s", " s")


class _Schema(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class _Fields(_Schema):
    """A verb's payload (without ``"v"``); every verb admits ``timeout_s``."""

    makes: ClassVar[type[_Command]]
    # Default not validated: absent means no timeout, while null is refused.
    timeout_s: Timeout = Field(default=None)

    def command(self) -> Command:
        return self.makes(**self.model_dump())  # type: ignore[return-value]


def _plain(cls: type[_Command]) -> type[_Fields]:
    """The payload of a verb without fields of its own."""
    return type(f"_{cls.__name__}Fields", (_Fields,), {"makes": cls, "__module__": __name__})


class _LoopFields(_Fields):
    trajectory: Literal["circle", "star"]
    speed: Speed = "low"

    def command(self) -> Command:
        shape = RunCircle if self.trajectory == "circle" else RunStar
        return shape(self.speed, timeout_s=self.timeout_s)


class _WaypointsFields(_Fields):
    trajectory: Literal["waypoints"]
    points_m: Annotated[list[Point], Field(min_length=1, max_length=MAX_WAYPOINTS)]
    times_s: Annotated[list[Time], AfterValidator(_increasing)]

    @model_validator(mode="after")
    def _one_time_per_point(self) -> _WaypointsFields:
        if len(self.times_s) != len(self.points_m):
            _refuse(f"must be a list of {len(self.points_m)} times in s (one per point), got "
                    f"{len(self.times_s)}", ("times_s",))
        return self

    def command(self) -> Command:
        return RunWaypoints(tuple(tuple(p) for p in self.points_m), tuple(self.times_s),
                            timeout_s=self.timeout_s)


_TRAJECTORIES: dict[str, type[_Fields]] = {"circle": _LoopFields, "star": _LoopFields,
                                           "waypoints": _WaypointsFields}
TRAJECTORIES = tuple(_TRAJECTORIES)


class _SelectControllerFields(_Fields):
    makes = SelectController
    controller: Literal[CONTROLLERS]  # type: ignore[valid-type]


def _some_gain(gains: _Schema) -> _Schema:
    if not gains.model_fields_set:
        _refuse(f"at least one gain, got none (expected some of: {', '.join(GAIN_SPECS)})")
    return gains


# Every gain optional (a default is not validated, so null is refused), bounds from GAIN_SPECS.
_Gains = create_model(  # type: ignore[call-overload]
    "_Gains", __base__=_Schema, __module__=__name__,
    **{name: (_within(spec.bound, name), None) for name, spec in GAIN_SPECS.items()})


class _SetGainsFields(_Fields):
    gains: Annotated[_Gains, AfterValidator(_some_gain)]  # type: ignore[valid-type]

    def command(self) -> Command:
        named = self.gains.model_dump(exclude_unset=True)
        return SetGains(tuple(sorted(named.items())), timeout_s=self.timeout_s)


_SCHEMAS: dict[str, Any] = {
    **{c.verb: _plain(c) for c in (Arm, Disarm, Stop, EStop, Reset, ResetAdaptation, Status)},
    "run": Annotated[_LoopFields | _WaypointsFields, Field(discriminator="trajectory")],
    "select_controller": _SelectControllerFields,
    "set_gains": _SetGainsFields,
}
assert set(_SCHEMAS) == set(VERBS)  # keys.VERBS is the source of truth for verb names
_VALIDATORS = {verb: TypeAdapter(schema) for verb, schema in _SCHEMAS.items()}


# --- refusals ----------------------------------------------------------------------------

# pydantic error type -> the problem, worded as the config file's errors are (JSON's names for
# types); {value}: the value as sent, {expected}: the choices.
_MESSAGES = {
    "missing": "missing (required)", "float_type": "expected a number, got {value}",
    "finite_number": "must be a finite number, got {value}",
    "list_type": "expected an array, got {value}",
    "model_type": "expected an object of name: number, got {value}",
    "literal_error": "must be one of {expected}, got {value}",
    "too_short": "{actual_length} entries, fewer than {min_length}",
    "too_long": "at most {max_length} entries, got {actual_length}",
}


def _path(loc: Sequence[str | int]) -> str:
    """``points_m[0][2]``, ``gains.Lambda``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def _refusal(verb: str, e: ValidationError) -> Refusal:
    """The first problem of `e` as ``"verb.field: what was wrong"`` (a Refusal names one field)."""
    err = e.errors(include_url=False)[0]
    kind, loc, ctx, value = err["type"], list(err["loc"]), err.get("ctx") or {}, err["input"]
    owner = _SCHEMAS[verb]
    if kind in ("union_tag_not_found", "union_tag_invalid"):  # run's trajectory
        loc = ["trajectory"]
        choices = ", ".join(map(repr, TRAJECTORIES))
        text = (f"must be one of {choices}, got {_show(value['trajectory'])}"
                if kind == "union_tag_invalid" else f"missing (required; one of {choices})")
    else:
        if verb == "run":  # the tagged union puts the tag first; it names no field
            owner = _TRAJECTORIES[str(loc.pop(0))]
        if kind == "refused":
            loc += ctx["at"]
            text = ctx["message"]
        elif kind == "extra_forbidden":
            for part in loc[:-1]:  # down to the model that holds the unknown field
                owner = owner.model_fields[part].annotation
            text = f"unknown field (expected one of: {', '.join(owner.model_fields)})"
        elif kind == "float_type" and type(value) is int:  # beyond float range
            text = f"must be a finite number, got {_show(value)}"
        elif kind in _MESSAGES:
            expected = ctx.get("expected", "").replace(" or ", ", ")  # 'a', 'b' or 'c'
            text = _MESSAGES[kind].format(**{**ctx, "expected": expected}, value=_show(value))
        else:
            text = err["msg"][:1].lower() + err["msg"][1:]
    name = _path(loc)
    return Refusal(f"{verb}.{name}: {text}"[:MAX_REASON_CHARS], name)


def parse_fields(verb: str, obj: Any) -> Command | Refusal:
    """Validate an already-parsed JSON object (including its ``"v"``) for ``verb``."""
    validator = _VALIDATORS.get(verb) if isinstance(verb, str) else None
    if validator is None:
        return Refusal(f"unknown verb {_show(verb)}; expected one of {list(VERBS)}", "verb")
    if type(obj) is not dict:
        return Refusal(f"{verb}: payload must be a JSON object", "")
    # The version first: the fields of another version are not this schema's to judge.
    if obj.get("v") != 1 or type(obj.get("v")) is not int:
        return Refusal(f"{verb}.v: unsupported or missing wire version, got {_show(obj.get('v'))}",
                       "v")
    try:
        payload = validator.validate_python({k: x for k, x in obj.items() if k != "v"})
    except ValidationError as e:
        return _refusal(verb, e)
    return payload.command()  # type: ignore[no-any-return]


def parse_command(
    verb: str, payload: bytes | bytearray | memoryview | str | None
) -> Command | Refusal:
    """Parse a query payload for ``verb``. Never raises; returns the command or a Refusal.

    An empty or absent payload stands for ``{"v": 1}`` (a verb without fields).
    """
    try:
        if verb not in _VALIDATORS:
            return parse_fields(verb, {})
        if payload is None or len(payload) == 0:
            return parse_fields(verb, {"v": 1})
        try:
            obj = loads_object(payload, MAX_COMMAND_BYTES)
        except PayloadError as e:
            return Refusal(f"{verb}: {e}"[:MAX_REASON_CHARS], e.field)
        return parse_fields(verb, obj)
    except RecursionError:
        return Refusal(f"{verb}: payload nested too deeply", "")
    except Exception as e:  # hostile input must never raise into the server
        return Refusal(f"{verb!r}: invalid command ({type(e).__name__})", "")


def command_fields(cmd: Command) -> dict[str, Any]:
    """The JSON fields (without ``"v"``) that :func:`parse_command` turns back into ``cmd``."""
    out = {f.name: getattr(cmd, f.name) for f in fields(cmd) if f.compare}  # its own fields
    if isinstance(cmd, SetGains):
        out["gains"] = cmd.as_dict()
    if type(cmd) in _TRAJECTORY_OF:
        out["trajectory"] = _TRAJECTORY_OF[type(cmd)]
    if cmd.timeout_s is not None:
        out["timeout_s"] = cmd.timeout_s
    return out
