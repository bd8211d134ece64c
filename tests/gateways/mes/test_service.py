"""The MES gateway's job subscription over a fresh grant: it has ended once that grant is
revoked, or once a regrant has already replaced the client it was made through."""

from __future__ import annotations

import asyncio
import types
from typing import Any

from gateways.mes import _service


class _Subscription:
    def __init__(self) -> None:
        self.cancels = 0

    async def cancel(self) -> None:
        self.cancels += 1


class _Client:
    def __init__(self) -> None:
        self.subscription = _Subscription()
        self.on_change: Any = None

    async def subscribe(self, on_change: Any) -> _Subscription:
        self.on_change = on_change
        return self.subscription


def _jobs(revoked: asyncio.Event) -> tuple[Any, Any]:
    grant = types.SimpleNamespace(client=_Client())
    return grant, _service._Jobs(grant, types.SimpleNamespace(), revoked)  # type: ignore[arg-type]


async def _nothing(job: Any) -> None:
    return None


async def test_a_subscription_ends_when_its_grant_is_revoked() -> None:
    revoked = asyncio.Event()
    grant, jobs = _jobs(revoked)
    subscription = await jobs.subscribe(_nothing)
    assert grant.client.on_change is _nothing
    ending = asyncio.ensure_future(subscription.ended())
    await asyncio.sleep(0)
    assert not ending.done()
    revoked.set()
    await asyncio.wait_for(ending, 1)
    await subscription.cancel()
    assert grant.client.subscription.cancels == 1


async def test_a_subscription_whose_client_was_already_replaced_has_ended() -> None:
    # Revoked and granted again before anyone waited: the event is clear, the client new.
    grant, jobs = _jobs(asyncio.Event())
    subscription = await jobs.subscribe(_nothing)
    grant.client = _Client()
    await asyncio.wait_for(subscription.ended(), 1)
