"""Following a remote feed fails closed: a revoked, dead or hung issuer reads as not safe."""

from __future__ import annotations

import asyncio
from typing import Any

from cell import CapabilityRevoked, FakeClock, Feed, SafetyReason, SafetySnapshot
from cell._caps import FeedSubscription
from cell._mirror import keep_mirrored, unknown_safety
from tests.web.web_support import safe_snapshot


class _Issuer:
    """Stands in for the capability's far end: it can answer, hang, or be revoked."""

    def __init__(self) -> None:
        self.hang = False
        self.revoked = False
        self.subscriptions = 0

    async def _answer(self) -> None:
        if self.revoked:
            raise CapabilityRevoked("capability revoked: safetyState (test)")
        if self.hang:
            await asyncio.Event().wait()


class _Client:
    def __init__(self, issuer: _Issuer) -> None:
        self._issuer = issuer

    async def current(self) -> SafetySnapshot:
        await self._issuer._answer()
        return safe_snapshot()

    async def mirror_into(self, feed: Feed[SafetySnapshot]) -> FeedSubscription:
        await self._issuer._answer()
        self._issuer.subscriptions += 1
        await feed.publish(safe_snapshot(revision=self._issuer.subscriptions))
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


async def _mirror(
    issuer: _Issuer, grants: _Grants, clock: FakeClock, feed: Feed[SafetySnapshot]
) -> asyncio.Task[None]:
    task = asyncio.ensure_future(
        keep_mirrored(grants, "safetyState", lambda _: _Client(issuer), feed, unknown_safety, clock)  # type: ignore[arg-type]
    )
    await clock.advance(0)
    return task


async def test_a_hung_issuer_reads_as_unknown_within_the_answer_timeout() -> None:
    clock, issuer = FakeClock(), _Issuer()
    grants, feed = _Grants(issuer), Feed(unknown_safety())
    task = await _mirror(issuer, grants, clock, feed)
    assert feed.latest.ok
    issuer.hang = True
    await clock.advance(0.5)  # the next liveness call goes out and gets no answer
    assert feed.latest.ok
    await clock.advance(1.0)
    assert not feed.latest.ok
    assert feed.latest.reasons == (SafetyReason.LINK_DOWN,)
    issuer.hang = False
    await clock.advance(1.1)
    assert feed.latest.ok, "comes back by itself once the issuer answers again"
    assert grants.regrants == 0, "a slow issuer keeps its grant"
    task.cancel()


async def test_a_revoked_grant_reads_as_unknown_at_once_and_is_regranted() -> None:
    clock, issuer = FakeClock(), _Issuer()
    grants, feed = _Grants(issuer), Feed(unknown_safety())
    task = await _mirror(issuer, grants, clock, feed)
    assert feed.latest.ok
    issuer.revoked = True
    grants.issuer_back.clear()
    # The launcher's notice arrives before any liveness call is due: unknown at once.
    grants.revoked("safetyState").set()
    await _settle()
    assert not feed.latest.ok
    assert feed.latest.reasons == (SafetyReason.LINK_DOWN,)
    grants.issuer_back.set()
    await _settle()
    assert grants.regrants == 1
    assert feed.latest.ok
    task.cancel()
