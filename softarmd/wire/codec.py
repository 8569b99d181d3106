"""Wire encoding (v1): UTF-8 JSON objects with a version field, one schema per key family.

Why JSON and not a packed binary layout: commands carry variable, nested content (waypoint
lists, named gains) and are typed by hand by operators and generic Zenoh tools; telemetry is
read by dashboards and recorders in other languages. One encoding for every key keeps a single
parser, a single set of hostile-input rules, and human-readable traffic. The one hot path, a
pose sample, is ~130 bytes and decodes + validates in a few microseconds with the stdlib C
parser (see benchmarks/bench_wire.py), well inside the 2 ms cycle.

Rules shared by all payloads (docs/zenoh.md is the normative description):
  * a JSON object whose ``"v"`` field equals :data:`WIRE_VERSION`;
  * strict JSON: no NaN/Infinity tokens (decoders reject them as non-finite);
  * unknown fields are rejected in inputs the daemon acts on (pose, commands) and ignored by
    consumers of outputs (telemetry, status, events), so outputs can grow within a version.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import orjson

WIRE_VERSION = 1

# Zenoh encoding (MIME + schema) attached to every put/reply, for generic tools and recorders.
MIME = "application/json"
SCHEMA_POSE = "softarm.pose.v1"
SCHEMA_POSE_FRAME = "softarm.pose_frame.v1"  # a JSON list of pose objects, one per body
SCHEMA_COMMAND = "softarm.command.v1"
SCHEMA_REPLY = "softarm.reply.v1"
SCHEMA_TELEMETRY = "softarm.telemetry.v1"
SCHEMA_STATUS = "softarm.status.v1"
SCHEMA_EVENT = "softarm.event.v1"

POSE_FIELDS = frozenset({"v", "body", "seq", "t_ns", "p_m", "q_wxyz"})
MAX_POSE_BYTES = 512
INT63 = 2**63

# Every reason a pose sample can be rejected for; PoseDecoder.rejected has exactly these keys.
REJECT_REASONS = (
    "too_large",  # payload longer than MAX_POSE_BYTES
    "malformed",  # not UTF-8 JSON
    "version",  # "v" present but not WIRE_VERSION
    "schema",  # not an object, missing/unknown fields, wrong types or lengths
    "unknown_body",  # body name not subscribed
    "body_mismatch",  # body field differs from the key it arrived on
    "non_finite",  # NaN or +-inf in a position or quaternion component
    "out_of_range",  # |p| component > limit, seq or t_ns outside [0, 2^63)
    "quat_norm",  # quaternion norm further than the tolerance from 1
    "stale",  # source timestamp older than stale_s vs. the receive clock
    "future",  # source timestamp ahead of the receive clock by more than future_s
    "out_of_order",  # seq not greater than the last accepted seq of that body
    "jump",  # moved faster than speed_max_m_s since the body's last accepted sample
    # A frame whose bodies never all carried its t_ns (a body's sample lost, or bodies stamped
    # with different clocks); counted by MocapSubscriber, which sees every body.
    "partial_frame",
)
# Slack on the speed bound for mocap noise and rounding of the source timestamps.
JUMP_MARGIN_M = 0.01

_NUMBER_TYPES = frozenset({float, int})
_REJECTED = object()  # what PoseDecoder._parse returns for a payload it counted as rejected


class PoseSample(NamedTuple):
    """One validated pose. ``q_wxyz`` is normalised to unit length."""

    body_index: int
    seq: int
    t_ns: int
    p_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]


def _pose_object(body: str, seq: int, t_ns: int, p_m: Sequence[float],
                 q_wxyz: Sequence[float]) -> dict:
    return {
        "v": WIRE_VERSION,
        "body": body,
        "seq": int(seq),
        "t_ns": int(t_ns),
        "p_m": [float(p_m[0]), float(p_m[1]), float(p_m[2])],
        "q_wxyz": [float(q_wxyz[0]), float(q_wxyz[1]), float(q_wxyz[2]), float(q_wxyz[3])],
    }


def encode_pose(
    body: str, seq: int, t_ns: int, p_m: Sequence[float], q_wxyz: Sequence[float]
) -> bytes:
    """Encode one pose sample. Raises ValueError on non-finite values (strict JSON only)."""
    return json.dumps(_pose_object(body, seq, t_ns, p_m, q_wxyz), allow_nan=False,
                      separators=(",", ":")).encode()


def encode_pose_frame(poses: Sequence[tuple[str, int, int, Sequence[float], Sequence[float]]]
                      ) -> bytes:
    """Encode a frame: the pose samples of one capture, (body, seq, t_ns, p_m, q_wxyz) each,
    as one payload for ``{prefix}/mocap/frame``. Raises ValueError on non-finite values."""
    return json.dumps([_pose_object(*pose) for pose in poses], allow_nan=False,
                      separators=(",", ":")).encode()


class PoseDecoder:
    """Validates pose payloads; never raises; counts every rejection by reason.

    Staleness compares the sample's source timestamp (CLOCK_REALTIME ns on the mocap host)
    with the receive wall clock passed in by the caller: when mocap runs on another host the
    two clocks must be synchronised (PTP or chrony) to well below ``stale_s``.

    Not thread-safe: callers that decode from several threads serialise calls themselves.
    """

    def __init__(
        self,
        bodies: Sequence[str],
        stale_s: float = 0.05,
        *,
        future_s: float | None = None,
        max_abs_position_m: float = 10.0,
        quat_norm_tol: float = 0.01,
        speed_max_m_s: float | None = None,
    ) -> None:
        if not bodies or len(set(bodies)) != len(bodies):
            raise ValueError(f"bodies must be a non-empty list of distinct names, got {bodies!r}")
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(
                f"stale_s must be a finite positive number of seconds, got {stale_s!r}"
            )
        future_s = stale_s if future_s is None else future_s
        if not (math.isfinite(future_s) and future_s >= 0):
            raise ValueError(f"future_s must be finite and >= 0, got {future_s!r}")
        if speed_max_m_s is not None and not (math.isfinite(speed_max_m_s) and speed_max_m_s > 0):
            raise ValueError(f"speed_max_m_s must be None or > 0, got {speed_max_m_s!r}")
        # Source ns -> m: a body moving further than this per ns (plus JUMP_MARGIN_M) since its
        # last accepted sample is physically impossible: another source, or a glitch.
        self._speed_m_per_ns = None if speed_max_m_s is None else speed_max_m_s * 1e-9
        self.bodies = tuple(bodies)
        self._index = {b: i for i, b in enumerate(self.bodies)}
        self._stale_ns = int(stale_s * 1e9)
        self._future_ns = int(future_s * 1e9)
        self._max_abs_p = float(max_abs_position_m)
        # Compare squared norms: |n^2 - 1| <= ~2 tol for small tol.
        self._norm2_tol = 2.0 * quat_norm_tol + quat_norm_tol**2
        nb = len(self.bodies)
        self._last_seq = [-1] * nb
        self._last_t_ns = [0] * nb
        self._last_p: list[tuple[float, float, float] | None] = [None] * nb
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        # Publisher restarts detected (seq went back, but the sample is fresh and newer than
        # the last accepted one by more than stale_s): accepted, counted here.
        self.seq_resets = 0

    def reset(self) -> None:
        """Forget the per-body sequence history (e.g. after a planned mocap restart)."""
        nb = len(self.bodies)
        self._last_seq = [-1] * nb
        self._last_t_ns = [0] * nb
        self._last_p = [None] * nb

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def decode(
        self, payload: Any, rx_wall_ns: int, body_index: int | None = None
    ) -> PoseSample | None:
        """Return the validated sample, or None after counting the rejection reason.

        ``body_index`` is the body the payload arrived for (from its key); when given, the
        payload's ``body`` field must name the same body.
        """
        try:
            d = self._parse(payload, MAX_POSE_BYTES)
            return None if d is _REJECTED else self._check(d, rx_wall_ns, body_index)
        except Exception:  # last line of defence: hostile input must never raise
            self._reject("malformed")
            return None

    def decode_frame(self, payload: Any, rx_wall_ns: int) -> list[PoseSample]:
        """The accepted samples of a frame payload (a JSON list of up to one pose object per
        body, as `encode_pose_frame` makes). Each rejected element counts one reason, as the
        same sample on its body's key would; a payload that is no such list counts one."""
        out: list[PoseSample] = []
        try:
            items = self._parse(payload, MAX_POSE_BYTES * len(self.bodies))
            if items is _REJECTED:
                return out
            if type(items) is not list or not 0 < len(items) <= len(self.bodies):
                self._reject("schema")
                return out
            for d in items:
                try:
                    s = self._check(d, rx_wall_ns, None)
                except Exception:
                    self._reject("malformed")
                    continue
                if s is not None:
                    out.append(s)
        except Exception:
            self._reject("malformed")
        return out

    def _parse(self, payload: Any, max_bytes: int) -> Any:
        """The JSON value of a payload, or _REJECTED (its reason counted)."""
        if len(payload) > max_bytes:
            self._reject("too_large")
            return _REJECTED
        try:
            # Decode explicitly: json.loads(bytes) would also accept UTF-16/32.
            return json.loads(payload if type(payload) is str else payload.decode())
        except (ValueError, RecursionError, TypeError, AttributeError):
            self._reject("malformed")
            return _REJECTED

    def _check(self, d: Any, rx_wall_ns: int, body_index: int | None) -> PoseSample | None:
        if type(d) is not dict:
            self._reject("schema")
            return None
        v = d.get("v")
        if v != WIRE_VERSION or type(v) is not int:
            self._reject("version" if "v" in d else "schema")
            return None
        if d.keys() != POSE_FIELDS:
            self._reject("schema")
            return None
        body = d["body"]
        seq = d["seq"]
        t_ns = d["t_ns"]
        p = d["p_m"]
        q = d["q_wxyz"]
        if (
            type(body) is not str
            or type(seq) is not int
            or type(t_ns) is not int
            or type(p) is not list
            or type(q) is not list
            or len(p) != 3
            or len(q) != 4
        ):
            self._reject("schema")
            return None
        idx = self._index.get(body)
        if idx is None:
            self._reject("unknown_body")
            return None
        if body_index is not None and idx != body_index:
            self._reject("body_mismatch")
            return None
        px, py, pz = p
        qw, qx, qy, qz = q
        nt = _NUMBER_TYPES
        if not (
            type(px) in nt
            and type(py) in nt
            and type(pz) in nt
            and type(qw) in nt
            and type(qx) in nt
            and type(qy) in nt
            and type(qz) in nt
        ):
            self._reject("schema")
            return None
        try:
            px, py, pz = float(px), float(py), float(pz)
            qw, qx, qy, qz = float(qw), float(qx), float(qy), float(qz)
        except OverflowError:  # an integer literal too big for a double
            self._reject("out_of_range")
            return None
        isf = math.isfinite
        if not (isf(px) and isf(py) and isf(pz) and isf(qw) and isf(qx) and isf(qy) and isf(qz)):
            self._reject("non_finite")
            return None
        lim = self._max_abs_p
        if (
            abs(px) > lim
            or abs(py) > lim
            or abs(pz) > lim
            or not 0 <= seq < INT63
            or not 0 < t_ns < INT63
        ):
            self._reject("out_of_range")
            return None
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        if abs(n2 - 1.0) > self._norm2_tol:
            self._reject("quat_norm")
            return None
        age_ns = rx_wall_ns - t_ns
        if age_ns > self._stale_ns:
            self._reject("stale")
            return None
        if -age_ns > self._future_ns:
            self._reject("future")
            return None
        if seq <= self._last_seq[idx]:
            if t_ns > self._last_t_ns[idx] + self._stale_ns:
                self.seq_resets += 1
            else:
                self._reject("out_of_order")
                return None
        last_p = self._last_p[idx]
        if self._speed_m_per_ns is not None and last_p is not None:
            # Checked before the sample's seq is recorded: a jumped sample with a high seq
            # cannot lock the genuine source out as out_of_order.
            dx, dy, dz = px - last_p[0], py - last_p[1], pz - last_p[2]
            reach = self._speed_m_per_ns * max(0, t_ns - self._last_t_ns[idx]) + JUMP_MARGIN_M
            if dx * dx + dy * dy + dz * dz > reach * reach:
                self._reject("jump")
                return None
        self._last_seq[idx] = seq
        self._last_t_ns[idx] = t_ns
        self._last_p[idx] = (px, py, pz)
        self.accepted += 1
        inv = 1.0 / math.sqrt(n2)
        return PoseSample(idx, seq, t_ns, (px, py, pz), (qw * inv, qx * inv, qy * inv, qz * inv))


# --- generic JSON for commands, replies, telemetry, status and events -----------------------

_MAX_DEPTH = 16


def to_jsonable(value: Any, *, strict: bool = False) -> Any:
    """Convert ``value`` to plain JSON types: numpy arrays/scalars to lists/numbers, tuples to
    lists. Non-finite floats become None (strict JSON has no NaN), or, with ``strict``, raise
    ValueError naming their path. Raises TypeError naming the path of a value with no JSON form.
    """
    return _jsonable(value, "$", 0, strict)


def _finite_or_none(f: float, path: str, strict: bool) -> float | None:
    if math.isfinite(f):
        return f
    if strict:
        raise ValueError(f"{path}: non-finite value {f!r}")
    return None


def _jsonable(value: Any, path: str, depth: int, strict: bool) -> Any:
    if depth > _MAX_DEPTH:
        raise TypeError(f"{path}: nested deeper than {_MAX_DEPTH} levels")
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return _finite_or_none(float(value), path, strict)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise TypeError(f"{path}: numpy array of dtype {value.dtype} has no JSON form")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            value = value.tolist()  # the list path below nulls (or flags) each non-finite
        else:
            return value.tolist()
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"{path}: mapping key {k!r} is not a string")
            out[k] = _jsonable(v, f"{path}.{k}", depth + 1, strict)
        return out
    if isinstance(value, list | tuple):
        return [_jsonable(v, f"{path}[{i}]", depth + 1, strict) for i, v in enumerate(value)]
    raise TypeError(f"{path}: value of type {type(value).__name__} has no JSON form")


def _orjson_default(value: Any) -> Any:
    """What orjson leaves to us: arrays it cannot take whole (strided views), other mappings."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value.tolist()
    if isinstance(value, Mapping):
        return dict(value)
    raise TypeError(type(value).__name__)


def dumps(obj: Mapping[str, Any], *, strict: bool = False) -> bytes:
    """Encode a payload object (adding ``"v"``) as compact strict JSON bytes; ``strict`` as
    in :func:`to_jsonable`.

    orjson does the common case (numpy arrays and scalars in, NaN/inf out as null) in one pass,
    far faster than walking the object here (benchmarks/bench_wire.py measures both). A value
    it refuses goes through :func:`to_jsonable`, which names its path in the TypeError (or
    converts what orjson alone cannot, e.g. an int beyond 64 bits).
    """
    if not isinstance(obj, Mapping):
        raise TypeError(f"payload must be a mapping, got {type(obj).__name__}")
    # strict must flag a NaN, which orjson would quietly write as null.
    body = to_jsonable(obj, strict=True) if strict else dict(obj)
    body["v"] = WIRE_VERSION
    try:
        return orjson.dumps(body, default=_orjson_default, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:  # orjson.JSONEncodeError
        body = to_jsonable(obj, strict=strict)
        body["v"] = WIRE_VERSION
        return json.dumps(body, allow_nan=False, separators=(",", ":")).encode()


class PayloadError(ValueError):
    """A payload that is not a valid v1 JSON object; the message says what was wrong and
    ``field`` names the offending field ("" when the payload as a whole is wrong)."""

    def __init__(self, message: str, field: str = "") -> None:
        super().__init__(message)
        self.field = field


def loads_object(payload: bytes | bytearray | memoryview | str, max_bytes: int) -> dict[str, Any]:
    """Parse a v1 JSON object payload, raising PayloadError with a clear reason otherwise."""
    if len(payload) > max_bytes:
        raise PayloadError(f"payload is {len(payload)} bytes, limit is {max_bytes}")
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode()
        obj = json.loads(text)
    except RecursionError:
        raise PayloadError("payload JSON is nested too deeply") from None
    except ValueError as e:
        raise PayloadError(f"payload is not valid UTF-8 JSON: {e}") from None
    if not isinstance(obj, dict):
        raise PayloadError(f"payload must be a JSON object, got {type(obj).__name__}")
    if "v" not in obj:
        raise PayloadError('missing field "v" (wire version)', "v")
    v = obj["v"]
    if type(v) is not int or v != WIRE_VERSION:
        raise PayloadError(
            f'unsupported wire version "v"={v!r}; this build speaks {WIRE_VERSION}', "v"
        )
    return obj
