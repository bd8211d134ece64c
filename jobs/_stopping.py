"""The cell's Stop as the sequencer sends it: at once, never waiting long to hear how it went,
and never taking the sequencer down when it fails."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine
from typing import Any

from cell import Actor, CapabilityError, Clock, CommandResult
from jobs._ports import StopPort

log = logging.getLogger(__name__)

STOP_WAIT_S = 1.0  # how long a Stop or Abort caller waits to hear the Stop's outcome

Spawn = Callable[[Coroutine[Any, Any, str]], "asyncio.Task[str]"]


def describe(result: CommandResult) -> str:
    """A command result in words, for the history and the log."""
    if result.accepted:
        return "accepted"
    return f"{result.outcome.value}: {result.detail}" if result.detail else result.outcome.value


def relayed(actor: Actor) -> Actor:
    """The person behind a request, as the jobs service relays it to the cell."""
    return Actor(service="jobs", person=actor.person, terminal=actor.terminal)


class CellStop:
    """Sends the cell's Stop; the send runs in the sequencer's task group, so it is never lost
    to a caller that stops waiting."""

    def __init__(self, stop: StopPort, clock: Clock, spawn: Spawn) -> None:
        self._stop = stop
        self._clock = clock
        self._spawn = spawn
        self.sent = 0

    async def __call__(self, actor: Actor, reason: str) -> str:
        """Send the cell's Stop now; wait at most STOP_WAIT_S to hear how it went."""
        self.sent += 1
        sending = self._spawn(self._send(actor, reason))
        timer = asyncio.ensure_future(self._clock.sleep(STOP_WAIT_S))
        try:
            await asyncio.wait({sending, timer}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if not sending.done():
            return f"sent, no answer within {STOP_WAIT_S:g} s"
        return sending.result()

    async def _send(self, actor: Actor, reason: str) -> str:
        try:
            result = await self._stop.stop(actor, reason[:200])
        except CapabilityError as err:
            log.error("cell stop not delivered (%s): %s", reason, err)
            return f"not delivered: {err}"
        except Exception as err:  # a stop task must never take the sequencer down with it
            log.exception("cell stop failed (%s)", reason)
            return f"failed: {err}"
        if not result.accepted:
            log.error("cell stop refused (%s): %s", reason, describe(result))
        return describe(result)
