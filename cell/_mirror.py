"""Keep a local copy of a remote feed in step with it, across revocations and restarts, failing
closed.

Safety is aged on the consumer's own clock: the PLC gateway re-sends its snapshot after every
poll with a newer check time (CLOCK_MONOTONIC, one clock for the whole host), and a consumer
whose copy is older than the data-age limit reads it as SAFETY UNKNOWN (`STREAM_LOST`) until a
fresh one arrives, whatever the reason: a frozen gateway, a push stream that died while the
capability still answers, a revoked grant. A stream that stays silent while `current()`
answers is subscribed to again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from typing import Any, Protocol, TypeVar

from cell._alarmcaps import ActiveAlarms, AlarmViewClient
from cell._caps import CellStatusClient, FeedSubscription, SafetyStateClient
from cell._clock import Clock
from cell._errors import CapabilityError
from cell._feed import Feed
from cell._runtime import Grants
from cell._types import CellMode, CellStatus, SafetyReason, SafetySnapshot, StopCause
from cell._waits import first_of, within

log = logging.getLogger(__name__)

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)
R = TypeVar("R")
LIVENESS_PERIOD_S = 0.5
ANSWER_TIMEOUT_S = 1.0
DEFAULT_DATA_AGE_LIMIT_MS = 200
GATEWAY = "gateways.plc"


class _Mirrorable(Protocol[T_co]):
    async def current(self) -> T_co: ...

    async def mirror_into(self, target: Any) -> FeedSubscription: ...


def unknown_safety() -> SafetySnapshot:
    """What a consumer believes before it hears from the gateway: not safe, unknown."""
    return SafetySnapshot(
        revision=0,
        ok=False,
        reasons=(SafetyReason.STREAM_LOST,),
        stop_cause=StopCause.UNKNOWN,
        mode=CellMode.UNKNOWN,
        age_ms=0,
        source=f"no safety state from {GATEWAY}",
        taken_at_ns=0,
        event_counter=0,
        link_up=False,
        detail=f"nothing heard from {GATEWAY} yet",
    )


def stream_lost(last: SafetySnapshot, now_ns: int, why: str) -> SafetySnapshot:
    """The consumer's verdict once its copy of `last` can no longer be trusted: unknown."""
    return SafetySnapshot(
        revision=last.revision,
        ok=False,
        reasons=(SafetyReason.STREAM_LOST,),
        stop_cause=StopCause.UNKNOWN,
        mode=CellMode.UNKNOWN,
        age_ms=last.age_ms_at(now_ns),
        source=last.source,
        taken_at_ns=last.taken_at_ns,
        event_counter=last.event_counter,
        link_up=False,
        checked_at_mono_ns=last.checked_at_mono_ns,
        detail=why,
    )


class SafetyMirror:
    """A consumer's copy of the safety state: live while the gateway keeps standing behind it.

    `accept` takes every push (the sink calls it); a change is published to the feed, a mere
    re-confirmation only refreshes it, so followers wake on news, not on every poll. `watch`
    publishes STREAM_LOST the moment the newest check is older than the data-age limit.
    """

    def __init__(self, feed: Feed[SafetySnapshot], clock: Clock, data_age_limit_ms: int) -> None:
        if data_age_limit_ms <= 0:
            raise ValueError("the data-age limit must be positive")
        self._feed = feed
        self._clock = clock
        self._limit_ns = data_age_limit_ms * 1_000_000
        self._live = False
        self._became_live = asyncio.Event()
        self._lost_since_ns: int | None = clock.monotonic_ns()

    @property
    def feed(self) -> Feed[SafetySnapshot]:
        """The local copy, for the service's own logic."""
        return self._feed

    @property
    def live(self) -> bool:
        """Whether the copy is one the gateway stood behind within the data-age limit."""
        return self._live

    def lost_for_s(self) -> float:
        """How long the copy has not been live; 0 while it is."""
        if self._lost_since_ns is None:
            return 0.0
        return (self._clock.monotonic_ns() - self._lost_since_ns) / 1e9

    def _fresh(self, snapshot: SafetySnapshot, now_ns: int) -> bool:
        checked = snapshot.checked_at_mono_ns
        return checked > 0 and now_ns - checked <= self._limit_ns

    async def accept(self, snapshot: SafetySnapshot) -> None:
        """Take one pushed snapshot."""
        now_ns = self._clock.monotonic_ns()
        latest = self._feed.latest
        if self._live:
            if snapshot.revision < latest.revision:
                return  # overtaken by a newer one on the way: never let an older one win
            if not self._fresh(snapshot, now_ns):
                return  # arrived too late to prove anything; the watch decides
            if snapshot.revision == latest.revision:
                self._feed.refresh(snapshot)
                return
            await self._feed.publish(snapshot)
            return
        if self._fresh(snapshot, now_ns):
            self._live = True
            self._lost_since_ns = None
            self._became_live.set()
            await self._feed.publish(snapshot)
            log.info("safety state from %s is current again", GATEWAY)
        elif snapshot.checked_at_mono_ns == 0 and not snapshot.ok:
            # A gateway that has not polled yet says why it cannot say more; pass that on.
            await self._feed.publish(snapshot)

    async def lose(self, why: str) -> None:
        """The stream is gone (revoked, no answer): unknown at once, not at the age limit."""
        if self._live or SafetyReason.STREAM_LOST not in self._feed.latest.reasons:
            await self._go_stale(why)

    async def _go_stale(self, why: str) -> None:
        now_ns = self._clock.monotonic_ns()
        self._live = False
        self._became_live.clear()
        if self._lost_since_ns is None:
            self._lost_since_ns = now_ns
        await self._feed.publish(stream_lost(self._feed.latest, now_ns, why))

    async def watch(self) -> None:
        """Publish STREAM_LOST as soon as the copy outlives the data-age limit; for ever."""
        while True:
            if not self._live:
                await self._became_live.wait()
                continue
            latest = self._feed.latest
            now_ns = self._clock.monotonic_ns()
            deadline_ns = latest.checked_at_mono_ns + self._limit_ns
            if now_ns >= deadline_ns:
                silent_ms = (now_ns - latest.checked_at_mono_ns) // 1_000_000
                log.warning(
                    "no safety state from %s for %d ms (limit %d ms): treating it as unknown",
                    GATEWAY,
                    silent_ms,
                    self._limit_ns // 1_000_000,
                )
                await self._go_stale(f"nothing from {GATEWAY} for {silent_ms} ms")
                continue
            await self._clock.sleep((deadline_ns - now_ns) / 1e9)

    def stalled(self, answer: SafetySnapshot) -> bool:
        """Whether the push stream is dead although the gateway answers with fresh state."""
        return (
            not self._live
            and self.lost_for_s() >= LIVENESS_PERIOD_S
            and self._fresh(answer, self._clock.monotonic_ns())
        )


class _StatusStall:
    """A status stream is stalled when two liveness answers in a row are newer than the copy."""

    def __init__(self, feed: Feed[CellStatus]) -> None:
        self._feed = feed
        self._behind = 0

    def __call__(self, answer: CellStatus) -> bool:
        behind = answer.revision > self._feed.latest.revision > 0
        self._behind = self._behind + 1 if behind else 0
        return self._behind >= 2


async def keep_mirrored(
    grants: Grants,
    name: str,
    make_client: Callable[[Any], _Mirrorable[T]],
    target: Any,
    lose: Callable[[str], Awaitable[None]],
    stalled: Callable[[T], bool],
    clock: Clock,
) -> None:
    """Mirror the capability `name` into `target` for ever.

    Pushes arrive on the issuer's schedule. The launcher tells this service at once when the
    grant is revoked (its issuer died), and a liveness call every half second, answered within
    a second, catches an issuer that hangs; either way `lose` marks the copy unknown until a
    fresh grant works again. An issuer that answers while its pushes have stopped (`stalled`)
    is subscribed to again.
    """
    cap = grants.raw(name)
    lost = False
    while True:
        subscription: FeedSubscription | None = None
        revoked = grants.revoked(name)
        try:
            client = make_client(cap)
            subscription = await within(clock, ANSWER_TIMEOUT_S, client.mirror_into(target))
            if lost:
                log.info("%s is back", name)
                lost = False
            while True:
                await first_of(clock.sleep(LIVENESS_PERIOD_S), revoked.wait())
                answer = await within(clock, ANSWER_TIMEOUT_S, client.current())
                if stalled(answer):
                    log.warning("%s answers but sends nothing; subscribing again", name)
                    break
        except (CapabilityError, TimeoutError) as err:
            cause = str(err) or f"no answer within {ANSWER_TIMEOUT_S} s"
            if not lost:
                log.warning("%s lost (%s); treating it as unknown until it is back", name, cause)
                lost = True
            await lose(f"{name} lost: {cause}")
            await _cancel(clock, subscription)
            if not revoked.is_set() and isinstance(err, TimeoutError):
                continue  # the grant still stands: the issuer is slow, not gone; ask again
            try:
                cap = await grants.regrant(name)
            except CapabilityError:
                await clock.sleep(LIVENESS_PERIOD_S)
            continue
        await _cancel(clock, subscription)


async def _cancel(clock: Clock, subscription: FeedSubscription | None) -> None:
    if subscription is not None:
        with contextlib.suppress(TimeoutError):
            await within(clock, ANSWER_TIMEOUT_S, subscription.cancel())


async def mirror_safety(
    grants: Grants,
    feed: Feed[SafetySnapshot],
    clock: Clock,
    data_age_limit_ms: int = DEFAULT_DATA_AGE_LIMIT_MS,
) -> None:
    """Mirror the granted SafetyState into `feed`, aged against `data_age_limit_ms`."""
    mirror = SafetyMirror(feed, clock, data_age_limit_ms)
    async with asyncio.TaskGroup() as group:
        group.create_task(mirror.watch())
        group.create_task(
            keep_mirrored(
                grants, "safetyState", SafetyStateClient, mirror, mirror.lose, mirror.stalled, clock
            )
        )


async def mirror_status(grants: Grants, feed: Feed[CellStatus], clock: Clock) -> None:
    """Mirror the granted CellStatus into `feed`."""

    async def lose(_why: str) -> None:
        await feed.publish(CellStatus.unknown())

    await keep_mirrored(
        grants, "cellStatus", CellStatusClient, feed, lose, _StatusStall(feed), clock
    )


class _AlarmListClient:
    """The alarm view as `keep_mirrored` follows it: `current()` is the active list."""

    def __init__(self, cap: Any) -> None:
        self._client = AlarmViewClient(cap)

    async def current(self) -> ActiveAlarms:
        return tuple(await self._client.active())

    async def mirror_into(self, target: Feed[ActiveAlarms | None]) -> FeedSubscription:
        return await self._client.mirror_into(target)  # type: ignore[arg-type]


class _AlarmStall:
    """An alarm stream is stalled when two liveness answers in a row differ from the copy."""

    def __init__(self, feed: Feed[ActiveAlarms | None]) -> None:
        self._feed = feed
        self._behind = 0

    def __call__(self, answer: ActiveAlarms) -> bool:
        behind = self._feed.latest is not None and answer != self._feed.latest
        self._behind = self._behind + 1 if behind else 0
        return self._behind >= 2


async def mirror_alarms(grants: Grants, feed: Feed[ActiveAlarms | None], clock: Clock) -> None:
    """Mirror the granted AlarmView's active list into `feed`; None while it is unknown."""

    async def lose(_why: str) -> None:
        if feed.latest is not None:
            await feed.publish(None)

    await keep_mirrored(grants, "alarmView", _AlarmListClient, feed, lose, _AlarmStall(feed), clock)
