"""Every Call request, before asyncua serves it: decoded strictly, refused with a reason that
names the user and the method, and served in its own lane so it never holds up the connection.

asyncua reads a connection's requests one at a time and awaits each (notes §4.6): a method that
waits for a slow jobs service would hold back every Read and Publish behind it, and an asyncua
client's 1 s watchdog read then declares the connection dead. So a Call is taken off that loop:
each connection has one lane where its Calls run in the order they came (a Start sent right
after a Store still follows it), while its other requests go on being served. That is what lets
a Store wait for the jobs service's answer up to the client's own request timeout
(`request_timeout_hint_s`, the Call's RequestHeader.TimeoutHint) instead of a fixed 50 ms. At
most `LANE_MAX` Calls wait in one lane; one more is refused (BadTooManyOperations).

Before a Call is queued it is decoded here, strictly, so a client's encoding bug reads as one
(asyncua decodes leniently, and the permission ruleset that decodes first turns any failure
into BadUserAccessDenied): a body that does not decode is a ServiceFault BadDecodingError, and
so is one with bytes its structures do not account for (trailing garbage after a JobOrder in
its ExtensionObject, or after the request). Invalid UTF-8 decodes (asyncua keeps the bytes as
lone surrogates) and is the method's own BadInvalidArgument (`has_invalid_utf8`, used by the
MES server's argument checks). A Call the permission ruleset will refuse is refused here, with
one log line naming the user and the method (asyncua's own line names neither).

The hook into asyncua 2.1.0 (re-check it on every upgrade): each new connection's transport is
appended to `iserver.asyncio_transports`; `CallGate.install` then wraps its processor's
`process_message` (already wrapped by the activation's read-ahead, gateways/mes/_activation.py),
and peeks at the request type and header the way asyncua's `UaProcessor.process_message` reads
them.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import functools
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields, is_dataclass
from typing import Any

from asyncua import ua
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary, struct_to_binary

from gateways.mes._users import MesUser

log = logging.getLogger(__name__)

_CALL_REQUEST = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
# Calls waiting in one connection's lane beyond which another is refused.
LANE_MAX = 64

_TIMEOUT_HINT_MS: contextvars.ContextVar[int] = contextvars.ContextVar(
    "mes_call_timeout_hint_ms", default=0
)


def request_timeout_hint_s() -> float:
    """The TimeoutHint of the Call being served, in seconds; 0 when the client gave none (or
    outside a client's Call)."""
    return max(_TIMEOUT_HINT_MS.get(), 0) / 1000


def has_invalid_utf8(value: object) -> bool:
    """Whether a decoded value holds a string that was not valid UTF-8 on the wire (asyncua
    decodes such bytes as lone surrogates, which valid UTF-8 never yields)."""
    return any(_is_surrogated(text) for text in _strings(value))


def _is_surrogated(text: str) -> bool:
    return any("\ud800" <= char <= "\udfff" for char in text)


def _strings(value: object, depth: int = 0) -> Iterator[str]:
    if depth > 32:  # asyncua's decoder nests no deeper than this for what a Call carries
        return
    if isinstance(value, str):
        yield value
    elif isinstance(value, list | tuple):
        for item in value:
            yield from _strings(item, depth + 1)
    elif isinstance(value, ua.Variant):
        yield from _strings(value.Value, depth + 1)
    elif is_dataclass(value) and not isinstance(value, type):
        for item in fields(value):
            yield from _strings(getattr(value, item.name, None), depth + 1)


@dataclass(frozen=True, slots=True)
class _Refusal:
    code: int
    detail: str


def decode_call(body: Any) -> ua.CallParameters | _Refusal:
    """A Call request's parameters (`body` positioned after its RequestHeader), decoded
    strictly, or why not."""
    size = len(body)
    try:
        params = struct_from_binary(ua.CallParameters, body.copy())
    except Exception as err:
        return _Refusal(ua.StatusCodes.BadDecodingError, f"the request does not decode ({err})")
    try:
        encoded = len(struct_to_binary(params))
    except Exception as err:  # asyncua decoded what it cannot encode: not a clean encoding
        return _Refusal(ua.StatusCodes.BadDecodingError, f"the request does not decode ({err})")
    if encoded != size:
        return _Refusal(
            ua.StatusCodes.BadDecodingError,
            f"{size - encoded} bytes of the request are not part of its structures "
            "(trailing bytes in an ExtensionObject or after the request)",
        )
    return params


def _fault(processor: Any, header: Any, seqhdr: Any, code: int) -> bool:
    response = ua.ServiceFault()
    response.ResponseHeader.ServiceResult = ua.StatusCode(code)
    processor.send_response(header.RequestHandle, seqhdr, response)
    return True


def _user_of(processor: Any) -> MesUser | None:
    session = getattr(processor, "session", None)
    mes = getattr(getattr(session, "user", None), "mes", None)
    return mes if isinstance(mes, MesUser) else None


def _who(processor: Any) -> str:
    user = _user_of(processor)
    name = getattr(processor, "name", None)
    peer = str(name[0]) if isinstance(name, tuple) and name else str(name or "unknown")
    if user is None:
        return f"a client at {peer} with no session"
    return f"{user.name} ({', '.join(sorted(r.value for r in user.roles))}) at {peer}"


class _Connections:
    """`iserver.asyncio_transports` as asyncua uses it (append, remove, iterate), passed on to
    the list it wraps, with `on_new` told of every transport appended."""

    def __init__(self, inner: Any, on_new: Callable[[Any], None]) -> None:
        self._inner = inner
        self._on_new = on_new

    def append(self, transport: Any) -> None:
        self._inner.append(transport)
        if transport.is_closing():
            return  # refused by a hook before this one
        try:
            self._on_new(transport)
        except Exception:
            log.exception("cannot gate the Calls of a new OPC UA connection; closing it")
            transport.close()

    def remove(self, transport: Any) -> None:
        self._inner.remove(transport)

    def __iter__(self) -> Iterator[Any]:
        return iter(list(self._inner))

    def __len__(self) -> int:
        return len(self._inner)


@dataclass
class _Lane:
    """One connection's Calls, run one after another."""

    last: asyncio.Task[Any] | None = None
    waiting: int = 0


class CallGate:
    """Installs on every connection of an asyncua server; `aclose` ends the Calls in flight."""

    def __init__(self) -> None:
        self._tasks: set[asyncio.Task[Any]] = set()
        self._closed = False

    def install_on(self, iserver: Any) -> None:
        """Gate every connection the server accepts from now on."""
        iserver.asyncio_transports = _Connections(iserver.asyncio_transports, self.install)

    def install(self, transport: Any) -> None:
        """Wrap one new connection's processor."""
        processor = getattr(transport.get_protocol(), "processor", None)
        original = getattr(processor, "process_message", None)
        if processor is None or original is None:
            raise RuntimeError("the connection has no processor (asyncua changed?)")
        processor.process_message = functools.partial(
            self._process, processor, original, _Lane(), transport
        )

    async def aclose(self) -> None:
        """Cancel the Calls still running or waiting; safe to call twice."""
        self._closed = True
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    async def _process(
        self, processor: Any, original: Any, lane: _Lane, transport: Any, seqhdr: Any, body: Any
    ) -> Any:
        try:
            peek = body.copy()
            if nodeid_from_binary(peek) != _CALL_REQUEST:
                return await original(seqhdr, body)
            header = struct_from_binary(ua.RequestHeader, peek)
        except Exception:
            return await original(seqhdr, body)  # asyncua answers a malformed request itself
        params = decode_call(peek)
        if isinstance(params, _Refusal):
            log.warning(
                "Call refused for %s: %s (%s)",
                _who(processor),
                params.detail,
                ua.StatusCode(params.code).name,
                extra={"service": "Call", "status": ua.StatusCode(params.code).name},
            )
            return _fault(processor, header, seqhdr, params.code)
        refused = self._refused_methods(processor, params)
        if refused:
            log.warning(
                "Call refused for %s: may not call %s (BadUserAccessDenied)",
                _who(processor),
                ", ".join(refused),
                extra={"service": "Call", "methods": refused, "status": "BadUserAccessDenied"},
            )
            return _fault(processor, header, seqhdr, ua.StatusCodes.BadUserAccessDenied)
        if lane.waiting >= LANE_MAX or self._closed:
            log.warning(
                "Call refused for %s: %d calls of this connection are still waiting "
                "(BadTooManyOperations)",
                _who(processor),
                lane.waiting,
                extra={"service": "Call", "status": "BadTooManyOperations"},
            )
            return _fault(processor, header, seqhdr, ua.StatusCodes.BadTooManyOperations)
        lane.waiting += 1
        task = asyncio.ensure_future(
            self._in_lane(lane, lane.last, original, transport, header, seqhdr, body)
        )
        lane.last = task
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return True

    async def _in_lane(
        self,
        lane: _Lane,
        before: asyncio.Task[Any] | None,
        original: Any,
        transport: Any,
        header: Any,
        seqhdr: Any,
        body: Any,
    ) -> None:
        try:
            if before is not None:
                await asyncio.wait([before])  # its outcome is its own; only the order is ours
            if transport.is_closing():
                return  # the client has gone: nobody would read the answer
            _TIMEOUT_HINT_MS.set(int(header.TimeoutHint or 0))
            try:
                keep_open = await original(seqhdr, body)
            except Exception:
                log.exception("serving a Call failed")
                return
            if keep_open is False:
                transport.close()
        finally:
            lane.waiting -= 1

    @staticmethod
    def _refused_methods(processor: Any, params: ua.CallParameters) -> list[str]:
        """The methods of `params` the session's permission ruleset refuses (empty when it has
        no ruleset or no user of ours: asyncua refuses those itself)."""
        session = getattr(processor, "session", None)
        rules = getattr(session, "rules", None)
        user = _user_of(processor)
        if rules is None or user is None:
            return []
        aspace = processor.iserver.aspace
        refused: list[str] = []
        for method in params.MethodsToCall or []:
            if not rules.may_call_node(user, method.MethodId):
                refused.append(_method_name(aspace, method.MethodId))
        return refused


def _method_name(aspace: Any, method_id: ua.NodeId) -> str:
    try:
        value = aspace.read_attribute_value(method_id, ua.AttributeIds.BrowseName)
        name = value.Value.Value
    except Exception:
        name = None
    if isinstance(name, ua.QualifiedName) and name.Name:
        return f"{name.Name} ({method_id.to_string()})"
    return str(method_id.to_string())
