"""A consumer's copy of the safety state fails closed: a copy older than the data-age limit, a
revoked, dead or hung issuer, or a push stream that died while the issuer still answers all
read as SAFETY UNKNOWN, and the copy comes back by itself."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

from cell import CapabilityRevoked, FakeClock, Feed, SafetyReason, SafetySnapshot
from cell._caps import FeedSubscription
from cell._mirror import SafetyMirror, keep_mirrored, unknown_safety
from tests.web.web_support import safe_snapshot

LIMIT_MS = 200


class _Issuer:
    """Stands in for the gateway: it pushes, answers, hangs, goes quiet or is revoked."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.hang = False
        self.revoked = False
        self.subscriptions = 0
        self.revision = 1
        self.target: SafetyMirror | None = None

    def snapshot(self) -> SafetySnapshot:
        """What the gateway stands behind now: safe, checked at this moment."""
        return dataclasses.replace(
            safe_snapshot(revision=self.revision), checked_at_mono_ns=self.clock.monotonic_ns()
        )

    async def _answer(self) -> None:
        if self.revoked:
            raise CapabilityRevoked("capability revoked: safetyState (test)")
        if self.hang:
            await asyncio.Event().wait()

    async def poll(self) -> None:
        """One gateway poll: the snapshot goes out again with a newer check time."""
        if self.target is not None and not self.hang and not self.revoked:
            await self.target.accept(self.snapshot())


class _Client:
    def __init__(self, issuer: _Issuer) -> None:
        self._issuer = issuer

    async def current(self) -> SafetySnapshot:
        await self._issuer._answer()
        return self._issuer.snapshot()

    async def mirror_into(self, target: SafetyMirror) -> FeedSubscription:
        await self._issuer._answer()
        self._issuer.subscriptions += 1
        self._issuer.target = target
        await target.accept(self._issuer.snapshot())  # the current snapshot first
        return FeedSubscription(None, None)


class _Grants:
    def __init__(self, issuer: _Issuer) -> None:
        self._issuer = issuer
        self._revoked = asyncio.Event()
        self.issuer_back = asyncio.Event()
        self.issuer_back.set()
        self.regrants = 0

    def raw(self, name: str) -> Any:
        return self._issuer

    def revoked(self, name: str) -> asyncio.Event:
        return self._revoked

    async def regrant(self, name: str) -> Any:
        await self.issuer_back.wait()  # the launcher answers once the issuer is up again
        self.regrants += 1
        self._issuer.revoked = False
        self._revoked.clear()
        return self._issuer


async def _settle() -> None:
    """Let every ready task run; no time passes."""
    for _ in range(20):
        await asyncio.sleep(0)


class _Rig:
    def __init__(self) -> None:
        self.clock = FakeClock(monotonic_ns=10**12)
        self.issuer = _Issuer(self.clock)
        self.grants = _Grants(self.issuer)
        self.feed: Feed[SafetySnapshot] = Feed(unknown_safety())
        self.mirror = SafetyMirror(self.feed, self.clock, LIMIT_MS)
        self.tasks: list[asyncio.Task[None]] = []

    async def start(self) -> None:
        self.tasks = [
            asyncio.ensure_future(self.mirror.watch()),
            asyncio.ensure_future(
                keep_mirrored(
                    self.grants,  # type: ignore[arg-type]
                    "safetyState",
                    lambda _: _Client(self.issuer),
                    self.mirror,
                    self.mirror.lose,
                    self.mirror.stalled,
                    self.clock,
                )
            ),
        ]
        await self.clock.advance(0)

    async def run_for(self, seconds: float, *, polling: bool = True) -> None:
        """Time passes in 20 ms polls; the gateway pushes after each one if `polling`."""
        for _ in range(round(seconds / 0.02)):
            await self.clock.advance(0.02)
            if polling:
                await self.issuer.poll()
            await _settle()

    def stop(self) -> None:
        for task in self.tasks:
            task.cancel()


async def test_a_copy_nobody_vouches_for_reads_as_unknown_at_the_age_limit_and_recovers() -> None:
    rig = _Rig()
    await rig.start()
    await rig.run_for(0.2)
    assert rig.feed.latest.ok
    await rig.run_for(0.18, polling=False)  # the gateway froze (SIGSTOP): no push, no answer
    assert rig.feed.latest.ok, "not before the limit"
    await rig.run_for(0.04, polling=False)
    snapshot = rig.feed.latest
    assert not snapshot.ok and snapshot.reasons == (SafetyReason.STREAM_LOST,)
    assert snapshot.detail == "nothing from gateways.plc for 200 ms"
    assert snapshot.age_ms >= 200 and not snapshot.link_up
    await rig.run_for(0.04)  # it thaws: the next push brings it back, nobody has to act
    assert rig.feed.latest.ok
    assert rig.issuer.subscriptions == 1 and rig.grants.regrants == 0
    rig.stop()


async def test_re_confirmations_refresh_the_copy_without_waking_its_followers() -> None:
    rig = _Rig()
    await rig.start()
    await rig.run_for(0.1)
    version = rig.feed.version
    await rig.run_for(1.0)
    assert rig.feed.version == version, "50 pushes of the same revision are no news"
    assert rig.feed.latest.checked_at_mono_ns == rig.clock.monotonic_ns()
    rig.issuer.revision = 2
    await rig.run_for(0.02)
    assert rig.feed.version == version + 1 and rig.feed.latest.revision == 2
    rig.stop()


async def test_a_push_stream_that_dies_while_the_issuer_answers_is_subscribed_again() -> None:
    rig = _Rig()
    await rig.start()
    await rig.run_for(0.1)
    rig.issuer.target = None  # the gateway's push task ended; `current()` still answers
    await rig.run_for(0.3)
    assert rig.feed.latest.reasons == (SafetyReason.STREAM_LOST,)
    await rig.run_for(1.2)  # the next liveness calls see fresh answers and no pushes
    assert rig.issuer.subscriptions == 2
    assert rig.feed.latest.ok, "back by itself on the new subscription"
    rig.stop()


async def test_a_hung_issuer_reads_as_unknown_and_keeps_its_grant() -> None:
    rig = _Rig()
    await rig.start()
    await rig.run_for(0.2)
    rig.issuer.hang = True
    await rig.run_for(0.24)
    assert rig.feed.latest.reasons == (SafetyReason.STREAM_LOST,)
    await rig.run_for(2.0)
    assert not rig.feed.latest.ok
    rig.issuer.hang = False
    await rig.run_for(1.2)
    assert rig.feed.latest.ok, "comes back by itself once the issuer answers again"
    assert rig.grants.regrants == 0, "a slow issuer keeps its grant"
    rig.stop()


async def test_a_revoked_grant_reads_as_unknown_at_once_and_is_regranted() -> None:
    rig = _Rig()
    await rig.start()
    await rig.run_for(0.1)
    assert rig.feed.latest.ok
    rig.issuer.revoked = True
    rig.grants.issuer_back.clear()
    # The launcher's notice arrives before the age limit: unknown at once.
    rig.grants.revoked("safetyState").set()
    await _settle()
    assert rig.feed.latest.reasons == (SafetyReason.STREAM_LOST,)
    assert "safetyState lost" in rig.feed.latest.detail
    rig.grants.issuer_back.set()
    await rig.run_for(0.04)
    assert rig.grants.regrants == 1
    assert rig.feed.latest.ok
    rig.stop()


async def test_a_push_that_arrives_too_late_proves_nothing() -> None:
    rig = _Rig()
    await rig.start()
    await rig.run_for(0.1)
    old = dataclasses.replace(
        rig.issuer.snapshot(), revision=5, checked_at_mono_ns=rig.clock.monotonic_ns() - 300 * 10**6
    )
    await rig.mirror.accept(old)
    assert rig.feed.latest.revision == 1, "a snapshot already older than the limit is ignored"
    rig.stop()
