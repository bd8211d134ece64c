"""The console's live topics: the combined status, followed from the feeds, and the lists
(approvals, jobs, leases, alarms, the control seat) published by their watchers. Followed once
per process, read by every event stream."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar

from cell._feed import Feed
from cell._jobtypes import JobStatus
from cell._types import CellStatus, SafetySnapshot
from web._models import ConfinementOut, StatusOut, status_from

T = TypeVar("T")


STATUS_TOPIC = "status"


@dataclass(frozen=True, slots=True)
class HubStatistics:
    """What the hub is doing, for diagnostics."""

    version: int
    streams_open: int
    serving: bool


class StatusHub:
    """Follows the safety, cell and job feeds and keeps the latest combined status, coalesced.

    Streams never queue values: they wait for the version to move and then read the newest
    status, so a slow browser sees fewer events, never stale ones.
    """

    def __init__(
        self,
        safety: Feed[SafetySnapshot],
        cell: Feed[CellStatus],
        job: Feed[JobStatus | None] | None = None,
    ) -> None:
        self._safety = safety
        self._cell = cell
        self._job: Feed[JobStatus | None] = Feed(None) if job is None else job
        # Set once at start (`web._confinement.give_confinement`); part of every status.
        self.confinement: ConfinementOut | None = None
        self._status = self._combined()
        self._status_json = self._status.model_dump_json()
        self._version = 0
        # Topic name -> (the version at which it last changed, its JSON).
        self._topics: dict[str, tuple[int, str]] = {STATUS_TOPIC: (0, self._status_json)}
        self._changed = asyncio.Event()
        self._running = False
        self._closed = False
        self._stop = asyncio.Event()
        self._streams_open = 0

    @property
    def status_json(self) -> str:
        """The newest combined status as JSON, serialised once for every stream."""
        return self._status_json

    @property
    def version(self) -> int:
        """Moves whenever any topic changes."""
        return self._version

    @property
    def streams_open(self) -> int:
        """How many event streams are reading the hub now (watchers idle while it is zero)."""
        return self._streams_open

    def publish(self, topic: str, payload_json: str) -> None:
        """Set a topic's JSON; streams send it when it differs from what they last sent."""
        current = self._topics.get(topic)
        if current is not None and current[1] == payload_json:
            return
        self._version += 1
        self._topics[topic] = (self._version, payload_json)
        self._wake()

    def changed_since(self, seen: int) -> list[tuple[str, str]]:
        """(topic, JSON) of every topic that changed after version `seen`, status first."""
        return [
            (topic, payload) for topic, (version, payload) in self._topics.items() if version > seen
        ]

    @property
    def serving(self) -> bool:
        """True while `run` follows the feeds and `close` has not been called."""
        return self._running and not self._closed

    @property
    def closed(self) -> bool:
        """True once the console is shutting down; streams end when they see it."""
        return self._closed

    def statistics(self) -> HubStatistics:
        """How many statuses have been seen and how many streams are open."""
        return HubStatistics(self._version, self._streams_open, self.serving)

    @contextmanager
    def stream(self) -> Iterator[None]:
        """Count an event stream as open for as long as the block runs."""
        self._streams_open += 1
        try:
            yield
        finally:
            self._streams_open -= 1

    async def run(self) -> None:
        """Follow the feeds until `close` is called."""
        self._closed = False
        self._stop.clear()
        self._running = True
        try:
            async with asyncio.TaskGroup() as tasks:
                followers = [
                    tasks.create_task(self._follow(self._safety)),
                    tasks.create_task(self._follow(self._cell)),
                    tasks.create_task(self._follow(self._job)),
                ]
                await self._stop.wait()
                for follower in followers:
                    follower.cancel()
        finally:
            self._running = False

    def close(self) -> None:
        """End every open stream and stop following; safe to call twice."""
        self._closed = True
        self._stop.set()
        self._wake()

    async def wait_newer(self, seen: int, timeout_s: float) -> bool:
        """Wait until the version differs from `seen` or the hub closes; False on timeout."""
        try:
            async with asyncio.timeout(timeout_s):
                while self._version == seen and not self._closed:
                    await self._changed.wait()
        except TimeoutError:
            return False
        return True

    async def _follow(self, feed: Feed[T]) -> None:
        async for _ in feed.follow():
            self._refresh()

    def _combined(self) -> StatusOut:
        return status_from(
            self._safety.latest,
            self._cell.latest,
            self._job.latest,
            confinement=self.confinement,
        )

    def _refresh(self) -> None:
        status = self._combined()
        if status == self._status:
            return
        self._status = status
        self._status_json = status.model_dump_json()
        self.publish(STATUS_TOPIC, self._status_json)

    def _wake(self) -> None:
        # A fresh Event per change: waiters hold the old one, which stays set for them.
        changed, self._changed = self._changed, asyncio.Event()
        changed.set()
