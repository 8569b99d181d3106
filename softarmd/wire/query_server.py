"""One Zenoh query server for every request/reply family: the daemon's commands
(``{prefix}/cmd/*``, softarmd.wire.rpc.CommandServer) and the virtual plant's fault commands
(``{prefix}/sim/*``, sim_bus.faults.FaultServer).

The server answers every query on ``{base}*`` with exactly one reply in the command reply
schema ``{"v": 1, "ok": bool, "reason": str, "data": {}}``. A query on a non-concrete key gets
an error reply; a request that does not parse is refused here (the handler never sees it);
handler exceptions become refusals. A handler may answer later by returning a Future: the
server replies when it resolves, so no Zenoh callback thread waits on slow work. Names may be
rate-limited per requesting session (the client names its session in the query's attachment)
and in all, so a flood costs answers, never the handler's time.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from typing import Any, Generic, Self, TypeVar

import zenoh

from softarmd.wire.codec import MIME, SCHEMA_REPLY, dumps
from softarmd.wire.commands import MAX_REASON_CHARS, Refusal, Reply

MAX_SOURCE_CHARS = 64
_MAX_SOURCES = 1024

REPLY_ENCODING = zenoh.Encoding(MIME).with_schema(SCHEMA_REPLY)

R = TypeVar("R")  # the parsed request type of one family (a Command, a FaultCommand)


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


def _handler_error(request: Any, e: Exception) -> str:
    return f"handler error: {type(e).__name__}: {e}"


class QueryServer(Generic[R]):
    """Declares ``{base}*`` and answers every query with one reply.

    ``parse(name, payload) -> request | Refusal`` (never raises) turns the last key chunk and
    the payload into a request; ``handler(request) -> Reply | Future[Reply]`` runs in a Zenoh
    callback thread, serialised under one lock unless ``serialised(request)`` is false (a
    snapshot read that must not queue behind slow commands), so it must be quick. ``prepare``
    may stamp a request on receipt (a deadline). ``rate_limits`` maps a name to its limiter;
    ``limited_reply(name, limiter)`` is the refusal a limited query gets (encoded once).
    Reply data is taken as immutable once returned: an identical reply is encoded once.
    """

    def __init__(self, session: zenoh.Session, base: str,
                 parse: Callable[[str, bytes | None], R | Refusal],
                 handler: Callable[[R], Reply | Future[Reply]], *, what: str = "request",
                 serialised: Callable[[R], bool] = lambda request: True,
                 prepare: Callable[[R], R] | None = None,
                 rate_limits: Mapping[str, RateLimiter] | None = None,
                 limited_reply: Callable[[str, RateLimiter], Reply] | None = None,
                 error_reason: Callable[[R, Exception], str] = _handler_error,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not base.endswith("/"):
            raise ValueError(f"base must end with '/', got {base!r}")
        self._base = base
        self._what = what
        self._parse, self._handler = parse, handler
        self._serialised, self._prepare = serialised, prepare
        self._error_reason = error_reason
        self._clock = clock
        self.rate_limits = dict(rate_limits or {})
        self._limited: dict[str, bytes] = {}
        for name, limiter in self.rate_limits.items():
            reply = (limited_reply(name, limiter) if limited_reply is not None
                     else Reply(False, f"{name}: rate limited", {"rate_limited": True}))
            self._limited[name] = encode_reply(reply)
        self._handler_lock = threading.Lock()
        self._counts_lock = threading.Lock()
        self.counts: dict[str, int] = {"accepted": 0, "refused": 0, "invalid": 0, "errors": 0,
                                       "rate_limited": 0}
        self._last_encoded: tuple[dict, tuple[bool, str], bytes] | None = None
        self._queryable = session.declare_queryable(base + "*", self._on_query)

    def _count(self, name: str) -> None:
        with self._counts_lock:
            self.counts[name] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        deferred = False
        try:
            key = str(query.key_expr)
            name = key[len(self._base):] if key.startswith(self._base) else ""
            if not name or any(c in name for c in "*$/"):
                # A glob cannot name one request, and a reply must go on a concrete key.
                self._count("invalid")
                query.reply_err(f"{self._what} keys must be concrete, got {key!r}".encode())
                return
            limiter = self.rate_limits.get(name)
            if limiter is not None and not limiter.allow(_source(query), self._clock()):
                self._count("rate_limited")
                query.reply(key, self._limited[name], encoding=REPLY_ENCODING)
                return
            payload = query.payload
            request = self._parse(name, None if payload is None else payload.to_bytes())
            if isinstance(request, Refusal):
                self._count("invalid")
                reply: Reply | Future = Reply(False, request.reason)
            else:
                if self._prepare is not None:
                    request = self._prepare(request)
                reply = self._dispatch(request)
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

    def _dispatch(self, request: R) -> Reply | Future:
        try:
            if self._serialised(request):
                with self._handler_lock:
                    reply = self._handler(request)
            else:
                reply = self._handler(request)
            if isinstance(reply, Future):
                return reply
            if not isinstance(reply, Reply):
                raise TypeError(f"handler returned {type(reply).__name__}, expected Reply")
        except Exception as e:
            self._count("errors")
            return Reply(False, self._error_reason(request, e)[:MAX_REASON_CHARS])
        self._count("accepted" if reply.ok else "refused")
        return reply

    def _reply(self, query: zenoh.Query, key: str, reply: Reply) -> None:
        last = self._last_encoded
        if last is not None and last[0] is reply.data and last[1] == (reply.ok, reply.reason):
            payload = last[2]  # the same snapshot as the last reply (status polls): encoded once
        else:
            payload = encode_reply(reply)
            self._last_encoded = (reply.data, (reply.ok, reply.reason), payload)
        query.reply(key, payload, encoding=REPLY_ENCODING)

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

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:
            pass  # session already closed

    def __enter__(self) -> Self:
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
