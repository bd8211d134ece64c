"""Time, injected: wall time, monotonic time and sleep, so watchdogs and expiries are testable."""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    """The outside world's time, as a service sees it."""

    def wall_ns(self) -> int:
        """Wall-clock time, ns since the Unix epoch (for records people read)."""
        ...

    def monotonic_ns(self) -> int:
        """CLOCK_MONOTONIC in ns (for deadlines, ages and timeouts)."""
        ...

    async def sleep(self, seconds: float) -> None:
        """Wait for the given time to pass on this clock."""
        ...


class SystemClock:
    """The real clock of the machine."""

    def wall_ns(self) -> int:
        """Wall-clock time in ns."""
        return time.time_ns()

    def monotonic_ns(self) -> int:
        """CLOCK_MONOTONIC in ns."""
        return time.monotonic_ns()

    async def sleep(self, seconds: float) -> None:
        """Sleep on the event loop."""
        await asyncio.sleep(seconds)


class FakeClock:
    """A clock that moves only when a test moves it; sleepers wake when their time is reached."""

    def __init__(self, wall_ns: int = 1_700_000_000_000_000_000, monotonic_ns: int = 0) -> None:
        self._wall_offset_ns = wall_ns - monotonic_ns
        self._monotonic_ns = monotonic_ns
        self._sleepers: list[tuple[int, asyncio.Future[None]]] = []

    def wall_ns(self) -> int:
        """Wall time, moving with the monotonic time."""
        return self._monotonic_ns + self._wall_offset_ns

    def monotonic_ns(self) -> int:
        """The fake monotonic time."""
        return self._monotonic_ns

    async def sleep(self, seconds: float) -> None:
        """Wait until `advance` has moved the clock past the wake-up time."""
        wake_ns = self._monotonic_ns + int(seconds * 1e9)
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._sleepers.append((wake_ns, future))
        await future

    def next_wake_s(self) -> float | None:
        """Seconds until the earliest sleeper is due (0 when one is due now); None when nothing
        sleeps on this clock."""
        waiting = [wake_ns for wake_ns, future in self._sleepers if not future.done()]
        if not waiting:
            return None
        return max(0, min(waiting) - self._monotonic_ns) / 1e9

    async def advance(self, seconds: float) -> None:
        """Move time forward, waking every sleeper whose time has come, in order."""
        target_ns = self._monotonic_ns + int(seconds * 1e9)
        while True:
            due = sorted((w for w in self._sleepers if w[0] <= target_ns), key=lambda w: w[0])
            if not due:
                break
            wake_ns, future = due[0]
            self._sleepers.remove(due[0])
            self._monotonic_ns = max(self._monotonic_ns, wake_ns)
            if not future.done():
                future.set_result(None)
            # Let the woken task run before the next one is due.
            for _ in range(5):
                await asyncio.sleep(0)
        self._monotonic_ns = target_ns
        for _ in range(5):
            await asyncio.sleep(0)
