"""Commands over Zenoh queries: the daemon-side CommandServer and the CommandClient.

A command is a query on ``{prefix}/cmd/{verb}``; the daemon answers every query it receives
with exactly one reply whose payload is ``{"v": 1, "ok": bool, "reason": str, "data": {}}``.
Invalid commands are refused by the server itself (the handler never sees them); handler
exceptions become refusals. A query nobody answers (daemon down, or denied by the access
control of the Zenoh network) surfaces on the client as NoReplyError.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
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
    parse_command,
)
from softarmd.wire.keys import WireKeys

MAX_REPLY_BYTES = 1024 * 1024
# Extra wait beyond the Zenoh query timeout before the client gives up on its own.
_CLIENT_GRACE_S = 1.0

Handler = Callable[[Command], Reply]

_REPLY_ENCODING = zenoh.Encoding(MIME).with_schema(SCHEMA_REPLY)
_COMMAND_ENCODING = zenoh.Encoding(MIME).with_schema(SCHEMA_COMMAND)


class NoReplyError(TimeoutError):
    """No reply arrived within the timeout (daemon absent, unreachable, or access denied)."""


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

    ``handler(cmd) -> Reply`` runs in a Zenoh callback thread, one command at a time (calls
    are serialised here), so it must be quick and must not block on the control loop.
    """

    def __init__(self, session: zenoh.Session, keys: WireKeys, handler: Handler) -> None:
        self._keys = keys
        self._handler = handler
        self._base = keys.cmd_base + "/"
        self._handler_lock = threading.Lock()
        self._counts_lock = threading.Lock()
        self.counts: dict[str, int] = {"accepted": 0, "refused": 0, "invalid": 0, "errors": 0}
        self._queryable = session.declare_queryable(keys.cmd_all, self._on_query)

    def _count(self, name: str) -> None:
        with self._counts_lock:
            self.counts[name] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            verb = key[len(self._base) :] if key.startswith(self._base) else ""
            if not verb or any(c in verb for c in "*$/"):
                # A glob cannot name one command, and a reply must go on a concrete key.
                self._count("invalid")
                query.reply_err(f"command keys must be concrete, got {key!r}".encode())
                return
            payload = query.payload
            cmd = parse_command(verb, None if payload is None else payload.to_bytes())
            if isinstance(cmd, Refusal):
                self._count("invalid")
                reply = Reply(False, cmd.reason)
            else:
                reply = self._dispatch(cmd)
            query.reply(key, encode_reply(reply), encoding=_REPLY_ENCODING)
        except Exception as e:  # a reply failure must not kill the Zenoh callback thread
            self._count("errors")
            try:
                query.reply_err(f"server error: {type(e).__name__}: {e}"[:MAX_REASON_CHARS])
            except Exception:
                pass
        finally:
            try:
                query.drop()  # finalise now, so the querier is not left waiting
            except Exception:
                pass

    def _dispatch(self, cmd: Command) -> Reply:
        try:
            with self._handler_lock:
                reply = self._handler(cmd)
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


class CommandClient:
    """Sends commands and waits (bounded) for the daemon's reply."""

    def __init__(self, session: zenoh.Session, keys: WireKeys) -> None:
        self._session = session
        self._keys = keys

    def call(self, verb: str, /, *, timeout_s: float = 2.0, **fields: Any) -> Reply:
        """Send ``verb`` with ``fields``; return the Reply (accepted or refused, and why).

        Raises NoReplyError if nothing answered within ``timeout_s``; ValueError for an
        unknown verb, or fields that are non-finite or have no JSON form (nothing is sent).
        """
        key = self._keys.cmd(verb)
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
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
                    box.append(Reply(False, f"error reply: {text}"[:MAX_REASON_CHARS]))
            except Exception as e:  # a malformed reply is an answer, just not a valid one
                box.append(Reply(False, f"malformed reply: {e}"[:MAX_REASON_CHARS]))
            done.set()

        handler = zenoh.handlers.Callback(on_reply, done.set)
        kwargs: dict[str, Any] = {"timeout": float(timeout_s)}
        if payload is not None:
            kwargs.update(payload=payload, encoding=_COMMAND_ENCODING)
        self._session.get(key, handler, **kwargs)
        done.wait(timeout_s + _CLIENT_GRACE_S)
        if not box:
            raise NoReplyError(f"no reply to {key} within {timeout_s:g} s")
        return box[0]
