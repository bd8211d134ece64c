"""Errors of the capability layer: what a caller sees when a capability stops working."""

from __future__ import annotations

import functools
from collections.abc import Callable, Coroutine
from typing import Any, ParamSpec, TypeVar

import capnp

REVOKED_MARKER = "capability revoked"

P = ParamSpec("P")
R = TypeVar("R")


class CapabilityError(Exception):
    """A call through a capability did not reach a working service."""


class CapabilityRevoked(CapabilityError):
    """The capability was revoked (its service died or its grant was cut); get a fresh one."""


class ServiceUnavailable(CapabilityError):
    """The connection to the service is gone."""


class RemoteFailure(CapabilityError):
    """The service failed while handling the call."""


def _last_line(text: str) -> str:
    # pycapnp puts the remote Python traceback into the message; people need its last line.
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    for line in reversed(lines):
        if not line.startswith("stack:"):
            return line
    return text.strip()


def translate_rpc_error(err: Exception) -> CapabilityError:
    """Map a pycapnp exception onto the capability error hierarchy."""
    text = str(err)
    if REVOKED_MARKER in text:
        start = text.index(REVOKED_MARKER)
        return CapabilityRevoked(_last_line(text[start:]))
    try:
        kind = getattr(err, "type", None)
    except Exception:  # pycapnp's type lookup itself can fail on unknown codes
        kind = None
    if kind == "DISCONNECTED" or ": disconnected:" in text:
        return ServiceUnavailable("the service's connection is gone: " + _last_line(text))
    return RemoteFailure(_last_line(text))


def rpc_call(func: Callable[P, Coroutine[Any, Any, R]]) -> Callable[P, Coroutine[Any, Any, R]]:
    """Decorate a client facade method so pycapnp errors surface as CapabilityError."""

    @functools.wraps(func)
    async def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return await func(*args, **kwargs)
        except capnp.KjException as err:
            raise translate_rpc_error(err) from err

    return wrapper
