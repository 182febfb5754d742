"""Request/reply over Zenoh queryables with the wire's ControlRequest / ControlReply.

Client side::

    result = call(session, keys.control, "start_trial", {"task": "door"}, timeout_s=2.0)
    record = call(session, keys.trial(3), "get", {}, 5.0, payload_type=TrialRecord)

``call`` returns ``ControlReply.result`` (a dict) — or, with ``payload_type``, the reply decoded
as that message — and raises :class:`PeerUnavailable` (no valid reply in time) or
:class:`RemoteError` (the server answered ``ok=False``).

Server side::

    session.declare_queryable(keys.control, serve_control({"estop": on_estop}, counters))

A handler is ``handler(request: ControlRequest, key: str) -> dict | None | <wire message>``; a
dict (or None) becomes ``ControlReply(ok=True, result=...)``, a message is sent as is. A handler
that raises is answered with ``ok=False`` and ``error="<Type>: <message>"``: the queryable
never dies on a bad request.
"""

from __future__ import annotations

import itertools
import logging
import time
from typing import Any, Callable, Mapping

from wire import qos
from wire.errors import DecodeError, WireError
from wire.messages import ControlReply, ControlRequest, DecodeCounters, decode, encode

log = logging.getLogger("rehab.wire.rpc")

Handler = Callable[[ControlRequest, str], Any]
_seq = itertools.count(1)


class RpcError(WireError):
    """Base of request/reply failures."""


class PeerUnavailable(RpcError):
    """No valid reply arrived before the timeout (nobody serves the key, or it is too slow)."""


class RemoteError(RpcError):
    """The server answered the request with ``ok=False``."""

    def __init__(self, op: str, error: str) -> None:
        super().__init__(f"{op}: {error}")
        self.op = op
        self.error = error


def make_request(op: str, params: Mapping[str, Any] | None = None) -> bytes:
    """An encoded ControlRequest (what ``call`` sends as the query payload)."""
    return encode(ControlRequest(next(_seq), time.time_ns(), op, dict(params or {})))


def call(session, key: str, op: str, params: Mapping[str, Any] | None = None,
         timeout_s: float = 2.0, *, payload_type: type | None = None) -> Any:  # fmt: skip
    """Send ``op`` to the queryable on ``key``; the first valid reply's result (see module doc)."""
    replies = session.get(key, payload=make_request(op, params), timeout=timeout_s)
    problems: list[str] = []
    for reply in replies:
        ok = reply.ok
        payload = (ok if ok is not None else reply.err).payload.to_bytes()
        if payload_type is not None and payload_type is not ControlReply:
            try:
                return decode(payload, payload_type)
            except DecodeError as exc:
                problems.append(str(exc))  # maybe an error reply: read it as one below
        try:
            answer = decode(payload, ControlReply)
        except DecodeError as exc:
            problems.append(str(exc))
            continue
        if not answer.ok:
            raise RemoteError(answer.op, answer.error)
        if payload_type is not None and payload_type is not ControlReply:
            continue
        return answer if payload_type is ControlReply else answer.result
    detail = f" (invalid replies: {problems})" if problems else ""
    raise PeerUnavailable(f"no valid reply to {op!r} on {key!r} within {timeout_s} s{detail}")


def reply_bytes(op: str, *, ok: bool, error: str = "", result: dict | None = None) -> bytes:
    """An encoded ControlReply."""
    return encode(ControlReply(next(_seq), time.time_ns(), op, ok, error, dict(result or {})))


def serve_control(handlers: Mapping[str, Handler], counters: DecodeCounters | None = None,
                  reply_qos: qos.StreamQos = qos.CONTROL) -> Callable[[Any], None]:  # fmt: skip
    """A queryable callback dispatching ControlRequests to ``handlers`` by ``op``."""
    counters = counters if counters is not None else DecodeCounters()
    reply_kwargs = reply_qos.reply_kwargs()

    def on_query(query) -> None:
        key = str(query.key_expr)
        payload = query.payload
        request = None
        if payload is None:
            counters.reject("malformed", "query without a payload")
        else:
            request = counters.try_decode(payload.to_bytes(), ControlRequest)
        if request is None:
            out = reply_bytes("", ok=False, error=f"invalid request: {counters.last_error}")
        else:
            out = _dispatch(handlers, request, key)
        try:
            query.reply(query.key_expr, out, **reply_kwargs)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError; a reply failure must not kill the queryable
            log.warning("reply on %s failed: %s", key, exc)
        finally:
            _finish(query)

    return on_query


def _finish(query) -> None:
    """Send the query's final response now. zenoh sends it when the Query object is dropped; a
    handler's exception whose traceback reaches this frame keeps it alive in a reference cycle
    until the garbage collector runs, and the asker waits out its whole timeout (measured: an
    invalid gateway op answered in 5.0 s instead of 3 ms)."""
    try:
        query.drop()
    except Exception as exc:  # noqa: BLE001 - already dropped, or a session closing
        log.debug("dropping a query failed: %s", exc)


def answering(callback: Callable[[Any], None]) -> Callable[[Any], None]:
    """A queryable callback that always sends its final response when ``callback`` returns."""

    def on_query(query) -> None:
        try:
            callback(query)
        finally:
            _finish(query)

    return on_query


def _dispatch(handlers: Mapping[str, Handler], request: ControlRequest, key: str) -> bytes:
    handler = handlers.get(request.op)
    if handler is None:
        return reply_bytes(request.op, ok=False,
                           error=f"unknown op {request.op!r}; expected one of {sorted(handlers)}")
    try:
        result = handler(request, key)
        if result is None or isinstance(result, dict):
            return reply_bytes(request.op, ok=True, result=result or {})
        return encode(result)
    except Exception as exc:  # noqa: BLE001 - the server boundary: report, never die
        return reply_bytes(request.op, ok=False, error=f"{type(exc).__name__}: {exc}")
