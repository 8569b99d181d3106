"""Commands over Zenoh queries: the daemon-side CommandServer and the CommandClient.

A command is a query on ``{prefix}/cmd/{verb}``; the daemon answers every query it receives
with exactly one reply whose payload is ``{"v": 1, "ok": bool, "reason": str, "data": {}}``.
Invalid commands are refused by the server itself (the handler never sees them); handler
exceptions become refusals. A handler may answer later: it returns a Future and the server
replies when it resolves, so no Zenoh callback thread waits on slow work. A query nobody
answers in time (daemon down, denied by the access control of the Zenoh network, or slower
than the client's timeout) surfaces on the client as NoReplyError: the state is then unknown.

The client sends its timeout in the command (``timeout_s``); the server turns it into a
deadline on receipt, and the daemon starts nothing for a command past its deadline.
Status queries are rate-limited per requesting session (the client names its session in the
query's attachment) and in all, so a flood costs answers, never the control loop.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import replace
from typing import Any

import zenoh

from softarmd.wire.codec import (
    MIME,
    SCHEMA_COMMAND,
    SCHEMA_REPLY,
    PayloadError,
    dumps,
    loads_object,
)
from softarmd.wire.commands import (
    MAX_REASON_CHARS,
    Command,
    Refusal,
    Reply,
    Status,
    parse_command,
)
from softarmd.wire.keys import WireKeys

MAX_REPLY_BYTES = 1024 * 1024
# The client waits this much beyond its timeout for the reply of a command the daemon started
# just before the deadline; Zenoh's own query timeout is later still, so it never answers first.
REPLY_GRACE_S = 0.25
_ZENOH_EXTRA_S = 1.0
# Status queries answered per second: per requesting session, and in all.
STATUS_RATE_PER_SESSION = 50.0  # a poll every 20 ms; status snapshots are 20 ms apart anyway
STATUS_RATE_TOTAL = 200.0
MAX_SOURCE_CHARS = 64
_MAX_SOURCES = 1024

Handler = Callable[[Command], "Reply | Future[Reply]"]

_REPLY_ENCODING = zenoh.Encoding(MIME).with_schema(SCHEMA_REPLY)
_COMMAND_ENCODING = zenoh.Encoding(MIME).with_schema(SCHEMA_COMMAND)


class NoReplyError(TimeoutError):
    """No reply arrived within the timeout (daemon absent, unreachable, access denied, or the
    command outlasted the timeout): whether the command was carried out is unknown."""


class RateLimiter:
    """Token buckets: one per source (bounded number, least recently seen dropped) and one in
    all. `allow(source, now_s)` takes a token from both or from neither."""

    def __init__(self, per_source_hz: float, total_hz: float) -> None:
        self.per_source_hz, self.total_hz = per_source_hz, total_hz
        self._lock = threading.Lock()
        self._sources: OrderedDict[str, list[float]] = OrderedDict()
        self._total = [total_hz, 0.0]  # tokens, last refill time
        self.limited = 0

    @staticmethod
    def _refill(bucket: list[float], rate: float, now: float) -> None:
        bucket[0] = min(rate, bucket[0] + (now - bucket[1]) * rate)  # burst = one second
        bucket[1] = now

    def allow(self, source: str, now_s: float) -> bool:
        with self._lock:
            b = self._sources.pop(source, None) or [self.per_source_hz, now_s]
            self._sources[source] = b
            if len(self._sources) > _MAX_SOURCES:
                self._sources.popitem(last=False)
            self._refill(b, self.per_source_hz, now_s)
            self._refill(self._total, self.total_hz, now_s)
            if b[0] >= 1.0 and self._total[0] >= 1.0:
                b[0] -= 1.0
                self._total[0] -= 1.0
                return True
            self.limited += 1
            return False


def encode_reply(reply: Reply) -> bytes:
    """Encode a reply; data that has no JSON form turns the reply into a refusal saying so."""
    reason = str(reply.reason)[:MAX_REASON_CHARS]
    try:
        return dumps({"ok": bool(reply.ok), "reason": reason, "data": dict(reply.data or {})})
    except (TypeError, ValueError) as e:
        msg = f"handler returned reply data without a JSON form: {e}"[:MAX_REASON_CHARS]
        return dumps({"ok": False, "reason": msg, "data": {}})


def decode_reply(payload: bytes | str) -> Reply:
    """Decode a reply payload; raises PayloadError saying what was wrong."""
    obj = loads_object(payload, MAX_REPLY_BYTES)
    ok, reason, data = obj.get("ok"), obj.get("reason", ""), obj.get("data", {})
    if type(ok) is not bool or type(reason) is not str or type(data) is not dict:
        raise PayloadError("reply needs ok: bool, reason: str, data: object")
    return Reply(ok, reason, data)


class CommandServer:
    """Declares the command queryable and answers every query.

    ``handler(cmd) -> Reply | Future[Reply]`` runs in a Zenoh callback thread, one command at
    a time (calls are serialised here, except ``status``, which only reads a snapshot), so it
    must be quick; work that takes time returns a Future, answered when it resolves.
    """

    def __init__(self, session: zenoh.Session, keys: WireKeys, handler: Handler, *,
                 status_limiter: RateLimiter | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._keys = keys
        self._handler = handler
        self._base = keys.cmd_base + "/"
        self._handler_lock = threading.Lock()
        self._counts_lock = threading.Lock()
        self._clock = clock
        self.status_limiter = status_limiter or RateLimiter(STATUS_RATE_PER_SESSION,
                                                            STATUS_RATE_TOTAL)
        self.counts: dict[str, int] = {"accepted": 0, "refused": 0, "invalid": 0, "errors": 0,
                                       "rate_limited": 0}
        self._limited_bytes = encode_reply(self._rate_limited())
        self._last_encoded: tuple[dict, tuple[bool, str], bytes] | None = None
        self._queryable = session.declare_queryable(keys.cmd_all, self._on_query)

    def _count(self, name: str) -> None:
        with self._counts_lock:
            self.counts[name] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        deferred = False
        try:
            key = str(query.key_expr)
            verb = key[len(self._base) :] if key.startswith(self._base) else ""
            if not verb or any(c in verb for c in "*$/"):
                # A glob cannot name one command, and a reply must go on a concrete key.
                self._count("invalid")
                query.reply_err(f"command keys must be concrete, got {key!r}".encode())
                return
            if verb == "status" and not self.status_limiter.allow(_source(query), self._clock()):
                self._count("rate_limited")
                query.reply(key, self._limited_bytes, encoding=_REPLY_ENCODING)
                return
            payload = query.payload
            cmd = parse_command(verb, None if payload is None else payload.to_bytes())
            if isinstance(cmd, Refusal):
                self._count("invalid")
                reply: Reply | Future = Reply(False, cmd.reason)
            else:
                if cmd.timeout_s is not None:
                    cmd = replace(cmd, deadline_ns=time.monotonic_ns() + int(cmd.timeout_s * 1e9))
                reply = self._dispatch(cmd)
            if isinstance(reply, Future):
                deferred = True  # answered (and finalised) when the future resolves
                reply.add_done_callback(lambda f: self._reply_later(query, key, f))
                return
            self._reply(query, key, reply)
        except Exception as e:  # a reply failure must not kill the Zenoh callback thread
            self._count("errors")
            try:
                query.reply_err(f"server error: {type(e).__name__}: {e}"[:MAX_REASON_CHARS])
            except Exception:
                pass
        finally:
            if not deferred:
                _finalise(query)

    def _rate_limited(self) -> Reply:
        lim = self.status_limiter
        return Reply(False, f"status: rate limited (at most {lim.per_source_hz:g} per s per "
                            f"session, {lim.total_hz:g} per s in all); the daemon also publishes "
                            f"its status on {self._keys.status} every second",
                     {"rate_limited": True, "retry_after_s": 1.0 / lim.per_source_hz})

    def _reply(self, query: zenoh.Query, key: str, reply: Reply) -> None:
        last = self._last_encoded
        if last is not None and last[0] is reply.data and last[1] == (reply.ok, reply.reason):
            payload = last[2]  # the same status snapshot as the last reply: encoded once
        else:
            payload = encode_reply(reply)
            self._last_encoded = (reply.data, (reply.ok, reply.reason), payload)
        query.reply(key, payload, encoding=_REPLY_ENCODING)

    def _reply_later(self, query: zenoh.Query, key: str, fut: Future) -> None:
        try:
            reply = fut.result()
            if not isinstance(reply, Reply):
                raise TypeError(f"handler returned {type(reply).__name__}, expected Reply")
        except Exception as e:
            self._count("errors")
            reply = Reply(False, f"handler error: {type(e).__name__}: {e}"[:MAX_REASON_CHARS])
        else:
            self._count("accepted" if reply.ok else "refused")
        try:
            self._reply(query, key, reply)
        except Exception:  # the querier may be gone (timed out, session closed)
            self._count("errors")
        finally:
            _finalise(query)

    def _dispatch(self, cmd: Command) -> Reply | Future:
        try:
            if isinstance(cmd, Status):  # a snapshot read: never queued behind other commands
                reply = self._handler(cmd)
            else:
                with self._handler_lock:
                    reply = self._handler(cmd)
            if isinstance(reply, Future):
                return reply
            if not isinstance(reply, Reply):
                raise TypeError(f"handler returned {type(reply).__name__}, expected Reply")
        except Exception as e:
            self._count("errors")
            return Reply(False, f"handler error: {type(e).__name__}: {e}"[:MAX_REASON_CHARS])
        self._count("accepted" if reply.ok else "refused")
        return reply

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:
            pass  # session already closed

    def __enter__(self) -> CommandServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _finalise(query: zenoh.Query) -> None:
    try:
        query.drop()  # finalise now, so the querier is not left waiting
    except Exception:
        pass


def _source(query: zenoh.Query) -> str:
    """Who asks: the session id the client puts in the attachment ("" if none)."""
    try:
        att = query.attachment
        return "" if att is None else att.to_bytes()[:MAX_SOURCE_CHARS].decode("utf-8", "replace")
    except Exception:
        return ""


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
