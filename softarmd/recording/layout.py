"""Shape of one recorded control cycle: the layout, its numpy record dtype and its MCAP schema.

The record is laid out so that its raw little-endian bytes *are* a valid CDR body for the
ros2msg schema generated here (every 8-byte field first, then 4-byte, then 1-byte fields, so
no CDR alignment padding is ever needed). The writer therefore serializes a cycle with one
`tobytes()` and Foxglove decodes the channel without any plugin.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from softarmd.control.names import CONTROLLER_CODES
from softarmd.daemon.states import STATE_NAMES, State
from softarmd.wire.keys import body_names as wire_body_names

CONTROLLER_NAMES = tuple(CONTROLLER_CODES)  # indexed by code
# State codes index the daemon's states (softarmd.daemon.states, code = State value); a log keeps
# the names it was written with, so older logs read with theirs. Matched case-insensitively.
RUNNING_STATE = State.RUNNING.name

_MAX_DIM = 4096  # guards against a typo allocating gigabytes for the ring

# (name, numpy base type, shape key, ros2msg type, unit/meaning). Shape key is resolved against
# the layout; order matters (alignment, see module docstring).
_FIELDS: tuple[tuple[str, str, str, str, str], ...] = (
    ("t_mono_ns", "<i8", "", "int64", "CLOCK_MONOTONIC time of the cycle start [ns]"),
    ("cycle", "<u8", "", "uint64", "cycle index, +1 per loop period"),
    ("wake_latency_ns", "<i8", "", "int64", "wake-up minus deadline [ns]"),
    ("work_ns", "<i8", "", "int64", "time spent computing the cycle [ns]"),
    ("overrun_count", "<u8", "", "uint64", "cumulative count of missed deadlines"),
    ("dropped_total", "<u8", "", "uint64", "cumulative records the recorder dropped (queue full)"),
    ("body_position", "<f8", "bodies,3", "float64", "rigid-body positions, world frame [m]"),
    ("body_quat_xyzw", "<f8", "bodies,4", "float64", "rigid-body orientations (x, y, z, w)"),
    ("q", "<f8", "q", "float64", "configuration"),
    ("qd", "<f8", "q", "float64", "configuration rate"),
    ("x", "<f8", "3", "float64", "tip position, world frame [m]"),
    ("x_d", "<f8", "3", "float64", "desired tip position, world frame [m]"),
    ("pressure_cmd_bar", "<f8", "chambers", "float64", "commanded chamber pressures [bar gauge]"),
    ("pressure_meas_bar", "<f8", "chambers", "float64", "measured chamber pressures [bar gauge]"),
    ("a_hat", "<f8", "coeffs", "float64", "adapted dynamic coefficients"),
    ("b_hat", "<f8", "q", "float64", "adapted disturbance bounds"),
    ("s", "<f8", "q", "float64", "sliding variable"),
    ("preview_s", "<f8", "", "float64", "preview horizon the controller used (adapted by AC) [s]"),
    ("fault_mask", "<u4", "", "uint32", "fault bitmask"),
    ("controller", "<u1", "", "uint8", "controller code, see CONTROLLER_* constants"),
    ("state", "<u1", "", "uint8", "lifecycle state code, see STATE_* constants"),
)
FIELD_NAMES = tuple(f[0] for f in _FIELDS)


def _check_names(what: str, names: tuple[str, ...], limit: int) -> None:
    if not isinstance(names, tuple) or not names:
        raise ValueError(f"CycleLayout.{what}: must be a non-empty tuple of str, got {names!r}")
    if len(names) > limit:
        raise ValueError(f"CycleLayout.{what}: at most {limit} names, got {len(names)}")
    for n in names:
        if not (isinstance(n, str) and n and n.isprintable() and '"' not in n):
            raise ValueError(f"CycleLayout.{what}: bad name {n!r} (printable, no quotes)")
    if len(set(names)) != len(names):
        raise ValueError(f"CycleLayout.{what}: names must be unique, got {names!r}")


@dataclass(frozen=True)
class CycleLayout:
    """Sizes of one cycle record, plus the names that give its codes meaning.

    n_bodies counts the tracked rigid bodies (base + one per segment tip); n_q is the
    configuration size (2 per segment); n_coeffs the length of a_hat. Codes stored in the
    `controller` and `state` fields index `controller_names` and `state_names`.
    """

    n_bodies: int
    n_q: int
    n_chambers: int
    n_coeffs: int
    body_names: tuple[str, ...] | None = None  # None: the wire's, base, seg1, seg2, ...
    state_names: tuple[str, ...] = STATE_NAMES
    controller_names: tuple[str, ...] = CONTROLLER_NAMES

    def __post_init__(self) -> None:
        for name in ("n_bodies", "n_q", "n_chambers", "n_coeffs"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= _MAX_DIM):
                raise ValueError(f"CycleLayout.{name}: must be an int in 1..{_MAX_DIM}, got {v!r}")
        if self.body_names is None:
            object.__setattr__(self, "body_names", wire_body_names(self.n_bodies - 1))
        _check_names("body_names", self.body_names, _MAX_DIM)
        if len(self.body_names) != self.n_bodies:
            raise ValueError(
                f"CycleLayout.body_names: need {self.n_bodies} names, got {len(self.body_names)}"
            )
        _check_names("state_names", self.state_names, 256)  # codes are uint8
        _check_names("controller_names", self.controller_names, 256)

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> CycleLayout:
        d = json.loads(text)
        for key in ("body_names", "state_names", "controller_names"):
            if d.get(key) is not None:
                d[key] = tuple(d[key])
        return cls(**d)


def _shape(key: str, layout: CycleLayout) -> tuple[int, ...]:
    sizes = {
        "bodies": layout.n_bodies,
        "q": layout.n_q,
        "chambers": layout.n_chambers,
        "coeffs": layout.n_coeffs,
    }
    return tuple(sizes[k] if k in sizes else int(k) for k in key.split(",") if k)


@lru_cache(maxsize=32)
def record_dtype(layout: CycleLayout) -> np.dtype:
    """Packed little-endian structured dtype of one cycle; fill fields by name."""
    if not isinstance(layout, CycleLayout):
        raise TypeError(f"record_dtype: expected a CycleLayout, got {type(layout).__name__}")
    return np.dtype([(name, base, _shape(key, layout)) for name, base, key, _, _ in _FIELDS])


def blank_record(layout: CycleLayout) -> np.ndarray:
    """A 0-d record with floats NaN (= not provided this cycle) and integers 0."""
    rec = np.zeros((), record_dtype(layout))
    for name, base, *_ in _FIELDS:
        if base == "<f8":
            rec[name] = math.nan
    return rec


def _const_name(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).upper()


CYCLE_SCHEMA_NAME = "softarm_msgs/msg/Cycle"


def cycle_schema(layout: CycleLayout) -> str:
    """ros2msg text of the cycle record (CDR encoding), with the name tables as constants."""
    lines = ["# One control cycle of softarmd. Arrays of bodies are row-major (body, axis)."]
    for prefix, names in (("CONTROLLER", layout.controller_names), ("STATE", layout.state_names)):
        lines += [f"uint8 {prefix}_{_const_name(n)}={i}" for i, n in enumerate(names)]
    for name, _, key, ros_type, doc in _FIELDS:
        shape = _shape(key, layout)
        suffix = f"[{math.prod(shape)}]" if shape else ""
        lines.append(f"{ros_type}{suffix} {name}  # {doc}")
    return "\n".join(lines) + "\n"


def dtype_to_json(dtype: np.dtype) -> str:
    return json.dumps(np.lib.format.dtype_to_descr(dtype))


def dtype_from_json(text: str) -> np.dtype:
    """Inverse of dtype_to_json; JSON turned the (name, type, shape) tuples into lists."""
    fields = json.loads(text)
    return np.dtype([(f[0], f[1], tuple(f[2])) if len(f) == 3 else (f[0], f[1]) for f in fields])
