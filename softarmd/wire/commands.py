"""Command schema: JSON query payloads -> frozen typed dataclasses, or a Refusal saying why.

Every command is a Zenoh query on ``{prefix}/cmd/{verb}`` whose payload is a JSON object with
``"v": 1`` plus the verb's fields (an empty payload means "no fields"). Validation is total:
wrong types, NaN/inf, values outside the documented ranges, unknown or missing fields, unknown
verbs and oversized waypoint lists are all refused, and a refused command reaches no handler,
so it changes nothing. Ranges of gains are softarmd.control.gain_bounds', the ones the config
file and the controller apply too: sanity bounds, not tuning advice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Literal

import numpy as np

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

COMMON_FIELDS = ("timeout_s",)  # admitted by every verb
Speed = Literal["low", "high"]
Controller = str  # one of CONTROLLERS (softarmd.control.names)
SPEEDS = ("low", "high")
TRAJECTORIES = ("circle", "star", "waypoints")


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
    """Fields every command may carry; not part of a command's identity (equality)."""

    # The requester's timeout [s], optional wire field "timeout_s": the daemon starts nothing
    # for a command after the requester has given up (docs/zenoh.md, "Timeouts").
    timeout_s: float | None = field(default=None, compare=False)
    # Set by the command server on receipt: CLOCK_MONOTONIC ns after which the command must
    # not start. None: no deadline.
    deadline_ns: int | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Arm(_Command):
    verb: ClassVar[str] = "arm"


@dataclass(frozen=True)
class Disarm(_Command):
    verb: ClassVar[str] = "disarm"


@dataclass(frozen=True)
class RunCircle(_Command):
    verb: ClassVar[str] = "run"
    speed: Speed = "low"


@dataclass(frozen=True)
class RunStar(_Command):
    verb: ClassVar[str] = "run"
    speed: Speed = "low"


@dataclass(frozen=True)
class RunWaypoints(_Command):
    """Tip waypoints in the world frame (m), reached at strictly increasing times (s)."""

    verb: ClassVar[str] = "run"
    points_m: tuple[tuple[float, float, float], ...]
    times_s: tuple[float, ...]

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in m and (N,) times in s, as fresh float64 arrays."""
        return np.array(self.points_m, dtype=float), np.array(self.times_s, dtype=float)


@dataclass(frozen=True)
class Stop(_Command):
    """Finish the current motion gracefully (hold position); stays armed."""

    verb: ClassVar[str] = "stop"


@dataclass(frozen=True)
class EStop(_Command):
    """Emergency stop: vent to safe pressures and latch ESTOP until ``reset``."""

    verb: ClassVar[str] = "estop"


@dataclass(frozen=True)
class Reset(_Command):
    """Leave FAULT/ESTOP (back to IDLE)."""

    verb: ClassVar[str] = "reset"


@dataclass(frozen=True)
class SelectController(_Command):
    verb: ClassVar[str] = "select_controller"
    controller: Controller


@dataclass(frozen=True)
class SetGains(_Command):
    """A non-empty set of named gains; names and ranges from :data:`GAIN_SPECS`."""

    verb: ClassVar[str] = "set_gains"
    gains: tuple[tuple[str, float], ...]  # sorted by name, so equal sets compare equal

    def as_dict(self) -> dict[str, float]:
        return dict(self.gains)

    def get(self, name: str, default: float | None = None) -> float | None:
        return self.as_dict().get(name, default)


@dataclass(frozen=True)
class ResetAdaptation(_Command):
    verb: ClassVar[str] = "reset_adaptation"


@dataclass(frozen=True)
class Status(_Command):
    verb: ClassVar[str] = "status"


Command = (
    Arm
    | Disarm
    | RunCircle
    | RunStar
    | RunWaypoints
    | Stop
    | EStop
    | Reset
    | SelectController
    | SetGains
    | ResetAdaptation
    | Status
)


# --- validation --------------------------------------------------------------------------


class _Bad(Exception):
    def __init__(self, field: str, problem: str) -> None:
        super().__init__(problem)
        self.field = field
        self.problem = problem


def _describe(x: Any) -> str:
    s = repr(x)
    return s if len(s) <= 40 else s[:37] + "..."


def _check_fields(
    obj: dict[str, Any], required: tuple[str, ...], optional: tuple[str, ...]
) -> None:
    allowed = {"v", *COMMON_FIELDS, *required, *optional}
    unknown = sorted(k for k in obj if k not in allowed)
    if unknown:
        raise _Bad(unknown[0], f"unknown field(s) {unknown}; allowed: {sorted(allowed - {'v'})}")
    for name in required:
        if name not in obj:
            raise _Bad(name, "missing required field")


def _number(x: Any, name: str) -> float:
    if type(x) not in (int, float):  # bool is an int subclass: excluded on purpose
        raise _Bad(name, f"must be a number, got {type(x).__name__} {_describe(x)}")
    try:
        f = float(x)
    except OverflowError:
        raise _Bad(name, "integer too large") from None
    if not math.isfinite(f):
        raise _Bad(name, f"must be finite, got {x!r}")
    return f


def _choice(x: Any, name: str, choices: tuple[str, ...]) -> str:
    if type(x) is not str or x not in choices:
        raise _Bad(name, f"must be one of {list(choices)}, got {_describe(x)}")
    return x


def _no_fields(cls: type) -> Any:
    def parse(obj: dict[str, Any]) -> Any:
        _check_fields(obj, (), ())
        return cls()

    return parse


def _parse_run(obj: dict[str, Any]) -> Command:
    if "trajectory" not in obj:
        raise _Bad("trajectory", f"missing required field; one of {list(TRAJECTORIES)}")
    traj = _choice(obj["trajectory"], "trajectory", TRAJECTORIES)
    if traj in ("circle", "star"):
        _check_fields(obj, ("trajectory",), ("speed",))
        speed = _choice(obj.get("speed", "low"), "speed", SPEEDS)
        return RunCircle(speed) if traj == "circle" else RunStar(speed)
    _check_fields(obj, ("trajectory", "points_m", "times_s"), ())
    points, times = obj["points_m"], obj["times_s"]
    if type(points) is not list or not points:
        raise _Bad("points_m", "must be a non-empty list of [x, y, z] points in m")
    if len(points) > MAX_WAYPOINTS:
        raise _Bad("points_m", f"has {len(points)} waypoints, limit is {MAX_WAYPOINTS}")
    if type(times) is not list or len(times) != len(points):
        n = len(times) if type(times) is list else type(times).__name__
        raise _Bad(
            "times_s", f"must be a list of {len(points)} times in s (one per point), got {n}"
        )
    pts: list[tuple[float, float, float]] = []
    for i, p in enumerate(points):
        fname = f"points_m[{i}]"
        if type(p) is not list or len(p) != 3:
            raise _Bad(fname, f"must be [x, y, z] in m, got {_describe(p)}")
        xyz = tuple(_number(c, f"{fname}[{j}]") for j, c in enumerate(p))
        if max(abs(c) for c in xyz) > MAX_ABS_WAYPOINT_M:
            raise _Bad(fname, f"coordinate beyond +-{MAX_ABS_WAYPOINT_M} m: {list(xyz)}")
        pts.append(xyz)
    ts: list[float] = []
    for i, t in enumerate(times):
        fname = f"times_s[{i}]"
        t = _number(t, fname)
        if t < 0 or t > MAX_TRAJECTORY_DURATION_S:
            raise _Bad(fname, f"must be in [0, {MAX_TRAJECTORY_DURATION_S:g}] s, got {t!r}")
        if ts and t <= ts[-1]:
            raise _Bad(fname, f"times must be strictly increasing, got {t!r} after {ts[-1]!r}")
        ts.append(t)
    return RunWaypoints(tuple(pts), tuple(ts))


def _parse_select_controller(obj: dict[str, Any]) -> Command:
    _check_fields(obj, ("controller",), ())
    return SelectController(_choice(obj["controller"], "controller", CONTROLLERS))


def _parse_set_gains(obj: dict[str, Any]) -> Command:
    _check_fields(obj, ("gains",), ())
    gains = obj["gains"]
    if type(gains) is not dict or not gains:
        raise _Bad("gains", f"must be a non-empty object of name: value, names {list(GAIN_SPECS)}")
    out: list[tuple[str, float]] = []
    for name, raw in gains.items():
        spec = GAIN_SPECS.get(name)
        if spec is None:
            raise _Bad(f"gains.{name}", f"unknown gain; known gains: {list(GAIN_SPECS)}")
        x = _number(raw, f"gains.{name}")
        if not spec.admits(x):
            raise _Bad(f"gains.{name}", f"must satisfy {spec.interval(name)}, got {x!r}")
        out.append((name, x))
    return SetGains(tuple(sorted(out)))


_PARSERS = {
    "arm": _no_fields(Arm),
    "disarm": _no_fields(Disarm),
    "run": _parse_run,
    "stop": _no_fields(Stop),
    "estop": _no_fields(EStop),
    "reset": _no_fields(Reset),
    "select_controller": _parse_select_controller,
    "set_gains": _parse_set_gains,
    "reset_adaptation": _no_fields(ResetAdaptation),
    "status": _no_fields(Status),
}
assert tuple(_PARSERS) == VERBS  # keys.VERBS is the source of truth for verb names


def parse_fields(verb: str, obj: Any) -> Command | Refusal:
    """Validate an already-parsed JSON object (including its ``"v"``) for ``verb``."""
    parser = _PARSERS.get(verb) if isinstance(verb, str) else None
    if parser is None:
        return Refusal(f"unknown verb {_describe(verb)}; expected one of {list(VERBS)}", "verb")
    if type(obj) is not dict:
        return Refusal(f"{verb}: payload must be a JSON object", "")
    if obj.get("v") != 1 or type(obj.get("v")) is not int:
        return Refusal(
            f"{verb}.v: unsupported or missing wire version, got {_describe(obj.get('v'))}", "v"
        )
    try:
        cmd = parser(obj)
        if "timeout_s" in obj:
            t = _number(obj["timeout_s"], "timeout_s")
            if not 0 < t <= MAX_COMMAND_TIMEOUT_S:
                raise _Bad("timeout_s", f"must be in (0, {MAX_COMMAND_TIMEOUT_S:g}] s, got {t!r}")
            cmd = replace(cmd, timeout_s=t)
        return cmd
    except _Bad as bad:
        return Refusal(f"{verb}.{bad.field}: {bad.problem}"[:MAX_REASON_CHARS], bad.field)
    except RecursionError:
        return Refusal(f"{verb}: payload nested too deeply", "")


def parse_command(
    verb: str, payload: bytes | bytearray | memoryview | str | None
) -> Command | Refusal:
    """Parse a query payload for ``verb``. Never raises; returns the command or a Refusal.

    An empty or absent payload stands for ``{"v": 1}`` (a verb without fields).
    """
    try:
        if verb not in _PARSERS:
            return parse_fields(verb, {})
        if payload is None or len(payload) == 0:
            return parse_fields(verb, {"v": 1})
        try:
            obj = loads_object(payload, MAX_COMMAND_BYTES)
        except PayloadError as e:
            return Refusal(f"{verb}: {e}"[:MAX_REASON_CHARS], e.field)
        return parse_fields(verb, obj)
    except Exception as e:  # hostile input must never raise into the server
        return Refusal(f"{verb!r}: invalid command ({type(e).__name__})", "")


def command_fields(cmd: Command) -> dict[str, Any]:
    """The JSON fields (without ``"v"``) that :func:`parse_command` turns back into ``cmd``."""
    fields = _own_fields(cmd)
    if cmd.timeout_s is not None:
        fields["timeout_s"] = cmd.timeout_s
    return fields


def _own_fields(cmd: Command) -> dict[str, Any]:
    if isinstance(cmd, RunCircle | RunStar):
        return {
            "trajectory": "circle" if isinstance(cmd, RunCircle) else "star",
            "speed": cmd.speed,
        }
    if isinstance(cmd, RunWaypoints):
        return {
            "trajectory": "waypoints",
            "points_m": [list(p) for p in cmd.points_m],
            "times_s": list(cmd.times_s),
        }
    if isinstance(cmd, SelectController):
        return {"controller": cmd.controller}
    if isinstance(cmd, SetGains):
        return {"gains": cmd.as_dict()}
    return {}
