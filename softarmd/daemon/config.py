"""Daemon configuration: one TOML file, validated at start-up into frozen dataclasses.

Every field is declared once, in the dataclasses below, with its default and its bounds (the
`_Spec` in the field's metadata). Parsing, validation of directly built objects (`__post_init__`),
`to_dict()` and `to_toml()` all read those declarations, so they cannot drift apart.

Errors name the field by its TOML path and say what was wrong, e.g.
``loop.rate_hz: must be > 0, got -3``. Every problem in a file is collected and reported in one
`ConfigError`; unknown keys are errors (a typo must not silently fall back to a default) with a
did-you-mean suggestion.

The controller's and the estimator's parameters take their defaults from the code that uses
them (`softarmd.control.AdaptiveGains`, `InverseDynamicsGains`, `ConfigurationEstimator`), read
at import time, so that retuning those defaults needs no edit here or in the shipped file.

Run ``python -m softarmd.daemon.config [PATH]`` to check a file and print the effective config,
``--defaults`` to print the built-in defaults.
"""

from __future__ import annotations

import argparse
import difflib
import inspect
import math
import re
import reprlib
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields, replace
from functools import cache
from pathlib import Path
from typing import Any, ClassVar

import tomli_w

from drivers.protocol import MAX_CHAMBERS as VALVE_NODE_CHAMBERS
from drivers.protocol import MAX_NODE_ID as CAN_NODE_ID_MAX
from softarmd.control import AdaptiveGains, InverseDynamicsGains, StaticPidGains
from softarmd.control.gain_bounds import (
    AC_BOUNDS,
    AC_NAMES,
    GAMMA_SCALE_BOUND,
    ID_BOUNDS,
    PID_BOUNDS,
    Bound,
)
from softarmd.estimate import ConfigurationEstimator
from softarmd.model.params import (
    BASE_POSITION_M,
    BASE_QUATERNION_WXYZ,
    PRESSURE_LIMIT_BAR,
    ArmParams,
    SegmentParams,
)
from softarmd.wire.commands import MAX_TRAJECTORY_DURATION_S, MAX_WAYPOINTS

DEFAULT_CONFIG_PATH = Path("/etc/softarm/softarm.toml")
# The commented example installed with the package; it parses to `DaemonConfig.default()`.
SHIPPED_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "softarm.toml"

# Named arm parameter sets; "custom" means the explicit [[arm.segments]] tables.
ARM_PRESETS = {"paper": ArmParams.paper}
CUSTOM_MODEL = "custom"
CONTROLLERS = ("AC", "ID", "PID")
ZENOH_MODES = ("peer", "client", "router")
ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial",
                   "vsock")
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
# ASCII digits only: str.isdigit() also accepts '²' and other digits int() may not parse.
_PORT_RE = re.compile(r"[0-9]{1,5}")
# python-can interfaces that send CAN over IP multicast are refused: multicast floods every host
# on the segment. The rule is by name, so a future multicast transport is refused as well.
_MULTICAST_REFUSAL = ("multicast CAN-over-UDP is not supported; use 'socketcan' (vcan0 for a "
                      "virtual bus across processes) or 'virtual' (in-process)")


def _refused_can_interface(name: str) -> bool:
    return "multicast" in name
# Quaternions within this of unit norm are renormalized; further off is a typo, not rounding.
_QUAT_NORM_TOLERANCE = 1e-3

# [controller.ac] keys -> fields of softarmd.control.AdaptiveGains (the paper's names in the
# file, the controller's in code). Gamma and payload_columns are not AdaptiveGains fields.
AC_GAIN_FIELDS = AC_NAMES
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


# ---------------------------------------------------------------------------------------------
# Field specs: parse a raw (TOML or Python) value into the stored type, or raise _Invalid.


class _Invalid(Exception):
    """Problems found in one value, as (path relative to that value, message) pairs."""

    def __init__(self, message: str = "", problems: Sequence[tuple[str, str]] = ()) -> None:
        super().__init__(message)
        self.problems = list(problems) if problems else [("", message)]


_repr = reprlib.Repr()
_repr.maxstring = 60
_repr.maxother = 60
_repr.maxlist = _repr.maxdict = _repr.maxtuple = 6
_repr.maxlevel = 3


def _type_name(value: Any) -> str:
    names = {bool: "boolean", int: "integer", float: "float", str: "string",
             list: "array", tuple: "array", dict: "table"}
    for cls, name in names.items():
        if isinstance(value, cls):
            return name
    return "table" if isinstance(value, Mapping) else type(value).__name__


def _show(value: Any) -> str:
    """A value as the user wrote it, short, TOML-flavoured."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        # str() of a huge int raises (Python's digit limit); say how big it is instead.
        return str(value) if abs(value) < 10**30 else f"<{value.bit_length()}-bit integer>"
    return _repr.repr(value)


def _describe(value: Any) -> str:
    return f"{_type_name(value)} {_show(value)}"


def _fmt(x: float) -> str:
    """A bound or derived number, without a spurious '.0'."""
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x) if isinstance(x, float) else str(x)


def _suggest(word: str, options: Sequence[str]) -> str | None:
    """Closest option to `word`, ignoring case, or None."""
    lowered = {o.lower(): o for o in options}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return lowered[hit[0]] if hit else None


class _Spec:
    def parse(self, raw: Any) -> Any:
        raise NotImplementedError

    def dump(self, value: Any) -> Any:
        """TOML-ready value; None means 'leave the key out'."""
        return value


def _number(raw: Any) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise _Invalid(f"expected a number, got {_describe(raw)}")
    try:
        x = float(raw)
    except OverflowError:
        raise _Invalid(f"must be a finite number, got {_show(raw)}") from None
    if not math.isfinite(x):
        raise _Invalid(f"must be a finite number, got {_show(raw)}")
    return x


def _check_bounds(x: float, raw: Any, gt: float | None, ge: float | None, lt: float | None,
                  le: float | None, why: str) -> None:
    note = f" ({why})" if why else ""
    for bound, ok, op in ((gt, lambda b: x > b, ">"), (ge, lambda b: x >= b, ">="),
                          (lt, lambda b: x < b, "<"), (le, lambda b: x <= b, "<=")):
        if bound is not None and not ok(bound):
            raise _Invalid(f"must be {op} {_fmt(bound)}{note}, got {_show(raw)}")


@dataclass(frozen=True)
class _Float(_Spec):
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    why: str = ""

    def parse(self, raw: Any) -> float:
        x = _number(raw)
        _check_bounds(x, raw, self.gt, self.ge, self.lt, self.le, self.why)
        return x


@dataclass(frozen=True)
class _Int(_Spec):
    ge: int | None = None
    le: int | None = None
    why: str = ""
    optional: bool = False  # None (TOML: key absent) allowed

    def parse(self, raw: Any) -> int | None:
        if raw is None and self.optional:
            return None
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise _Invalid(f"expected an integer, got {_describe(raw)}")
        _check_bounds(raw, raw, None, self.ge, None, self.le, self.why)
        return raw


class _Bool(_Spec):
    def parse(self, raw: Any) -> bool:
        if not isinstance(raw, bool):
            raise _Invalid(f"expected true or false, got {_describe(raw)}")
        return raw


def _string(raw: Any) -> str:
    if not isinstance(raw, str):
        raise _Invalid(f"expected a string, got {_describe(raw)}")
    return raw


@dataclass(frozen=True)
class _Choice(_Spec):
    choices: tuple[str, ...]

    def parse(self, raw: Any) -> str:
        s = _string(raw)
        if s not in self.choices:
            options = ", ".join(repr(c) for c in self.choices)
            hint = _suggest(s, self.choices)
            tail = f"; did you mean {hint!r}?" if hint else ""
            raise _Invalid(f"must be one of {options}, got {_show(s)}{tail}")
        return s


@dataclass(frozen=True)
class _Text(_Spec):
    pattern: str  # full match
    what: str  # what the pattern allows, for the message

    def parse(self, raw: Any) -> str:
        s = _string(raw)
        if not re.fullmatch(self.pattern, s):
            raise _Invalid(f"must be {self.what}, got {_show(s)}")
        return s


class _CanInterface(_Spec):
    def parse(self, raw: Any) -> str:
        s = _string(raw)
        if _refused_can_interface(s):
            if s != "udp_multicast":
                raise _Invalid(_MULTICAST_REFUSAL)
            # Accepted only where its multicast cannot leave this process's private network
            # namespace (a test rig's bus on hosts without vcan0; docs/integration.md).
            from drivers.netns import confinement_problem

            problem = confinement_problem()
            if problem is not None:
                raise _Invalid(f"{_MULTICAST_REFUSAL} (udp_multicast is accepted only inside a "
                               f"private network namespace with lo alone: {problem})")
            return s
        known = _can_interfaces()
        if s not in known:
            hint = _suggest(s, known)
            tail = f"did you mean {hint!r}?" if hint else f"known: {', '.join(known)}"
            raise _Invalid(f"unknown python-can interface {_show(s)}; {tail}")
        return s


@cache
def _can_interfaces() -> tuple[str, ...]:
    # python-can's registry includes interfaces added by plugins (entry points).
    from can.interfaces import VALID_INTERFACES

    return tuple(sorted(i for i in VALID_INTERFACES if not _refused_can_interface(i)))


class _CanChannel(_Spec):
    def parse(self, raw: Any) -> str:
        # Some interfaces number their channels (kvaser: 0); keep one type, str.
        if isinstance(raw, int) and not isinstance(raw, bool) and 0 <= raw < 2**16:
            return str(raw)
        s = _string(raw)
        if not 0 < len(s) <= 64 or s != s.strip():
            raise _Invalid(f"must be 1-64 characters without surrounding spaces, got {_show(s)}")
        return s


@dataclass(frozen=True)
class _Path(_Spec):
    optional: bool = False  # "" (stored as None) allowed

    def parse(self, raw: Any) -> Path | None:
        if raw is None and self.optional:
            return None
        if isinstance(raw, Path):
            raw = str(raw)
        s = _string(raw)
        if not s:
            if self.optional:
                return None
            raise _Invalid("must be a non-empty path")
        if "\x00" in s:
            raise _Invalid(f"must not contain NUL characters, got {_show(s)}")
        return Path(s)

    def dump(self, value: Path | None) -> str:
        return "" if value is None else str(value)


def _array(raw: Any, what: str) -> Sequence[Any]:
    if not isinstance(raw, list | tuple):
        raise _Invalid(f"expected {what}, got {_describe(raw)}")
    return raw


def _numbers(raw: Any, n: int | None, what: str) -> tuple[float, ...]:
    items = _array(raw, what)
    if n is not None and len(items) != n:
        raise _Invalid(f"expected {what}, got {len(items)} entries")
    out = []
    for i, item in enumerate(items):
        try:
            out.append(_number(item))
        except _Invalid as e:
            raise _Invalid(problems=[(f"[{i}]", e.problems[0][1])]) from None
    return tuple(out)


class _Vector3(_Spec):
    def parse(self, raw: Any) -> tuple[float, ...]:
        return _numbers(raw, 3, "an array of 3 numbers [x, y, z]")

    def dump(self, value: tuple[float, ...]) -> list[float]:
        return list(value)


class _Quaternion(_Spec):
    def parse(self, raw: Any) -> tuple[float, ...]:
        q = _numbers(raw, 4, "an array of 4 numbers [w, x, y, z]")
        norm = math.sqrt(sum(c * c for c in q))
        if abs(norm - 1.0) > _QUAT_NORM_TOLERANCE:
            raise _Invalid(f"must be a unit quaternion [w, x, y, z], got {_show(list(q))} "
                           f"with norm {norm:.6g}")
        # Renormalize rounding (0.7071 for sqrt(1/2)); already-unit values stay bit-identical.
        return q if abs(norm - 1.0) < 1e-12 else tuple(c / norm for c in q)

    def dump(self, value: tuple[float, ...]) -> list[float]:
        return list(value)


@dataclass(frozen=True)
class _Gains(_Spec):
    """A positive scale, or one positive entry per adaptive coefficient."""

    max_len: int = 256

    def parse(self, raw: Any) -> float | tuple[float, ...]:
        if not isinstance(raw, list | tuple):
            x = _number(raw)
            _check_bounds(x, raw, why="", **GAMMA_SCALE_BOUND.limits())
            return x
        if not 0 < len(raw) <= self.max_len:
            raise _Invalid(f"per-coefficient list needs 1-{self.max_len} entries, got {len(raw)}")
        values = _numbers(raw, None, "an array of numbers")
        for i, (x, r) in enumerate(zip(values, raw, strict=True)):
            if x <= 0:
                raise _Invalid(problems=[(f"[{i}]", f"must be > 0, got {_show(r)}")])
        return values

    def dump(self, value: float | tuple[float, ...]) -> float | list[float]:
        return list(value) if isinstance(value, tuple) else value


def _endpoint_problem(endpoint: Any, listen: bool) -> str | None:
    if not isinstance(endpoint, str):
        return f"expected a string endpoint, got {_describe(endpoint)}"
    proto, sep, address = endpoint.partition("/")
    if not sep or not address or any(c.isspace() for c in endpoint):
        return f"must look like 'tcp/127.0.0.1:7447', got {_show(endpoint)}"
    if proto not in ZENOH_PROTOCOLS:
        hint = _suggest(proto, ZENOH_PROTOCOLS)
        tail = f"; did you mean {hint!r}?" if hint else ""
        return f"unknown Zenoh protocol {_show(proto)} in {_show(endpoint)}{tail}"
    if proto in _IP_PROTOCOLS:
        hostport = re.split(r"[?#]", address, maxsplit=1)[0]
        if not hostport.isascii():
            # '7447²' or Arabic-Indic digits pass str.isdigit() (and some int()) but name no
            # socket address.
            return f"{proto}/HOST:PORT must be ASCII (port digits 0-9), got {_show(endpoint)}"
        host, colon, port = hostport.rpartition(":")
        if not colon or not host or not _PORT_RE.fullmatch(port) or not 0 <= int(port) <= 65535:
            return f"must be {proto}/HOST:PORT with PORT in 0..65535, got {_show(endpoint)}"
        if int(port) == 0 and not listen:
            return f"port 0 only makes sense for listening, got {_show(endpoint)}"
    return None


@dataclass(frozen=True)
class _Endpoints(_Spec):
    listen: bool

    def parse(self, raw: Any) -> tuple[str, ...]:
        items = _array(raw, "an array of endpoint strings")
        if len(items) > 64:
            raise _Invalid(f"at most 64 endpoints, got {len(items)}")
        problems = []
        for i, item in enumerate(items):
            problem = _endpoint_problem(item, self.listen)
            if problem:
                problems.append((f"[{i}]", problem))
        if problems:
            raise _Invalid(problems=problems)
        return tuple(items)

    def dump(self, value: tuple[str, ...]) -> list[str]:
        return list(value)


class _KeyPrefix(_Spec):
    def parse(self, raw: Any) -> str:
        from softarmd.wire.keys import check_prefix

        s = _string(raw)
        try:
            return check_prefix(s)
        except ValueError as e:
            raise _Invalid(str(e)) from None


@dataclass(frozen=True)
class _Tables(_Spec):
    """An array of tables, each parsed into `cls`."""

    cls: type
    max_len: int

    def parse(self, raw: Any) -> tuple[Any, ...]:
        items = _array(raw, "an array of tables")
        if len(items) > self.max_len:
            raise _Invalid(f"at most {self.max_len} entries, got {len(items)}")
        out, problems = [], []
        for i, item in enumerate(items):
            obj, sub = _parse_table(self.cls, item)
            out.append(obj)
            problems += [(_join(f"[{i}]", p), m) for p, m in sub]
        if problems:
            raise _Invalid(problems=problems)
        return tuple(out)

    def dump(self, value: tuple[Any, ...]) -> list[dict[str, Any]] | None:
        return [_to_dict(v) for v in value] or None


# Field metadata: {"spec": _Spec} for a value, _SECTION for a sub-table (its default_factory
# is its class).
_SECTION = {"section": True}


def _spec(default: Any, spec: _Spec) -> Any:
    return field(default=default, metadata={"spec": spec})


def _required(spec: _Spec) -> Any:
    return field(metadata={"spec": spec})


def _ac_default(key: str) -> float:
    return float(getattr(_AC_DEFAULTS, AC_GAIN_FIELDS[key]))


def _gain(default: float, bound: Bound) -> Any:
    """A gain field: the controller's default and its bound from control.gain_bounds."""
    return _spec(float(default), _Float(**bound.limits()))


def _ac_gain(key: str) -> Any:
    return _gain(_ac_default(key), AC_BOUNDS[AC_GAIN_FIELDS[key]])


def _estimator_default(name: str) -> float:
    default = inspect.signature(ConfigurationEstimator).parameters[name].default
    if not isinstance(default, int | float):  # a signature change must fail loudly, here
        raise TypeError(f"ConfigurationEstimator({name}=) has no numeric default: {default!r}")
    return float(default)


# Read once, at import: the config's defaults are whatever the code's defaults are.
_AC_DEFAULTS = AdaptiveGains()
_ID_DEFAULTS = InverseDynamicsGains()
_PID_DEFAULTS = StaticPidGains()


def _is_required(f: Any) -> bool:
    return f.default is MISSING and f.default_factory is MISSING


def _join(prefix: str, rel: str) -> str:
    if not prefix:
        return rel
    if not rel:
        return prefix
    return prefix + rel if rel.startswith("[") else f"{prefix}.{rel}"


# ---------------------------------------------------------------------------------------------
# Generic table machinery over the dataclasses.


class _Table:
    """Base of every config dataclass: validates its fields on construction."""

    _path: ClassVar[str] = ""  # TOML path, for messages about directly built objects

    @classmethod
    def _prepare(cls, raw: Mapping[str, Any]) -> Mapping[str, Any]:
        """Hook to fill keys implied by others before parsing."""
        return raw

    def __post_init__(self) -> None:
        problems = _field_problems(self)
        if problems:
            raise ConfigError([f"{_join(self._path, p)}: {m}" for p, m in problems])

    def to_dict(self) -> dict[str, Any]:
        """Plain TOML-shaped data; `parse_config` of it gives back an equal object."""
        return _to_dict(self)


def _field_problems(obj: Any) -> list[tuple[str, str]]:
    problems: list[tuple[str, str]] = []
    for f in fields(obj):
        value = getattr(obj, f.name)
        section = f.default_factory if f.metadata.get("section") else None
        if section is not None:
            if not isinstance(value, section):
                problems.append((f.name, f"expected {section.__name__}, got {_describe(value)}"))
            continue
        try:
            object.__setattr__(obj, f.name, f.metadata["spec"].parse(value))
        except _Invalid as e:
            problems += [(_join(f.name, p), m) for p, m in e.problems]
    return problems


def _unknown_key(key: Any, known: Sequence[str], kind: str) -> tuple[str, str]:
    if not isinstance(key, str):
        return _show(key), f"keys must be strings, got {_describe(key)}"
    hint = _suggest(key, known)
    if hint:
        return key, f"unknown {kind}; did you mean {hint!r}?"
    return key, f"unknown {kind} (expected one of: {', '.join(known)})"


def _parse_table(cls: type, raw: Any, kind: str = "key") -> tuple[Any, list[tuple[str, str]]]:
    """(object, problems). Bad fields keep their defaults so parsing goes on to the end; the
    object is None when a required field is bad or missing (the caller reports, not uses it)."""
    if isinstance(raw, cls):
        return raw, []
    if not isinstance(raw, Mapping):
        obj = None if any(_is_required(f) for f in fields(cls)) else cls()
        return obj, [("", f"expected a table, got {_describe(raw)}")]
    raw = cls._prepare(raw)
    kwargs: dict[str, Any] = {}
    problems: list[tuple[str, str]] = []
    known = [f.name for f in fields(cls)]
    for f in fields(cls):
        if f.name not in raw:
            if _is_required(f):
                problems.append((f.name, "missing (required)"))
            continue
        section = f.default_factory if f.metadata.get("section") else None
        if section is not None:
            obj, sub = _parse_table(section, raw[f.name])
            kwargs[f.name] = obj
            problems += [(_join(f.name, p), m) for p, m in sub]
            continue
        try:
            kwargs[f.name] = f.metadata["spec"].parse(raw[f.name])
        except _Invalid as e:
            problems += [(_join(f.name, p), m) for p, m in e.problems]
    problems += [_unknown_key(k, known, kind) for k in raw if k not in known]
    complete = all(f.name in kwargs for f in fields(cls) if _is_required(f))
    return (cls(**kwargs) if complete else None), problems


def _to_dict(obj: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        if f.metadata.get("section") is not None:
            out[f.name] = _to_dict(value)
            continue
        dumped = f.metadata["spec"].dump(value)
        if dumped is not None:
            out[f.name] = dumped
    return out


# ---------------------------------------------------------------------------------------------
# The schema. TOML keys are the field names; bounds are safety and sanity limits.


@dataclass(frozen=True)
class SegmentConfig(_Table):
    """One PCC segment of a custom arm ([[arm.segments]]). Only `chambers` has a default: a
    forgotten physical parameter must be an error, not some other arm's value."""

    _path: ClassVar[str] = "arm.segments[]"

    mass_kg: float = _required(_Float(gt=0, le=100))
    length_m: float = _required(_Float(gt=0, le=10))
    stiffness_Nm: float = _required(_Float(gt=0))  # per rad of bending
    damping_Nms: float = _required(_Float(gt=0))  # per rad/s
    actuator_gain_Nm_per_bar: float = _required(_Float(gt=0))
    chambers: int = _spec(3, _Int(ge=3, le=VALVE_NODE_CHAMBERS))

    def params(self) -> SegmentParams:
        return SegmentParams(self.mass_kg, self.length_m, self.stiffness_Nm, self.damping_Nms,
                             self.actuator_gain_Nm_per_bar, self.chambers)


@dataclass(frozen=True)
class BaseToWorldConfig(_Table):
    """Pose of the arm's base frame in the world (mocap) frame.

    The base frame's z axis points DOWN along the hanging arm while world z points up, so a
    base mounted level needs the 180-degree rotation about x, [w, x, y, z] = [0, 1, 0, 0].
    """

    _path: ClassVar[str] = "arm.base_to_world"

    position: tuple[float, ...] = _spec(BASE_POSITION_M, _Vector3())  # m, in world
    quaternion_wxyz: tuple[float, ...] = _spec(BASE_QUATERNION_WXYZ, _Quaternion())


@dataclass(frozen=True)
class ArmConfig(_Table):
    _path: ClassVar[str] = "arm"

    name: str = _spec("arm0", _Text(r"[A-Za-z0-9_-]{1,64}", "1-64 of [A-Za-z0-9_-]"))
    model: str = _spec("paper", _Choice((*ARM_PRESETS, CUSTOM_MODEL)))
    segments: tuple[SegmentConfig, ...] = _spec((), _Tables(SegmentConfig, max_len=16))
    payload_kg: float = _spec(0.0, _Float(ge=0, le=100))
    base_to_world: BaseToWorldConfig = field(default_factory=BaseToWorldConfig, metadata=_SECTION)

    @classmethod
    def _prepare(cls, raw: Mapping[str, Any]) -> Mapping[str, Any]:
        # Giving segments without naming a model means the segments are the model.
        if "segments" in raw and "model" not in raw:
            return {**raw, "model": CUSTOM_MODEL}
        return raw

    def params(self) -> ArmParams:
        """The physical parameters: the named preset, or the explicit segments."""
        if self.model == CUSTOM_MODEL:
            return ArmParams([s.params() for s in self.segments], payload_mass=self.payload_kg)
        return ARM_PRESETS[self.model](payload_mass=self.payload_kg)


@dataclass(frozen=True)
class LoopConfig(_Table):
    _path: ClassVar[str] = "loop"

    rate_hz: float = _spec(500.0, _Float(gt=0, le=10_000))
    sched_fifo: bool = _spec(False, _Bool())
    priority: int = _spec(80, _Int(ge=1, le=99, why="SCHED_FIFO priorities are 1..99"))
    cpu: int = _spec(-1, _Int(ge=-1, le=4095, why="-1 means no pinning"))
    mlockall: bool = _spec(False, _Bool())
    freeze_gc: bool = _spec(True, _Bool())
    max_consecutive_overruns: int = _spec(10, _Int(ge=1, le=1_000_000))

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class LimitsConfig(_Table):
    _path: ClassVar[str] = "limits"

    pressure_max_bar: float = _spec(PRESSURE_LIMIT_BAR, _Float(
        gt=0, le=PRESSURE_LIMIT_BAR,
        why=f"{_fmt(PRESSURE_LIMIT_BAR)} bar gauge is the hard ceiling of the chambers"))
    mocap_stale_s: float = _spec(0.05, _Float(gt=0, le=1.0))
    # Fastest a rigid body can move between two of its mocap samples; faster is rejected as a
    # jump (another source or a tracking glitch), with 1 cm of slack for noise.
    mocap_speed_max_m_s: float = _spec(3.0, _Float(gt=0, le=100.0))
    valve_heartbeat_timeout_s: float = _spec(0.2, _Float(gt=0, le=1.0))
    pressure_tracking_tolerance_bar: float = _spec(0.3, _Float(gt=0, le=PRESSURE_LIMIT_BAR))
    pressure_tracking_time_s: float = _spec(0.5, _Float(gt=0, le=10.0))
    # References the arm can follow (docs/config.md gives the paper's figures behind them).
    reference_speed_max_m_s: float = _spec(0.2, _Float(gt=0, le=2.0))
    reference_accel_max_m_s2: float = _spec(0.5, _Float(gt=0, le=20.0))
    trajectory_duration_max_s: float = _spec(120.0, _Float(gt=0, le=MAX_TRAJECTORY_DURATION_S))
    waypoints_max: int = _spec(MAX_WAYPOINTS, _Int(ge=1, le=MAX_WAYPOINTS, why=(
        f"a run command carries at most {MAX_WAYPOINTS} waypoints")))


@dataclass(frozen=True)
class CanConfig(_Table):
    _path: ClassVar[str] = "can"

    interface: str = _spec("virtual", _CanInterface())
    channel: str = _spec("softarm0", _CanChannel())
    node_id: int = _spec(1, _Int(ge=0, le=CAN_NODE_ID_MAX,
                                 why="node n uses CAN IDs 0x200 + 0x20 n .. +0x1F"))
    bitrate: int | None = _spec(None, _Int(ge=10_000, le=1_000_000, optional=True))


@dataclass(frozen=True)
class ZenohConfig(_Table):
    _path: ClassVar[str] = "zenoh"

    # A Zenoh json5 file to start from; TOML "" (stored as None) means none.
    config: Path | None = field(default=None, metadata={"spec": _Path(optional=True)})
    connect: tuple[str, ...] = _spec((), _Endpoints(listen=False))
    listen: tuple[str, ...] = _spec(("tcp/127.0.0.1:7447",), _Endpoints(listen=True))
    prefix: str = _spec("softarm/arm0", _KeyPrefix())
    mode: str = _spec("peer", _Choice(ZENOH_MODES))


@dataclass(frozen=True)
class AdaptiveControllerConfig(_Table):
    """[controller.ac]: the paper's names for the fields of softarmd.control.AdaptiveGains,
    whose defaults these are. Bounds are control.gain_bounds', as for validate() and the wire."""

    _path: ClassVar[str] = "controller.ac"

    Lambda: float = _ac_gain("Lambda")
    alpha: float = _ac_gain("alpha")  # sig^alpha exponent
    K_D: float = _ac_gain("K_D")
    # A scale on every relative rate gamma_* of AdaptiveGains. A list parses (so its entries
    # get precise messages) but is refused as a whole (GAMMA_LIST_REFUSAL).
    Gamma: float | tuple[float, ...] = _spec(1.0, _Gains())
    Psi: float = _ac_gain("Psi")  # adaptation gain of b_hat
    boundary_layer: float = _ac_gain("boundary_layer")  # Phi [rad/s]
    b_hat_max: float = _ac_gain("b_hat_max")  # ceiling of b_hat [N m]
    sig_eps: float = _ac_gain("sig_eps")  # smoothing of sig^alpha
    # Extra regressor columns that adapt to an unknown tip payload.
    payload_columns: bool = _spec(False, _Bool())

    def gains(self) -> AdaptiveGains:
        """These values on AdaptiveGains' defaults (fields not in the file keep theirs)."""
        base = AdaptiveGains()
        changes: dict[str, float] = {g: getattr(self, k) for k, g in AC_GAIN_FIELDS.items()}
        if not isinstance(self.Gamma, tuple):
            changes.update({f: getattr(base, f) * self.Gamma for f in GAMMA_RATE_FIELDS})
        return replace(base, **changes)


@dataclass(frozen=True)
class InverseDynamicsConfig(_Table):
    """[controller.id]: softarmd.control.InverseDynamicsGains, whose defaults these are."""

    _path: ClassVar[str] = "controller.id"

    Kp: float = _gain(_ID_DEFAULTS.Kp, ID_BOUNDS["Kp"])  # [1/s^2]
    Kd: float = _gain(_ID_DEFAULTS.Kd, ID_BOUNDS["Kd"])  # [1/s]

    def gains(self) -> InverseDynamicsGains:
        return replace(InverseDynamicsGains(), Kp=self.Kp, Kd=self.Kd)


@dataclass(frozen=True)
class StaticPidConfig(_Table):
    """[controller.pid]: softarmd.control.StaticPidGains (statics feedforward + task-space PID),
    whose defaults these are."""

    _path: ClassVar[str] = "controller.pid"

    Kp: float = _gain(_PID_DEFAULTS.Kp, PID_BOUNDS["Kp"])  # [N/m]
    Ki: float = _gain(_PID_DEFAULTS.Ki, PID_BOUNDS["Ki"])  # [N/(m s)]
    Kd: float = _gain(_PID_DEFAULTS.Kd, PID_BOUNDS["Kd"])  # [N s/m]
    i_max: float = _gain(_PID_DEFAULTS.i_max, PID_BOUNDS["i_max"])  # [m s]

    def gains(self) -> StaticPidGains:
        return replace(StaticPidGains(), Kp=self.Kp, Ki=self.Ki, Kd=self.Kd, i_max=self.i_max)


@dataclass(frozen=True)
class ControllerConfig(_Table):
    _path: ClassVar[str] = "controller"

    default: str = _spec("AC", _Choice(CONTROLLERS))
    ac: AdaptiveControllerConfig = field(default_factory=AdaptiveControllerConfig,
                                         metadata=_SECTION)
    id: InverseDynamicsConfig = field(default_factory=InverseDynamicsConfig, metadata=_SECTION)
    pid: StaticPidConfig = field(default_factory=StaticPidConfig, metadata=_SECTION)


@dataclass(frozen=True)
class EstimatorConfig(_Table):
    """[estimator]: the constant-velocity Kalman filter of softarmd.estimate, on the bending
    vectors (u, v) = theta (cos phi, sin phi) of each segment; defaults are its own."""

    _path: ClassVar[str] = "estimator"

    # Noise of one mocap-derived bending vector sample [rad].
    meas_std_rad: float = _spec(_estimator_default("meas_std"), _Float(gt=0))
    # White-noise acceleration of the constant-velocity model [rad/s^2]: larger follows faster
    # motion, smaller smooths the rates more.
    accel_std_rad_s2: float = _spec(_estimator_default("accel_std"), _Float(gt=0))


@dataclass(frozen=True)
class RecordingConfig(_Table):
    _path: ClassVar[str] = "recording"

    enabled: bool = _spec(True, _Bool())
    directory: Path = field(default=Path("/var/lib/softarm/runs"), metadata={"spec": _Path()})
    rotate_mb: int = _spec(256, _Int(ge=1, le=1_048_576))  # MiB
    rotate_s: float = _spec(3600.0, _Float(gt=0, le=7 * 86_400))
    queue_len: int = _spec(4096, _Int(ge=16, le=1_048_576))

    @property
    def rotate_bytes(self) -> int:
        return self.rotate_mb * 1024 * 1024


@dataclass(frozen=True)
class TelemetryConfig(_Table):
    _path: ClassVar[str] = "telemetry"

    rate_hz: float = _spec(50.0, _Float(gt=0, le=1000))


@dataclass(frozen=True)
class DaemonConfig(_Table):
    """The whole validated configuration of one daemon."""

    arm: ArmConfig = field(default_factory=ArmConfig, metadata=_SECTION)
    loop: LoopConfig = field(default_factory=LoopConfig, metadata=_SECTION)
    limits: LimitsConfig = field(default_factory=LimitsConfig, metadata=_SECTION)
    can: CanConfig = field(default_factory=CanConfig, metadata=_SECTION)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig, metadata=_SECTION)
    controller: ControllerConfig = field(default_factory=ControllerConfig, metadata=_SECTION)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig, metadata=_SECTION)
    recording: RecordingConfig = field(default_factory=RecordingConfig, metadata=_SECTION)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig, metadata=_SECTION)

    def __post_init__(self) -> None:
        problems = _field_problems(self)
        if not problems:
            problems = [(path, msg) for _, path, msg in _relations(self)]
        if problems:
            raise ConfigError([f"{p}: {m}" for p, m in problems])

    @classmethod
    def default(cls) -> DaemonConfig:
        return cls()

    def controller_gains(self) -> tuple[AdaptiveGains, InverseDynamicsGains]:
        """The controller's gain dataclasses for this configuration; Gamma is folded into the
        gamma_* rates."""
        return self.controller.ac.gains(), self.controller.id.gains()

    def with_overrides(self, overrides: Mapping[str, Any]) -> DaemonConfig:
        """Copy with a (partial, TOML-shaped) table merged in, validated like a file."""
        return parse_config(_merge(self.to_dict(), overrides))

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())


# ---------------------------------------------------------------------------------------------
# Rules that involve more than one field.


def _relations(s: Any) -> list[tuple[tuple[str, ...], str, str]]:
    """(fields involved, field blamed, message) for each broken cross-field rule.

    `s` has the section attributes of a DaemonConfig (it may be a namespace of sections).
    """
    out: list[tuple[tuple[str, ...], str, str]] = []

    def rule(ok: bool, blame: str, message: str, *also: str) -> None:
        if not ok:
            out.append(((blame, *also), blame, message))

    arm, loop, limits = s.arm, s.loop, s.limits
    custom = arm.model == CUSTOM_MODEL
    rule(not custom or bool(arm.segments), "arm.segments",
         "arm.model = 'custom' needs at least one [[arm.segments]] table", "arm.model")
    rule(custom or not arm.segments, "arm.segments",
         f"not used by the preset arm.model = {arm.model!r}; set arm.model = 'custom' "
         "to use explicit segments", "arm.model")
    n_chambers = sum(seg.chambers for seg in arm.segments)
    rule(n_chambers <= VALVE_NODE_CHAMBERS, "arm.segments",
         f"{n_chambers} chambers in total, more than the {VALVE_NODE_CHAMBERS} one valve node "
         "drives")

    period_s = loop.period_s
    at_rate = f"one loop period, {_fmt(period_s)} s at loop.rate_hz = {_fmt(loop.rate_hz)}"
    for name in ("mocap_stale_s", "valve_heartbeat_timeout_s", "pressure_tracking_time_s"):
        value = getattr(limits, name)
        rule(value > period_s, f"limits.{name}", f"must be longer than {at_rate}, got "
             f"{_fmt(value)}", "loop.rate_hz")
    rule(limits.pressure_tracking_tolerance_bar < limits.pressure_max_bar,
         "limits.pressure_tracking_tolerance_bar",
         f"must be < limits.pressure_max_bar ({_fmt(limits.pressure_max_bar)}), got "
         f"{_fmt(limits.pressure_tracking_tolerance_bar)}", "limits.pressure_max_bar")

    rule(s.telemetry.rate_hz <= loop.rate_hz, "telemetry.rate_hz",
         f"must be <= loop.rate_hz ({_fmt(loop.rate_hz)}), got {_fmt(s.telemetry.rate_hz)}",
         "loop.rate_hz")

    zenoh = s.zenoh
    rule(zenoh.mode != "client" or bool(zenoh.connect), "zenoh.connect",
         "mode 'client' needs at least one endpoint to connect to", "zenoh.mode")
    rule(bool(zenoh.connect or zenoh.listen), "zenoh.listen",
         "zenoh.connect is empty too: with multicast scouting off no node could ever reach "
         "this one", "zenoh.connect")

    ac, idc = s.controller.ac, s.controller.id
    # The controller's own checks are the last word: a config that passes must build gains it
    # accepts (the fields' bounds are validate()'s table; this catches any rule beyond it).
    for section, gains in (("controller.ac", ac.gains), ("controller.id", idc.gains)):
        try:
            gains().validate()
        except ValueError as e:
            rule(False, section, f"refused by the controller: {e}")

    # The controller adapts with one scale on its relative rates; a per-coefficient list would
    # be validated and then ignored, so it is refused here, the one place start-up checks too.
    rule(not isinstance(ac.Gamma, tuple), "controller.ac.Gamma", GAMMA_LIST_REFUSAL)
    return out


def _blocked(paths: Sequence[str], bad: set[str]) -> bool:
    """True if a rule's inputs overlap a field that already failed (its default stood in)."""
    def overlap(a: str, b: str) -> bool:
        return a == b or a.startswith((b + ".", b + "[")) or b.startswith((a + ".", a + "["))

    return any(overlap(p, b) for p in paths for b in bad)


# ---------------------------------------------------------------------------------------------
# Entry points.


def parse_config(data: Mapping[str, Any]) -> DaemonConfig:
    """Validate TOML-shaped data (as from `tomllib`); raise ConfigError listing every problem."""
    sections, problems = _parse_sections(data)
    bad = {p for p, _ in problems}
    problems += [(path, msg) for involved, path, msg in _relations(sections)
                 if not _blocked(involved, bad)]
    if problems:
        raise ConfigError([f"{p}: {m}" for p, m in problems])
    return DaemonConfig(**vars(sections))


class _Sections:
    """The parsed sections before cross-field rules have been checked."""


def _parse_sections(data: Any) -> tuple[_Sections, list[tuple[str, str]]]:
    sections = _Sections()
    problems: list[tuple[str, str]] = []
    if not isinstance(data, Mapping):
        problems.append(("configuration", f"expected a table, got {_describe(data)}"))
        data = {}
    known = [f.name for f in fields(DaemonConfig)]
    for f in fields(DaemonConfig):
        section = f.default_factory
        obj, sub = _parse_table(section, data[f.name]) if f.name in data else (section(), [])
        setattr(sections, f.name, obj)
        problems += [(_join(f.name, p), m) for p, m in sub]
    problems += [_unknown_key(k, known, "section") for k in data if k not in known]
    return sections, problems


def parse_toml(text: str, source: str = "<string>") -> DaemonConfig:
    """Parse and validate TOML text; `source` names it in syntax errors."""
    try:
        data = tomllib.loads(text)
    except ValueError as e:  # TOMLDecodeError, or an integer beyond Python's digit limit
        raise ConfigError(f"{source}: TOML syntax error: {e}", source) from None
    except RecursionError:
        raise ConfigError(f"{source}: TOML nested too deeply", source) from None
    try:
        return parse_config(data)
    except ConfigError as e:
        raise ConfigError(e.errors, source) from None


def load_config(path: Path | None = None) -> DaemonConfig:
    """Load the daemon configuration.

    `path=None` reads DEFAULT_CONFIG_PATH if it exists and otherwise returns the defaults; an
    explicit path must exist. Relative paths inside the file (zenoh.config, recording.directory)
    are taken relative to the file's directory, not to the working directory of the process.
    """
    if path is None:
        if not DEFAULT_CONFIG_PATH.exists():
            return DaemonConfig.default()
        path = DEFAULT_CONFIG_PATH
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}", str(path)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start})", str(path)) from None
    cfg = parse_toml(text, str(path))
    base = path.parent
    zenoh_cfg = cfg.zenoh.config
    if zenoh_cfg is not None and not zenoh_cfg.is_absolute():
        cfg = replace(cfg, zenoh=replace(cfg.zenoh, config=base / zenoh_cfg))
    if not cfg.recording.directory.is_absolute():
        cfg = replace(cfg, recording=replace(cfg.recording,
                                             directory=base / cfg.recording.directory))
    return cfg


def _merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m softarmd.daemon.config",
        description="Check a softarm daemon configuration and print the effective values.")
    parser.add_argument("path", nargs="?", type=Path,
                        help=f"TOML file (default: {DEFAULT_CONFIG_PATH}, or built-in defaults "
                             "if it does not exist)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only report errors")
    parser.add_argument("--defaults", action="store_true",
                        help="print the built-in defaults (no file is read)")
    args = parser.parse_args(argv)
    if args.defaults:
        if args.path is not None:
            parser.error("--defaults reads no file; give either PATH or --defaults")
        print(DaemonConfig.default().to_toml(), end="")
        return 0
    try:
        cfg = load_config(args.path)
    except ConfigError as e:
        where = f" {e.source}" if e.source else ""
        print(f"invalid configuration{where}:", file=sys.stderr)
        for line in e.errors:
            print(f"  {line}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(cfg.to_toml(), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
