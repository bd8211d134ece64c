"""The job book's followers: each gets every later change in order, or is cut off.

A follower that falls more than FOLLOWER_BACKLOG changes behind is cut off rather than held in
memory without end: it learns so as `FollowerTooSlow` and lists the jobs again.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import AsyncIterator

from cell._jobtypes import JobStatus

FOLLOWER_BACKLOG = 1000  # changes a follower may lag behind before it is cut off


class FollowerTooSlow(Exception):
    """A follower fell more than FOLLOWER_BACKLOG changes behind and was cut off."""


class _Follower:
    def __init__(self) -> None:
        self.items: collections.deque[JobStatus] = collections.deque()
        self.cut = False
        self.ready = asyncio.Event()

    def offer(self, status: JobStatus) -> None:
        if self.cut:
            return
        if len(self.items) >= FOLLOWER_BACKLOG:
            self.cut = True
            self.items.clear()
        else:
            self.items.append(status)
        self.ready.set()


class Followers:
    """The followers of one job book."""

    def __init__(self) -> None:
        self._followers: set[_Follower] = set()

    def __len__(self) -> int:
        return len(self._followers)

    async def follow(self) -> AsyncIterator[JobStatus]:
        """Every later change in order; raises FollowerTooSlow when the follower lags too far."""
        follower = _Follower()
        self._followers.add(follower)
        try:
            while True:
                while not follower.items and not follower.cut:
                    follower.ready.clear()
                    await follower.ready.wait()
                if follower.cut:
                    raise FollowerTooSlow(
                        f"more than {FOLLOWER_BACKLOG} job changes behind; list again"
                    )
                yield follower.items.popleft()
        finally:
            self._followers.discard(follower)

    def offer(self, status: JobStatus) -> None:
        """Hand a change to every follower."""
        for follower in list(self._followers):
            follower.offer(status)
