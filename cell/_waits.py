"""Bounded waits on an injected clock: what every service uses so no call can hang it.

`within` is a timeout measured on the service's Clock (so tests move time instead of waiting);
`first_of` waits for whichever of several waits ends first. Both cancel what they no longer need.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable
from typing import Any, TypeVar

from cell._clock import Clock

T = TypeVar("T")


async def within(clock: Clock, seconds: float, work: Awaitable[T]) -> T:
    """`work`'s answer, or TimeoutError (the work cancelled) after `seconds` on `clock`."""
    task = asyncio.ensure_future(work)
    timer = asyncio.ensure_future(clock.sleep(seconds))
    try:
        await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
    finally:
        timer.cancel()
    if not task.done():
        # Not awaited: a call that swallows its cancellation (Python 3.11's wait_for can) must
        # not hold the caller past its bound. What it ends with is collected, never raised.
        task.cancel()
        task.add_done_callback(_collect)
        raise TimeoutError(f"no answer within {seconds:g} s")
    return task.result()


def _collect(task: asyncio.Future[Any]) -> None:
    if not task.cancelled():
        with contextlib.suppress(Exception):
            task.exception()


async def first_of(*waits: Awaitable[Any]) -> Any:
    """The result of whichever of `waits` finishes first; the others are cancelled."""
    tasks = [asyncio.ensure_future(w) for w in waits]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
    return next(iter(done)).result()
