"""Daemon configuration: one TOML file, validated at start-up into frozen pydantic dataclasses.

Each field is declared once, with its default and bounds (docs/config.md describes them); every
problem of a file is reported in one `ConfigError` by its TOML path (``loop.rate_hz: must be > 0,
got -3``), unknown keys with a did-you-mean. The controller's and estimator's defaults are read
from their code. ``python -m softarmd.daemon.config [PATH]`` checks a file and prints the
effective config, ``--defaults`` the built-in defaults.
"""

import argparse
import dataclasses
import difflib
import inspect
import math
import re
import reprlib
import sys
import tomllib
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import field, fields, replace
from pathlib import Path
from typing import Annotated, Any, NoReturn, Self

import tomli_w
from pydantic import AfterValidator, BeforeValidator, Field, PlainValidator, Strict, model_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass
from pydantic.functional_serializers import PlainSerializer, WrapSerializer
from pydantic_core import PydanticCustomError, ValidationError

from drivers.protocol import MAX_CHAMBERS, MAX_NODE_ID, PRESSURE_LIMIT_BAR
from softarmd.control import AdaptiveGains, InverseDynamicsGains, StaticPidGains
from softarmd.control.gain_bounds import AC_BOUNDS, GAMMA_SCALE_BOUND, ID_BOUNDS, PID_BOUNDS
from softarmd.control.gain_bounds import AC_NAMES as AC_GAIN_FIELDS
from softarmd.estimate import ConfigurationEstimator
from softarmd.model.params import BASE_POSITION_M, BASE_QUATERNION_WXYZ, ArmParams, SegmentParams
from softarmd.wire.commands import CONTROLLERS, MAX_TRAJECTORY_DURATION_S, MAX_WAYPOINTS
from softarmd.wire.keys import check_prefix

DEFAULT_CONFIG_PATH = Path("/etc/softarm/softarm.toml")
# The commented example installed with the package; it parses to `DaemonConfig.default()`.
SHIPPED_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "softarm.toml"
ARM_PRESETS = {"paper": ArmParams.paper}
CUSTOM_MODEL = "custom"  # the explicit [[arm.segments]] tables
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
ZENOH_PROTOCOLS = (*_IP_PROTOCOLS, "unixsock-stream", "unixpipe", "serial", "vsock")
# Multicast CAN floods every host on the segment; refused by name, so a future one is too.
_MULTICAST_REFUSAL = ("multicast CAN-over-UDP is not supported; use 'socketcan' (vcan0 for a "
                      "virtual bus across processes) or 'virtual' (in-process)")
_QUAT_NORM_TOLERANCE = 1e-3  # nearer unit norm is rounding (renormalized), further off a typo
GAMMA_LIST_REFUSAL = ("per-coefficient lists are not applied by the controller; give a scale "
                      "(a number)")
# The relative adaptation rates a scalar Gamma multiplies: every gamma_* of AdaptiveGains.
GAMMA_RATE_FIELDS = tuple(f.name for f in fields(AdaptiveGains) if f.name.startswith("gamma_"))


class ConfigError(ValueError):
    """Invalid configuration. `errors` holds every problem as ``"field.path: what was wrong"``."""

    def __init__(self, errors: str | Sequence[str], source: str | None = None) -> None:
        self.errors: tuple[str, ...] = (errors,) if isinstance(errors, str) else tuple(errors)
        self.source = source  # file the errors refer to, when there is one
        super().__init__("\n".join(self.errors))


# --- Messages: pydantic's errors in the file's words, each prefixed with its TOML path. -------

_repr = reprlib.Repr()
vars(_repr).update(maxstring=60, maxother=60, maxlist=6, maxdict=6, maxtuple=6, maxlevel=3)
_TYPE_NAMES = {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
               tuple: "array", dict: "table"}


def show(value: Any) -> str:
    """A value as the user wrote it, short, TOML-flavoured."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        # str() of a huge int raises (Python's digit limit); say how big it is instead.
        return str(value) if abs(value) < 10**30 else f"<{value.bit_length()}-bit integer>"
    return repr(value) if isinstance(value, float) else _repr.repr(value)


def _describe(value: Any) -> str:
    return f"{_TYPE_NAMES.get(type(value), type(value).__name__)} {show(value)}"


def _fmt(x: Any) -> str:
    """A bound or derived number, without a spurious '.0'."""
    return str(int(x)) if isinstance(x, float) and x.is_integer() and abs(x) < 1e15 else show(x)


def _did_you_mean(word: str, options: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the option closest to `word` (ignoring case), or ""."""
    lowered = {o.lower(): o for o in options}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return f"; did you mean {lowered[hit[0]]!r}?" if hit else ""


def invalid(message: str) -> NoReturn:
    """Refuse a value with `message` (a validator's way to report in the file's words)."""
    raise ValueError(message)


_MESSAGES = {  # pydantic error type -> message; {got}: type and value, {value}: value alone
    "float_type": "expected a number, got {got}", "int_type": "expected an integer, got {got}",
    "bool_type": "expected true or false, got {got}", "string_type": "expected a string, got {got}",
    "tuple_type": "expected an array, got {got}", "dataclass_type": "expected a table, got {got}",
    "finite_number": "must be a finite number, got {value}",
    "greater_than": "must be > {gt}{why}, got {value}",
    "greater_than_equal": "must be >= {ge}{why}, got {value}",
    "less_than": "must be < {lt}{why}, got {value}",
    "less_than_equal": "must be <= {le}{why}, got {value}",
    "too_long": "at most {max_length} entries{why}, got {actual_length}",
    "too_short": "expected an array of {min_length} numbers{why}, got {actual_length} entries",
    "missing": "missing (required)", "invalid_key": "keys must be strings, got {got}",
}


def _lookup(root: type, loc: Sequence[str | int]) -> tuple[Any, Any]:
    """The table class that holds the last key of `loc`, and that key's FieldInfo (or None);
    a table's annotation is T or tuple[T, ...]."""
    owner, info, cls = root, None, root
    for part in (p for p in loc if isinstance(p, str)):
        owner, info = cls, cls.__pydantic_fields__.get(part)  # type: ignore[attr-defined]
        if info is None:
            break
        ann = info.annotation
        cls = next((t for t in (ann, *typing.get_args(ann)) if dataclasses.is_dataclass(t)), cls)
    return owner, info


def _path(prefix: str, loc: Sequence[str | int]) -> str:
    for part in loc:
        prefix += f"[{part}]" if isinstance(part, int) else (f".{part}" if prefix else part)
    return prefix


def report(e: ValidationError, root: type, prefix: str = "", what: str = "configuration"
           ) -> list[str]:
    """Every error of `e` (validating `root`) as ``"toml.path: what was wrong"``."""
    out = []
    for err in e.errors(include_url=False):
        loc, ctx, kind, raw = err["loc"], err.get("ctx") or {}, err["type"], err["input"]
        if kind == "rules":  # a table's cross-field rules, each naming the field it blames
            out += [f"{_path(prefix, (*loc, *rel.split('.')) if rel else loc)}: {m}"
                    for rel, m in ctx["problems"]]
            continue
        owner, info = _lookup(root, loc)
        if kind == "float_type" and type(raw) is int:  # an integer beyond float range
            kind = "finite_number"
        if kind == "unexpected_keyword_argument":
            known = list(owner.__pydantic_fields__)
            noun = "section" if len(loc) == 1 and root is DaemonConfig else "key"
            text = f"unknown {noun}" + (_did_you_mean(str(loc[-1]), known)
                                        or f" (expected one of: {', '.join(known)})")
        elif kind in _MESSAGES:
            why = f" ({info.description})" if info is not None and info.description else ""
            text = _MESSAGES[kind].format(got=_describe(raw), value=show(raw), why=why,
                                          **{k: _fmt(v) for k, v in ctx.items()})
        else:  # a validator's ValueError says what was wrong (pydantic's own, lowercased)
            msg = err["msg"]
            text = str(ctx["error"]) if kind == "value_error" else msg[:1].lower() + msg[1:]
        loc = (*loc[:-1], show(loc[-1])) if kind == "invalid_key" else loc
        out.append(f"{_path(prefix, loc) or what}: {text}")
    return out


# --- Tables and value types. -----------------------------------------------------------------

def table(path: str = "") -> Callable[[type], Any]:
    """A frozen pydantic dataclass whose constructor (and so `dataclasses.replace`) raises
    ConfigError naming its fields from `path`, the table's TOML path."""

    def make(cls: type) -> Any:
        cls = pydantic_dataclass(cls, frozen=True, config=dict(extra="forbid", allow_inf_nan=False))
        init, names = cls.__init__, [f.name for f in fields(cls)]

        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            try:  # positional arguments by name, so that errors name the field
                init(self, **dict(zip(names, args, strict=False)), **kwargs)
            except ValidationError as e:
                raise ConfigError(report(e, cls, path)) from None

        cls.__init__ = __init__  # type: ignore[method-assign]
        return cls

    return make


def validate(cls: type, data: Any, source: str | None = None, what: str = "configuration",
             prefix: str = "") -> Any:
    """`cls` from TOML-shaped data; raise ConfigError listing every problem."""
    try:
        return cls.__pydantic_validator__.validate_python(data)  # type: ignore[attr-defined]
    except ValidationError as e:
        raise ConfigError(report(e, cls, prefix, what), source) from None


class Table:
    """Base of the config tables: `_rules` yields (field, message) for each broken rule between
    fields, checked once every field is valid."""

    def _rules(self) -> Iterable[tuple[str, str]]:
        return ()

    @model_validator(mode="after")
    def _check_rules(self) -> Self:
        if problems := list(self._rules()):
            raise PydanticCustomError("rules", "broken rules", {"problems": problems})
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain TOML-shaped data (TOML has no null: None leaves the key out)."""
        def strip(d: dict[str, Any]) -> dict[str, Any]:
            return {k: strip(v) if isinstance(v, dict) else v for k, v in d.items()
                    if v is not None}

        return strip(self.__pydantic_serializer__.to_python(self, mode="json"))  # type: ignore


# Strict scalars: true is not 1, 1.5 not an integer; an integer is a fine float.
Number = Annotated[float, Strict()]
Integer = Annotated[int, Strict()]
Flag = Annotated[bool, Strict()]


def number(**limits: Any) -> Any:
    """A finite float within `limits` (gt, ge, lt, le; a description says why, in messages)."""
    return Annotated[Number, Field(**limits)]


def _count(lo: int, hi: int | None = None, why: str | None = None) -> Any:
    return Annotated[Integer, Field(ge=lo, le=hi, description=why)]


def checked(check: Callable[[str], str], what: str = "a string") -> Any:
    """A string as `check` returns it; it refuses one with a ValueError (`invalid`)."""
    return Annotated[str, PlainValidator(lambda raw: check(raw) if isinstance(raw, str) else
                                         invalid(f"expected {what}, got {_describe(raw)}"))]


def one_of(options: Sequence[str]) -> Any:
    return checked(lambda s: s if s in options else invalid(
        f"must be one of {', '.join(map(repr, options))}, got {show(s)}"
        + _did_you_mean(s, options)))


def _can_interface(s: str) -> str:
    from can.interfaces import VALID_INTERFACES  # with the ones plugins add (entry points)
    if s == "udp_multicast":  # a test rig's bus on hosts without vcan0 (docs/integration.md)
        from drivers.netns import confinement_problem
        if problem := confinement_problem():
            invalid(f"{_MULTICAST_REFUSAL} (udp_multicast is accepted only inside a private "
                    f"network namespace with lo alone: {problem})")
    elif "multicast" in s:
        invalid(_MULTICAST_REFUSAL)
    elif s not in (known := sorted(i for i in VALID_INTERFACES if "multicast" not in i)):
        invalid(f"unknown python-can interface {show(s)}"
                + (_did_you_mean(s, known) or f"; known: {', '.join(known)}"))
    return s


def _file_path(optional: bool) -> Any:
    def parse(raw: Any) -> Path | None:
        s = str(raw) if isinstance(raw, Path) else raw
        if optional and s in (None, ""):  # TOML "" means none
            return None
        if not isinstance(s, str):
            invalid(f"expected a string, got {_describe(raw)}")
        if not s or "\x00" in s:
            invalid(f"must be a non-empty path without NUL characters, got {show(s)}")
        return Path(s)

    return Annotated[Path | None if optional else Path, PlainValidator(parse),
                     PlainSerializer(lambda p: "" if p is None else str(p))]


def _vector(n: int, what: str) -> Any:
    return Annotated[tuple[Number, ...], Field(min_length=n, max_length=n, description=what)]


def _unit_quaternion(q: tuple[float, ...]) -> tuple[float, ...]:
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > _QUAT_NORM_TOLERANCE:
        invalid(f"must be a unit quaternion [w, x, y, z], got {show(list(q))} with norm {norm:.6g}")
    return q if abs(norm - 1.0) < 1e-12 else tuple(c / norm for c in q)  # unit stays bit-identical


def _endpoints(listen: bool) -> Any:
    def check(endpoint: str) -> str:
        proto, sep, address = endpoint.partition("/")
        if not sep or not address or any(c.isspace() for c in endpoint):
            invalid(f"must look like 'tcp/127.0.0.1:7447', got {show(endpoint)}")
        if proto not in ZENOH_PROTOCOLS:
            invalid(f"unknown Zenoh protocol {show(proto)} in {show(endpoint)}"
                    + _did_you_mean(proto, ZENOH_PROTOCOLS))
        if proto not in _IP_PROTOCOLS:
            return endpoint
        hostport = re.split(r"[?#]", address, maxsplit=1)[0]
        if not hostport.isascii():  # '7447²' passes str.isdigit() but names no socket address
            invalid(f"{proto}/HOST:PORT must be ASCII (port digits 0-9), got {show(endpoint)}")
        if not (m := re.fullmatch(r"(.+):([0-9]{1,5})", hostport)) or int(m[2]) > 65535:
            invalid(f"must be {proto}/HOST:PORT with PORT in 0..65535, got {show(endpoint)}")
        if int(m[2]) == 0 and not listen:
            invalid(f"port 0 only makes sense for listening, got {show(endpoint)}")
        return endpoint

    return Annotated[tuple[checked(check, "a string endpoint"), ...], Field(max_length=64)]


# Read once, at import: the config's defaults are whatever the code's defaults are.
_AC, _ID, _PID = AdaptiveGains(), InverseDynamicsGains(), StaticPidGains()
_ESTIMATOR = inspect.signature(ConfigurationEstimator).parameters


# --- The schema. TOML keys are the field names; bounds are safety and sanity limits. ---------

@table("arm.segments[]")
class SegmentConfig(Table):
    """One PCC segment of a custom arm ([[arm.segments]]). Only `chambers` has a default: a
    forgotten physical parameter must be an error, not some other arm's value."""
    mass_kg: number(gt=0, le=100)
    length_m: number(gt=0, le=10)
    stiffness_Nm: number(gt=0)  # per rad of bending
    damping_Nms: number(gt=0)  # per rad/s
    actuator_gain_Nm_per_bar: number(gt=0)
    chambers: _count(3, MAX_CHAMBERS) = 3

    def params(self) -> SegmentParams:
        return SegmentParams(*dataclasses.astuple(self))


@table("arm.base_to_world")
class BaseToWorldConfig(Table):
    """Pose of the arm's base frame in the world (mocap) frame. The base frame's z axis points
    DOWN along the hanging arm, world z up: a level base is [w, x, y, z] = [0, 1, 0, 0]."""
    position: _vector(3, "[x, y, z]") = BASE_POSITION_M  # m, in world
    quaternion_wxyz: Annotated[_vector(4, "[w, x, y, z]"), AfterValidator(_unit_quaternion)] = (
        BASE_QUATERNION_WXYZ)


@table("arm")
class ArmConfig(Table):
    name: checked(lambda s: s if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", s) else invalid(
        f"must be 1-64 of [A-Za-z0-9_-], got {show(s)}")) = "arm0"
    model: one_of((*ARM_PRESETS, CUSTOM_MODEL)) = "paper"
    segments: Annotated[tuple[SegmentConfig, ...], Field(max_length=16),
                        WrapSerializer(lambda v, dump: dump(v) or None)] = ()
    payload_kg: number(ge=0, le=100) = 0.0
    base_to_world: BaseToWorldConfig = field(default_factory=BaseToWorldConfig)

    @model_validator(mode="before")
    @classmethod
    def _segments_imply_custom(cls, raw: Any) -> Any:
        if isinstance(raw, Mapping) and "segments" in raw and "model" not in raw:
            return {**raw, "model": CUSTOM_MODEL}
        return raw

    def _rules(self) -> Iterable[tuple[str, str]]:
        if self.model == CUSTOM_MODEL and not self.segments:
            yield "segments", "arm.model = 'custom' needs at least one [[arm.segments]] table"
        if self.model != CUSTOM_MODEL and self.segments:
            yield "segments", (f"not used by the preset arm.model = {self.model!r}; set "
                               "arm.model = 'custom' to use explicit segments")
        if (n := sum(seg.chambers for seg in self.segments)) > MAX_CHAMBERS:
            yield "segments", (f"{n} chambers in total, more than the {MAX_CHAMBERS} "
                               "one valve node drives")

    def params(self) -> ArmParams:
        if self.model == CUSTOM_MODEL:
            return ArmParams([s.params() for s in self.segments], payload_mass=self.payload_kg)
        return ARM_PRESETS[self.model](payload_mass=self.payload_kg)


@table("loop")
class LoopConfig(Table):
    rate_hz: number(gt=0, le=10_000) = 500.0
    sched_fifo: Flag = False
    priority: _count(1, 99, "SCHED_FIFO priorities are 1..99") = 80
    cpu: _count(-1, 4095, "-1 means no pinning") = -1
    idle: one_of(("sleep", "poll")) = "sleep"
    mlockall: Flag = False
    freeze_gc: Flag = True
    compiled_cycle: Flag = True
    max_consecutive_overruns: _count(1, 1_000_000) = 10

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@table("limits")
class LimitsConfig(Table):
    pressure_max_bar: number(gt=0, le=PRESSURE_LIMIT_BAR, description=(
        f"{_fmt(PRESSURE_LIMIT_BAR)} bar gauge is the hard ceiling of the chambers")) = (
        PRESSURE_LIMIT_BAR)
    mocap_stale_s: number(gt=0, le=1.0) = 0.05
    mocap_speed_max_m_s: number(gt=0, le=100.0) = 3.0
    valve_heartbeat_timeout_s: number(gt=0, le=1.0) = 0.2
    pressure_tracking_tolerance_bar: number(gt=0, le=PRESSURE_LIMIT_BAR) = 0.3
    pressure_tracking_time_s: number(gt=0, le=10.0) = 0.5
    reference_speed_max_m_s: number(gt=0, le=2.0) = 0.2
    reference_accel_max_m_s2: number(gt=0, le=20.0) = 0.5
    trajectory_duration_max_s: number(gt=0, le=MAX_TRAJECTORY_DURATION_S) = 120.0
    waypoints_max: _count(1, MAX_WAYPOINTS, f"a run command carries at most {MAX_WAYPOINTS} "
                          "waypoints") = MAX_WAYPOINTS

    def _rules(self) -> Iterable[tuple[str, str]]:
        if self.pressure_tracking_tolerance_bar >= self.pressure_max_bar:
            yield "pressure_tracking_tolerance_bar", (
                f"must be < limits.pressure_max_bar ({_fmt(self.pressure_max_bar)}), got "
                f"{_fmt(self.pressure_tracking_tolerance_bar)}")


@table("can")
class CanConfig(Table):
    interface: checked(_can_interface) = "virtual"
    # Some interfaces number their channels (kvaser: 0); keep one type, str.
    channel: Annotated[checked(lambda s: s if 0 < len(s) <= 64 and s == s.strip() else invalid(
        f"must be 1-64 characters without surrounding spaces, got {show(s)}")), BeforeValidator(
            lambda raw: str(raw) if type(raw) is int and 0 <= raw < 2**16 else raw)] = "softarm0"
    node_id: _count(0, MAX_NODE_ID, "node n uses CAN IDs 0x200 + 0x20 n .. +0x1F") = 1
    bitrate: _count(10_000, 1_000_000) | None = None


@table("zenoh")
class ZenohConfig(Table):
    config: _file_path(optional=True) = None  # a Zenoh json5 file to start from
    connect: _endpoints(listen=False) = ()
    listen: _endpoints(listen=True) = ("tcp/127.0.0.1:7447",)
    prefix: checked(check_prefix) = "softarm/arm0"
    mode: one_of(("peer", "client", "router")) = "peer"

    def endpoint_problems(self) -> Iterable[tuple[str, str]]:
        """Rules the config holding this table checks (the daemon's, the plant's): a table
        alone may be a step in building one."""
        if self.mode == "client" and not self.connect:
            yield "zenoh.connect", "mode 'client' needs at least one endpoint to connect to"
        if not (self.connect or self.listen):
            yield "zenoh.listen", ("zenoh.connect is empty too: with multicast scouting off no "
                                   "node could ever reach this one")


class _Gains(Table):
    """A [controller.*] table: the fields of a gain dataclass (`gains()`), with its defaults."""

    def _rules(self) -> Iterable[tuple[str, str]]:
        # The controller's own checks are the last word: a config that passes must build gains
        # it accepts (the fields' bounds are validate()'s table; this catches any rule beyond).
        try:
            self.gains().validate()  # type: ignore[attr-defined]
        except ValueError as e:
            yield "", f"refused by the controller: {e}"


@table("controller.ac")
class AdaptiveControllerConfig(_Gains):
    """AdaptiveGains under the paper's names (AC_GAIN_FIELDS maps them to its fields)."""
    Lambda: number(**AC_BOUNDS["Lambda"].limits()) = float(_AC.Lambda)
    alpha: number(**AC_BOUNDS["alpha"].limits()) = float(_AC.alpha)  # sig^alpha exponent
    K_D: number(**AC_BOUNDS["K_D"].limits()) = float(_AC.K_D)
    # One scale on every gamma_*: a per-coefficient list would be validated and ignored.
    Gamma: Annotated[number(**GAMMA_SCALE_BOUND.limits()), BeforeValidator(
        lambda raw: invalid(GAMMA_LIST_REFUSAL) if isinstance(raw, list | tuple) else raw)] = 1.0
    Psi: number(**AC_BOUNDS["Psi"].limits()) = float(_AC.Psi)  # adaptation gain of b_hat
    boundary_layer: number(**AC_BOUNDS["boundary"].limits()) = float(_AC.boundary)  # Phi [rad/s]
    b_hat_max: number(**AC_BOUNDS["b_max"].limits()) = float(_AC.b_max)  # ceiling of b_hat [N m]
    sig_eps: number(**AC_BOUNDS["sig_eps"].limits()) = float(_AC.sig_eps)  # smoothing of sig^alpha
    payload_columns: Flag = False  # extra regressor columns for an unknown tip payload

    def gains(self) -> AdaptiveGains:
        """These values on AdaptiveGains' defaults (fields not in the file keep theirs)."""
        base = AdaptiveGains()
        return replace(base, **{g: getattr(self, k) for k, g in AC_GAIN_FIELDS.items()},
                       **{f: getattr(base, f) * self.Gamma for f in GAMMA_RATE_FIELDS})


@table("controller.id")
class InverseDynamicsConfig(_Gains):
    Kp: number(**ID_BOUNDS["Kp"].limits()) = float(_ID.Kp)  # [1/s^2]
    Kd: number(**ID_BOUNDS["Kd"].limits()) = float(_ID.Kd)  # [1/s]

    def gains(self) -> InverseDynamicsGains:
        return InverseDynamicsGains(**dataclasses.asdict(self))


@table("controller.pid")
class StaticPidConfig(_Gains):
    """StaticPidGains (statics feedforward + task-space PID); ik_null keeps its default."""
    Kp: number(**PID_BOUNDS["Kp"].limits()) = float(_PID.Kp)  # [N/m]
    Ki: number(**PID_BOUNDS["Ki"].limits()) = float(_PID.Ki)  # [N/(m s)]
    Kd: number(**PID_BOUNDS["Kd"].limits()) = float(_PID.Kd)  # [N s/m]
    i_max: number(**PID_BOUNDS["i_max"].limits()) = float(_PID.i_max)  # [m s]

    def gains(self) -> StaticPidGains:
        return StaticPidGains(**dataclasses.asdict(self))


@table("controller")
class ControllerConfig(Table):
    default: one_of(CONTROLLERS) = "AC"
    ac: AdaptiveControllerConfig = field(default_factory=AdaptiveControllerConfig)
    id: InverseDynamicsConfig = field(default_factory=InverseDynamicsConfig)
    pid: StaticPidConfig = field(default_factory=StaticPidConfig)


@table("estimator")
class EstimatorConfig(Table):
    """The constant-velocity Kalman filter of softarmd.estimate; the defaults are its own."""
    meas_std_rad: number(gt=0) = float(_ESTIMATOR["meas_std"].default)  # of one mocap sample
    accel_std_rad_s2: number(gt=0) = float(_ESTIMATOR["accel_std"].default)


@table("recording")
class RecordingConfig(Table):
    enabled: Flag = True
    directory: _file_path(optional=False) = Path("/var/lib/softarm/runs")
    rotate_mb: _count(1, 1_048_576) = 256  # MiB
    rotate_s: number(gt=0, le=7 * 86_400) = 3600.0
    queue_len: _count(16, 1_048_576) = 4096

    @property
    def rotate_bytes(self) -> int:
        return self.rotate_mb * 1024 * 1024


@table("telemetry")
class TelemetryConfig(Table):
    rate_hz: number(gt=0, le=1000) = 50.0


@table()
class DaemonConfig(Table):
    arm: ArmConfig = field(default_factory=ArmConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    can: CanConfig = field(default_factory=CanConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)

    def _rules(self) -> Iterable[tuple[str, str]]:
        loop, limits = self.loop, self.limits
        at_rate = f"one loop period, {_fmt(loop.period_s)} s at loop.rate_hz = {_fmt(loop.rate_hz)}"
        for name in ("mocap_stale_s", "valve_heartbeat_timeout_s", "pressure_tracking_time_s"):
            if (value := getattr(limits, name)) <= loop.period_s:
                yield f"limits.{name}", f"must be longer than {at_rate}, got {_fmt(value)}"
        if self.telemetry.rate_hz > loop.rate_hz:
            yield "telemetry.rate_hz", (f"must be <= loop.rate_hz ({_fmt(loop.rate_hz)}), got "
                                        f"{_fmt(self.telemetry.rate_hz)}")
        if loop.idle == "poll":
            if loop.cpu < 0:
                yield "loop.idle", ("'poll' needs loop.cpu: the core polls up to 3/4 of its CPU, "
                                    "which must be one of its own")
            if self.can.interface == "virtual":
                yield "loop.idle", ("'poll' needs the core in a process of its own; with "
                                    "can.interface 'virtual' it is a thread of the daemon and "
                                    "would hold the daemon's interpreter")
        yield from self.zenoh.endpoint_problems()

    @classmethod
    def default(cls) -> "DaemonConfig":
        return cls()

    def controller_gains(self) -> tuple[AdaptiveGains, InverseDynamicsGains]:
        """The controller's gain dataclasses; Gamma is folded into the gamma_* rates."""
        return self.controller.ac.gains(), self.controller.id.gains()

    def with_overrides(self, overrides: Mapping[str, Any]) -> "DaemonConfig":
        """Copy with a (partial, TOML-shaped) table merged in, validated like a file."""
        def merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
            return {**base, **{k: merge(base[k], v) if isinstance(v, Mapping) and isinstance(
                base.get(k), dict) else v for k, v in over.items()}}

        return parse_config(merge(self.to_dict(), overrides))

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())


# --- Entry points. ---------------------------------------------------------------------------

def parse_config(data: Mapping[str, Any], source: str | None = None) -> DaemonConfig:
    """Validate TOML-shaped data (as from `tomllib`); raise ConfigError listing every problem."""
    return validate(DaemonConfig, data, source)  # type: ignore[no-any-return]


def parse_toml(text: str, source: str = "<string>") -> DaemonConfig:
    """Parse and validate TOML text; `source` names it in syntax errors."""
    return parse_config(_toml(text, source), source)


def _toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except ValueError as e:  # TOMLDecodeError, or an integer beyond Python's digit limit
        raise ConfigError(f"{source}: TOML syntax error: {e}", source) from None
    except RecursionError:
        raise ConfigError(f"{source}: TOML nested too deeply", source) from None


def read_toml(path: Path) -> dict[str, Any]:
    """A TOML file's table; ConfigError (naming the file) if it cannot be read or parsed."""
    try:
        return _toml(path.read_bytes().decode("utf-8"), str(path))
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}", str(path)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start})", str(path)) from None


def load_config(path: Path | None = None) -> DaemonConfig:
    """The file at `path` (None: DEFAULT_CONFIG_PATH if it exists, else the defaults); paths in
    it (zenoh.config, recording.directory) are relative to its directory, not the process's."""
    if path is None and not DEFAULT_CONFIG_PATH.exists():
        return DaemonConfig.default()
    path = Path(DEFAULT_CONFIG_PATH if path is None else path)
    cfg = parse_config(read_toml(path), str(path))
    zc, rec = cfg.zenoh.config, cfg.recording  # `/` leaves an absolute path as it is
    return replace(cfg, zenoh=replace(cfg.zenoh, config=zc and path.parent / zc),
                   recording=replace(rec, directory=path.parent / rec.directory))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m softarmd.daemon.config", description=(
        "Check a softarm daemon configuration and print the effective values."))
    parser.add_argument("path", nargs="?", type=Path,
                        help=f"TOML file (default: {DEFAULT_CONFIG_PATH}, or built-in defaults "
                             "if it does not exist)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only report errors")
    parser.add_argument("--defaults", action="store_true", help="print the built-in defaults")
    args = parser.parse_args(argv)
    if args.defaults and args.path is not None:
        parser.error("--defaults reads no file; give either PATH or --defaults")
    try:
        cfg = DaemonConfig.default() if args.defaults else load_config(args.path)
    except ConfigError as e:
        print(f"invalid configuration{f' {e.source}' if e.source else ''}:",
              *(f"  {line}" for line in e.errors), sep="\n", file=sys.stderr)
        return 1
    if args.defaults or not args.quiet:
        print(cfg.to_toml(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
