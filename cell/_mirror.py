"""Keep a local Feed in step with a remote one, across revocations and restarts, failing closed."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from cell._caps import CellStatusClient, FeedSubscription, SafetyStateClient
from cell._clock import Clock
from cell._errors import CapabilityError
from cell._feed import Feed
from cell._runtime import Grants
from cell._types import CellStatus, SafetySnapshot

log = logging.getLogger(__name__)

T = TypeVar("T")
LIVENESS_PERIOD_S = 0.5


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

    Pushes arrive on change; a liveness call every half second notices a dead issuer, at which
    point the feed is set to `unknown()` (for safety: not ok) until a fresh grant works again.
    """
    cap = grants.raw(name)
    lost = False
    while True:
        subscription: FeedSubscription | None = None
        try:
            client = make_client(cap)
            subscription = await client.mirror_into(feed)
            if lost:
                log.info("%s is back", name)
                lost = False
            while True:
                await clock.sleep(LIVENESS_PERIOD_S)
                await client.current()
        except CapabilityError as err:
            if not lost:
                log.warning("%s lost (%s); treating it as unknown until it is back", name, err)
                lost = True
            await feed.publish(unknown())
            if subscription is not None:
                await subscription.cancel()
            try:
                cap = await grants.regrant(name)
            except CapabilityError:
                await clock.sleep(LIVENESS_PERIOD_S)


def unknown_safety() -> SafetySnapshot:
    """What a consumer believes when it cannot reach the safety state: not safe."""
    return SafetySnapshot.unknown(source="no safety state from gateways.plc")


async def mirror_safety(grants: Grants, feed: Feed[SafetySnapshot], clock: Clock) -> None:
    """Mirror the granted SafetyState into `feed`, failing closed."""
    await keep_mirrored(grants, "safetyState", SafetyStateClient, feed, unknown_safety, clock)


async def mirror_status(grants: Grants, feed: Feed[CellStatus], clock: Clock) -> None:
    """Mirror the granted CellStatus into `feed`."""
    await keep_mirrored(grants, "cellStatus", CellStatusClient, feed, CellStatus.unknown, clock)
