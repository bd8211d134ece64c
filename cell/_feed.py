"""A latest-value feed: one producer publishes, any number of readers follow the changes."""

from __future__ import annotations

import asyncio
import functools
from collections.abc import AsyncIterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Feed(Generic[T]):
    """Holds the latest value and wakes every follower on change.

    Followers that fall behind see only the newest value (values are snapshots, so the newest
    one carries the truth); nothing queues up without bound.
    """

    def __init__(self, initial: T) -> None:
        self._value = initial
        self._version = 0
        self._changed = asyncio.Condition()

    @property
    def latest(self) -> T:
        """The newest value published."""
        return self._value

    @property
    def version(self) -> int:
        """How many values have been published."""
        return self._version

    async def publish(self, value: T) -> None:
        """Replace the value and wake the followers."""
        async with self._changed:
            self._value = value
            self._version += 1
            self._changed.notify_all()

    def refresh(self, value: T) -> None:
        """Replace the value without waking the followers: the same news, newly confirmed (a
        later check time on an unchanged snapshot), so readers of `latest` see the newest."""
        self._value = value

    def _changed_since(self, version: int) -> bool:
        return self._version != version

    async def follow(self) -> AsyncIterator[T]:
        """Yield the current value, then each newer one; ends only when the caller stops."""
        seen = self._version
        yield self._value
        while True:
            async with self._changed:
                await self._changed.wait_for(functools.partial(self._changed_since, seen))
                seen = self._version
                value = self._value
            yield value
