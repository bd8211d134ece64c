"""A consumer's copy of the drive board, aged on its own clock as safety is: fail closed.

The CANopen gateway re-sends its board four times within the data-age limit (`push_period_s`)
with a newer check time; a copy older than the limit, a revoked grant or a gateway that does not
answer reads as a board on which every drive is unknown (not present, no heartbeat), so nothing
that needs a drive goes on.
"""

from __future__ import annotations

import asyncio
import logging

from cell._clock import Clock
from cell._drivecaps import DriveStatusClient
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._mirror import LIVENESS_PERIOD_S, keep_mirrored
from cell._runtime import Grants

log = logging.getLogger(__name__)

GATEWAY = "gateways.canopen"
DEFAULT_DRIVE_AGE_LIMIT_MS = 500


class DriveMirror:
    """A consumer's copy of the drive board: live while the gateway keeps standing behind it."""

    def __init__(self, feed: Feed[DriveBoard], clock: Clock, data_age_limit_ms: int) -> None:
        if data_age_limit_ms <= 0:
            raise ValueError("the data-age limit must be positive")
        self._feed = feed
        self._clock = clock
        self._limit_ns = data_age_limit_ms * 1_000_000
        self._live = False
        self._became_live = asyncio.Event()
        self._lost_since_ns: int | None = clock.monotonic_ns()

    @property
    def live(self) -> bool:
        """Whether the copy is one the gateway stood behind within the data-age limit."""
        return self._live

    def _fresh(self, board: DriveBoard, now_ns: int) -> bool:
        checked = board.checked_at_mono_ns
        return checked > 0 and now_ns - checked <= self._limit_ns

    async def accept(self, board: DriveBoard) -> None:
        """Take one pushed board."""
        now_ns = self._clock.monotonic_ns()
        latest = self._feed.latest
        if not self._fresh(board, now_ns):
            return  # too late to prove anything; the watch decides
        if self._live:
            if board.revision < latest.revision:
                return  # overtaken on the way: an older one never wins
            if board.revision == latest.revision:
                self._feed.refresh(board)
                return
            await self._feed.publish(board)
            return
        self._live = True
        self._lost_since_ns = None
        self._became_live.set()
        await self._feed.publish(board)
        log.info("drive state from %s is current again", GATEWAY)

    async def lose(self, why: str) -> None:
        """The stream is gone (revoked, no answer): unknown at once."""
        if self._live or self._feed.latest.bus_up:
            await self._go_stale(why)

    async def _go_stale(self, why: str) -> None:
        self._live = False
        self._became_live.clear()
        if self._lost_since_ns is None:
            self._lost_since_ns = self._clock.monotonic_ns()
        await self._feed.publish(self._feed.latest.lost(why))

    async def watch(self) -> None:
        """Publish an unknown board as soon as the copy outlives the data-age limit; for ever."""
        while True:
            if not self._live:
                await self._became_live.wait()
                continue
            latest = self._feed.latest
            now_ns = self._clock.monotonic_ns()
            deadline_ns = latest.checked_at_mono_ns + self._limit_ns
            if now_ns >= deadline_ns:
                silent_ms = latest.silent_ms_at(now_ns)
                log.warning(
                    "no drive state from %s for %d ms (limit %d ms): treating the drives as "
                    "unknown",
                    GATEWAY,
                    silent_ms,
                    self._limit_ns // 1_000_000,
                )
                await self._go_stale(f"nothing from {GATEWAY} for {silent_ms} ms")
                continue
            await self._clock.sleep((deadline_ns - now_ns) / 1e9)

    def stalled(self, answer: DriveBoard) -> bool:
        """Whether the push stream is dead although the gateway answers with a fresh board."""
        if self._live or self._lost_since_ns is None:
            return False
        lost_s = (self._clock.monotonic_ns() - self._lost_since_ns) / 1e9
        return lost_s >= LIVENESS_PERIOD_S and self._fresh(answer, self._clock.monotonic_ns())


async def mirror_drives(
    grants: Grants,
    feed: Feed[DriveBoard],
    clock: Clock,
    data_age_limit_ms: int = DEFAULT_DRIVE_AGE_LIMIT_MS,
) -> None:
    """Mirror the granted DriveStatus into `feed`, aged against `data_age_limit_ms`, for ever.

    Start `feed` at `DriveBoard.unknown(...)` of the configured nodes (`cell.drive_nodes`)."""
    mirror = DriveMirror(feed, clock, data_age_limit_ms)
    async with asyncio.TaskGroup() as group:
        group.create_task(mirror.watch())
        group.create_task(
            keep_mirrored(
                grants, "driveStatus", DriveStatusClient, mirror, mirror.lose, mirror.stalled, clock
            )
        )
