"""Commands over Zenoh queries: the daemon-side CommandServer and the CommandClient.

A command is a query on ``{prefix}/cmd/{verb}``; the daemon answers every query it receives
with exactly one reply whose payload is ``{"v": 1, "ok": bool, "reason": str, "data": {}}``.
CommandServer is the generic QueryServer (softarmd.wire.query_server: concrete keys, one reply,
refusals, deferred replies) with the command family's rules: commands parsed by
`parse_command`, serialised except ``status``, whose queries are rate-limited per requesting
session and in all, so a flood costs answers, never the control loop. A query nobody answers
in time (daemon down, denied by the access control of the Zenoh network, or slower than the
client's timeout) surfaces on the client as NoReplyError: the state is then unknown.

The client sends its timeout in the command (``timeout_s``); the server turns it into a
deadline on receipt, and the daemon starts nothing for a command past its deadline.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import replace
from typing import Any

import zenoh

from softarmd.wire.codec import MIME, SCHEMA_COMMAND, PayloadError, dumps, loads_object
from softarmd.wire.commands import MAX_REASON_CHARS, Command, Reply, Status, parse_command
from softarmd.wire.keys import WireKeys
from softarmd.wire.query_server import QueryServer, RateLimiter

MAX_REPLY_BYTES = 1024 * 1024
# The client waits this much beyond its timeout for the reply of a command the daemon started
# just before the deadline; Zenoh's own query timeout is later still, so it never answers first.
REPLY_GRACE_S = 0.25
_ZENOH_EXTRA_S = 1.0
# Status queries answered per second: per requesting session, and in all.
STATUS_RATE_PER_SESSION = 50.0  # a poll every 20 ms; status snapshots are 20 ms apart anyway
STATUS_RATE_TOTAL = 200.0

Handler = Callable[[Command], "Reply | Future[Reply]"]

_COMMAND_ENCODING = zenoh.Encoding(MIME).with_schema(SCHEMA_COMMAND)


class NoReplyError(TimeoutError):
    """No reply arrived within the timeout (daemon absent, unreachable, access denied, or the
    command outlasted the timeout): whether the command was carried out is unknown."""


def decode_reply(payload: bytes | str) -> Reply:
    """Decode a reply payload; raises PayloadError saying what was wrong."""
    obj = loads_object(payload, MAX_REPLY_BYTES)
    ok, reason, data = obj.get("ok"), obj.get("reason", ""), obj.get("data", {})
    if type(ok) is not bool or type(reason) is not str or type(data) is not dict:
        raise PayloadError("reply needs ok: bool, reason: str, data: object")
    return Reply(ok, reason, data)


def _with_deadline(cmd: Command) -> Command:
    """The requester's timeout as a deadline from receipt: the daemon starts nothing later."""
    if cmd.timeout_s is None:
        return cmd
    return replace(cmd, deadline_ns=time.monotonic_ns() + int(cmd.timeout_s * 1e9))


class CommandServer(QueryServer[Command]):
    """Declares the command queryable (``{prefix}/cmd/*``) and answers every query.

    ``handler(cmd) -> Reply | Future[Reply]`` runs in a Zenoh callback thread, one command at
    a time (calls are serialised, except ``status``, which only reads a snapshot), so it must
    be quick; work that takes time returns a Future, answered when it resolves. ``status`` is
    rate-limited by ``status_limiter``.
    """

    def __init__(self, session: zenoh.Session, keys: WireKeys, handler: Handler, *,
                 status_limiter: RateLimiter | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._keys = keys
        self.status_limiter = status_limiter or RateLimiter(STATUS_RATE_PER_SESSION,
                                                            STATUS_RATE_TOTAL)
        super().__init__(session, keys.cmd_base + "/", parse_command, handler, what="command",
                         serialised=lambda cmd: not isinstance(cmd, Status),
                         prepare=_with_deadline, rate_limits={"status": self.status_limiter},
                         limited_reply=self._rate_limited, clock=clock)

    def _rate_limited(self, verb: str, lim: RateLimiter) -> Reply:
        return Reply(False, f"{verb}: rate limited (at most {lim.per_source_hz:g} per s per "
                            f"session, {lim.total_hz:g} per s in all); the daemon also publishes "
                            f"its status on {self._keys.status} every second",
                     {"rate_limited": True, "retry_after_s": 1.0 / lim.per_source_hz})


class CommandClient:
    """Sends commands and waits (bounded) for the daemon's reply."""

    def __init__(self, session: zenoh.Session, keys: WireKeys) -> None:
        self._session = session
        self._keys = keys

    def call(self, verb: str, /, *, timeout_s: float = 2.0, **fields: Any) -> Reply:
        """Send ``verb`` with ``fields``; return the Reply (accepted or refused, and why).

        The command carries ``timeout_s``: the daemon starts nothing for it once that long has
        passed since it arrived. Raises NoReplyError if nothing answered within ``timeout_s``
        (state unknown); ValueError for an unknown verb, or fields that are non-finite or have
        no JSON form (nothing is sent).
        """
        key = self._keys.cmd(verb)
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        fields = {"timeout_s": float(timeout_s), **fields}
        try:
            payload = dumps(fields, strict=True)  # NaN would silently become null otherwise
        except (TypeError, ValueError) as e:
            raise ValueError(f"{verb}: {e}") from None
        return self.call_raw(key, payload, timeout_s=timeout_s)

    def call_raw(self, key: str, payload: bytes | None, *, timeout_s: float = 2.0) -> Reply:
        """Send an arbitrary payload (tests and tools); same reply handling as :meth:`call`."""
        done = threading.Event()
        box: list[Reply] = []

        def on_reply(r: zenoh.Reply) -> None:
            if box:
                return  # several daemons on one prefix: the first answer wins
            try:
                ok = r.ok
                if ok is not None:
                    box.append(decode_reply(ok.payload.to_bytes()))
                else:
                    err = r.err
                    text = err.payload.to_bytes().decode("utf-8", "replace") if err else "?"
                    if text == "Timeout":
                        return  # Zenoh's own query timeout: no answer, not a refusal
                    box.append(Reply(False, f"error reply: {text}"[:MAX_REASON_CHARS]))
            except Exception as e:  # a malformed reply is an answer, just not a valid one
                box.append(Reply(False, f"malformed reply: {e}"[:MAX_REASON_CHARS]))
            done.set()

        handler = zenoh.handlers.Callback(on_reply, done.set)
        kwargs: dict[str, Any] = {"timeout": float(timeout_s) + REPLY_GRACE_S + _ZENOH_EXTRA_S,
                                  "attachment": str(self._session.zid())}
        if payload is not None:
            kwargs.update(payload=payload, encoding=_COMMAND_ENCODING)
        self._session.get(key, handler, **kwargs)
        done.wait(timeout_s + REPLY_GRACE_S)
        if not box:
            raise NoReplyError(f"no reply to {key} within {timeout_s:g} s (timed out): the "
                               "command may or may not have been carried out, state unknown: "
                               "check status")
        return box[0]
