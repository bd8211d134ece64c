"""The approval service's leases: the live ones, each watched by a task of the service, and the
recently ended ones, kept a while for their holders to read how they ended."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any, Protocol

from cell.approval._leases import CycleLease


class TaskSpawner(Protocol):
    """Anything that starts tasks it owns (the approval service's TaskGroup)."""

    def create_task(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        """Start a task."""
        ...


class LeaseRegistry:
    """The leases of this service: live ones, and recently ended ones for their holders."""

    def __init__(self, spawn: TaskSpawner, keep_ended: int = 100) -> None:
        self._spawn = spawn
        self._by_id: dict[str, CycleLease] = {}
        self._keep_ended = keep_ended

    def add(self, lease: CycleLease) -> None:
        """Track a new lease and start its watcher."""
        self._by_id[lease.lease_id] = lease
        self._spawn.create_task(lease.watch())
        ended = [lease for lease in self._by_id.values() if not lease.alive]
        for old in ended[: max(0, len(ended) - self._keep_ended)]:
            del self._by_id[old.lease_id]

    def get(self, lease_id: str) -> CycleLease | None:
        """A lease by id."""
        return self._by_id.get(lease_id)

    def for_approval(self, approval_id: str) -> CycleLease | None:
        """The lease minted for an approval."""
        for lease in self._by_id.values():
            if lease.approval_id == approval_id:
                return lease
        return None

    def live(self) -> list[CycleLease]:
        """The leases in force."""
        return [lease for lease in self._by_id.values() if lease.alive]

    def covers_motion(self) -> bool:
        """Whether some lease's run is under way (or still winding down)."""
        return any(lease.covers_motion for lease in self._by_id.values())

    async def shut_down(self) -> None:
        """End every live lease (the service is stopping), stopping their cycles."""
        await asyncio.gather(*(lease.shut_down() for lease in self.live()))
