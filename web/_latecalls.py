"""Calls the console answers without waiting for to the end: a person's answer may wait only so
long for another service, but the call itself is not withdrawn when that time is up.

`LateCalls.answer_within` gives a call its bound on the console's clock; a call that outlives it
goes on in the background for up to `late_s` more, its outcome logged once, and is cancelled when
the console stops (`aclose`). The MES gateway does the same for its OPC UA methods.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable
from typing import TypeVar

from cell._clock import Clock

log = logging.getLogger(__name__)

T = TypeVar("T")

# Long enough for a service that was frozen or restarting to answer after all; short enough that
# calls piling up behind a dead one end by themselves.
LATE_S = 30.0


class LateCalls:
    """Owns the calls that outlived the answer they were bounded for, until each ends."""

    def __init__(self, clock: Clock, late_s: float = LATE_S) -> None:
        if late_s <= 0:
            raise ValueError(f"late_s must be positive, got {late_s}")
        self._clock = clock
        self._late_s = late_s
        self._watchers: set[asyncio.Task[None]] = set()
        self._closed = False

    @property
    def pending(self) -> int:
        """How many calls are still going on in the background."""
        return len(self._watchers)

    async def answer_within(self, what: str, call: Awaitable[T], wait_s: float) -> T:
        """The call's answer (or its exception) if it comes within `wait_s` on the console's
        clock; else `TimeoutError`, and the call goes on in the background."""
        task = asyncio.ensure_future(call)
        timer = asyncio.ensure_future(self._clock.sleep(wait_s))
        try:
            await asyncio.wait((task, timer), return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            # The request went away (a browser closed mid-call): the call itself goes on.
            self._keep(what, task)
            raise
        finally:
            timer.cancel()
        if task.done():
            return task.result()
        self._keep(what, task)
        raise TimeoutError(f"{what}: no answer within {wait_s:g} s")

    def _keep(self, what: str, task: asyncio.Future[T]) -> None:
        if task.done():
            _outcome(what, task)
            return
        if self._closed:
            task.cancel()
            return
        watcher = asyncio.ensure_future(self._see_out(what, task))
        self._watchers.add(watcher)
        watcher.add_done_callback(self._watchers.discard)

    async def _see_out(self, what: str, task: asyncio.Future[T]) -> None:
        timer = asyncio.ensure_future(self._clock.sleep(self._late_s))
        try:
            await asyncio.wait((task, timer), return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
            if not task.done():
                task.cancel()  # given up, or the console stops
        if not task.done():
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            log.warning("%s: given up after %.0f s without an answer", what, self._late_s)
            return
        _outcome(what, task)

    async def aclose(self) -> None:
        """Cancel every call still going on and wait for them to end; safe to call twice."""
        self._closed = True
        watchers = list(self._watchers)
        for watcher in watchers:
            watcher.cancel()
        await asyncio.gather(*watchers, return_exceptions=True)


def _outcome(what: str, task: asyncio.Future[T]) -> None:
    """Log how a late call ended (retrieving its exception, so asyncio does not complain)."""
    if task.cancelled():
        log.warning("%s: cancelled before it was answered", what)
    elif (error := task.exception()) is not None:
        log.warning("%s: failed late: %s", what, error)
    else:
        log.info("%s: answered late: %s", what, task.result())
