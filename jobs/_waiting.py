"""Waiting, for the sequencer, on the injected clock: calls bounded in time, calls given up as
soon as the job no longer wants them, and sleeps that any change cuts short."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from cell import Clock
from cell._waits import within

T = TypeVar("T")


class Abandoned:
    """The job no longer wanted what was being waited for."""


ABANDONED = Abandoned()


class Waits:
    """Waits on `clock`; `wake` is set by every change the sequencer reacts to."""

    def __init__(self, clock: Clock, wake: asyncio.Event) -> None:
        self._clock = clock
        self._wake = wake

    async def bounded(self, call: Awaitable[T], seconds: float) -> T:
        """Await `call`, giving up with TimeoutError after `seconds` on the injected clock."""
        return await within(self._clock, seconds, call)

    async def while_wanted(self, wanted: Callable[[], bool], call: Awaitable[T]) -> T | Abandoned:
        """Await `call` for as long as `wanted()` holds; re-checked on every change."""
        task = asyncio.ensure_future(call)
        try:
            while True:
                self._wake.clear()
                if task.done():
                    return task.result()
                if not wanted():
                    return ABANDONED
                waiter = asyncio.ensure_future(self._wake.wait())
                try:
                    await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
        finally:
            if not task.done():
                task.cancel()

    async def until_change(self, timeout_s: float | None = None) -> None:
        """Wait for any change (job, safety, status, lease, count), or for `timeout_s`."""
        if self._wake.is_set():
            return
        waits: list[asyncio.Future[Any]] = [asyncio.ensure_future(self._wake.wait())]
        if timeout_s is not None:
            waits.append(asyncio.ensure_future(self._clock.sleep(max(0.0, timeout_s))))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for waiting in waits:
                waiting.cancel()
