"""Zenoh key-expression layout: the single source of truth for every key the daemon uses.

Layout under a configurable prefix (default ``softarm/arm0``)::

    {prefix}/mocap/{body}      pose samples, one key per rigid body (put, mocap -> daemon)
    {prefix}/mocap/frame       or all bodies of one capture in one sample (put, mocap -> daemon)
    {prefix}/cmd/{verb}        commands (query -> reply, client -> daemon)
    {prefix}/telemetry         control-loop telemetry (put, daemon -> observers)
    {prefix}/status            daemon status snapshot (put, daemon -> observers)
    {prefix}/events/{kind}     events and faults (put, daemon -> observers)

Bodies are ``base`` then the tip of each segment, ``seg1`` .. ``segN``, in that order: the index
of a body in :attr:`WireKeys.bodies` is its row in every (nb, ...) array of the wire package.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "softarm/arm0"
DEFAULT_N_SEGMENTS = 2

BASE_BODY = "base"
# Quaternion component order on the wire and in every array of this package: scalar first.
QUAT_ORDER = ("w", "x", "y", "z")

VERBS = (
    "arm",
    "disarm",
    "run",
    "stop",
    "estop",
    "reset",
    "select_controller",
    "set_gains",
    "reset_adaptation",
    "status",
)

# One key chunk: lowercase identifier, so it can never carry a wildcard or a separator.
_CHUNK_RE = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
# Prefix chunks may be a little freer (e.g. "arm-0") but never wildcards or Zenoh specials.
_PREFIX_CHUNK_RE = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")


def segment_body(i: int) -> str:
    """Name of the rigid body at the tip of segment ``i`` (1-based)."""
    return f"seg{i}"


def body_names(n_segments: int) -> tuple[str, ...]:
    """Every tracked body in array-row order: base, seg1, ..., segN (keys, logs, frames)."""
    return (BASE_BODY, *(segment_body(i) for i in range(1, n_segments + 1)))


def check_chunk(name: str, what: str) -> str:
    """Return ``name`` if it is a valid single key chunk, else raise ValueError saying why."""
    if not isinstance(name, str) or not _CHUNK_RE.match(name):
        raise ValueError(
            f"{what} {name!r} is not a valid key chunk (lowercase letter, then up to 31 of "
            "[a-z0-9_])"
        )
    return name


def check_prefix(prefix: str) -> str:
    """Return ``prefix`` if usable as a key prefix, else raise ValueError saying why."""
    if not isinstance(prefix, str) or not prefix:
        raise ValueError(f"key prefix must be a non-empty string, got {prefix!r}")
    chunks = prefix.split("/")
    for chunk in chunks:
        if not _PREFIX_CHUNK_RE.match(chunk):
            raise ValueError(
                f"key prefix {prefix!r}: chunk {chunk!r} must be 1-64 of [A-Za-z0-9_-.] "
                "(no wildcards, no empty chunks, no leading/trailing '/')"
            )
    return prefix


@dataclass(frozen=True)
class WireKeys:
    """All key expressions for one arm. Build once, share everywhere."""

    prefix: str = DEFAULT_PREFIX
    n_segments: int = DEFAULT_N_SEGMENTS

    def __post_init__(self) -> None:
        check_prefix(self.prefix)
        if (
            not isinstance(self.n_segments, int)
            or isinstance(self.n_segments, bool)
            or not 1 <= self.n_segments <= 16
        ):
            raise ValueError(f"n_segments must be an int in [1, 16], got {self.n_segments!r}")

    @property
    def bodies(self) -> tuple[str, ...]:
        """Body names in array-row order: base, seg1, ..., segN."""
        return body_names(self.n_segments)

    def body_index(self, body: str) -> int:
        try:
            return self.bodies.index(body)
        except ValueError:
            raise ValueError(f"unknown body {body!r}; expected one of {self.bodies}") from None

    def mocap(self, body: str) -> str:
        self.body_index(body)
        return f"{self.prefix}/mocap/{body}"

    @property
    def mocap_frame(self) -> str:
        """One sample per capture, every body's pose in it (no body is called "frame")."""
        return f"{self.prefix}/mocap/frame"

    @property
    def mocap_all(self) -> str:
        return f"{self.prefix}/mocap/*"

    def cmd(self, verb: str) -> str:
        if verb not in VERBS:
            raise ValueError(f"unknown command verb {verb!r}; expected one of {VERBS}")
        return f"{self.prefix}/cmd/{verb}"

    @property
    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/*"

    @property
    def cmd_base(self) -> str:
        """``{prefix}/cmd`` — the parent of every command key (no trailing slash)."""
        return f"{self.prefix}/cmd"

    @property
    def telemetry(self) -> str:
        return f"{self.prefix}/telemetry"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    def event(self, kind: str) -> str:
        check_chunk(kind, "event kind")
        return f"{self.prefix}/events/{kind}"

    @property
    def events_all(self) -> str:
        return f"{self.prefix}/events/*"
