"""Keep a local Feed in step with a remote one, across revocations and restarts, failing closed."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Coroutine
from typing import Any, Protocol, TypeVar

from cell._caps import CellStatusClient, FeedSubscription, SafetyStateClient
from cell._clock import Clock
from cell._errors import CapabilityError
from cell._feed import Feed
from cell._runtime import Grants
from cell._types import CellStatus, SafetySnapshot

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")
LIVENESS_PERIOD_S = 0.5
ANSWER_TIMEOUT_S = 1.0


class _Mirrorable(Protocol[T]):
    async def current(self) -> T: ...

    async def mirror_into(self, feed: Feed[T]) -> FeedSubscription: ...


async def keep_mirrored(
    grants: Grants,
    name: str,
    make_client: Callable[[Any], _Mirrorable[T]],
    feed: Feed[T],
    unknown: Callable[[], T],
    clock: Clock,
) -> None:
    """Mirror the capability `name` into `feed` forever.

    Pushes arrive on change. The launcher tells this service at once when the grant is revoked
    (its issuer died), and a liveness call every half second, answered within a second, catches
    an issuer that hangs. Either way the feed is set to `unknown()` (for safety: not ok) until a
    fresh grant works again.
    """
    cap = grants.raw(name)
    lost = False
    while True:
        subscription: FeedSubscription | None = None
        revoked = grants.revoked(name)
        try:
            client = make_client(cap)
            subscription = await _within(clock, ANSWER_TIMEOUT_S, client.mirror_into(feed))
            if lost:
                log.info("%s is back", name)
                lost = False
            while True:
                await _first_of(clock.sleep(LIVENESS_PERIOD_S), revoked.wait())
                await _within(clock, ANSWER_TIMEOUT_S, client.current())
        except (CapabilityError, TimeoutError) as err:
            cause = str(err) or f"no answer within {ANSWER_TIMEOUT_S} s"
            if not lost:
                log.warning("%s lost (%s); treating it as unknown until it is back", name, cause)
                lost = True
            await feed.publish(unknown())
            if subscription is not None:
                with contextlib.suppress(TimeoutError):
                    await _within(clock, ANSWER_TIMEOUT_S, subscription.cancel())
            if not revoked.is_set() and isinstance(err, TimeoutError):
                continue  # the grant still stands: the issuer is slow, not gone; ask again
            try:
                cap = await grants.regrant(name)
            except CapabilityError:
                await clock.sleep(LIVENESS_PERIOD_S)


async def _within(clock: Clock, seconds: float, call: Coroutine[Any, Any, R]) -> R:
    """Await `call`, but give up (TimeoutError) after `seconds` on the injected clock."""
    task = asyncio.ensure_future(call)
    timer = asyncio.ensure_future(clock.sleep(seconds))
    try:
        await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
    finally:
        timer.cancel()
    if not task.done():
        task.cancel()
        raise TimeoutError(f"no answer within {seconds} s")
    return task.result()


async def _first_of(*waits: Coroutine[Any, Any, Any]) -> None:
    tasks = [asyncio.ensure_future(w) for w in waits]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()


def unknown_safety() -> SafetySnapshot:
    """What a consumer believes when it cannot reach the safety state: not safe."""
    return SafetySnapshot.unknown(source="no safety state from gateways.plc")


async def mirror_safety(grants: Grants, feed: Feed[SafetySnapshot], clock: Clock) -> None:
    """Mirror the granted SafetyState into `feed`, failing closed."""
    await keep_mirrored(grants, "safetyState", SafetyStateClient, feed, unknown_safety, clock)


async def mirror_status(grants: Grants, feed: Feed[CellStatus], clock: Clock) -> None:
    """Mirror the granted CellStatus into `feed`."""
    await keep_mirrored(grants, "cellStatus", CellStatusClient, feed, CellStatus.unknown, clock)
