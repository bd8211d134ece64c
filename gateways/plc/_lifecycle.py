"""What the PLC links and the poller share: an owned TaskGroup behind an idempotent `aclose()`,
and a link's up/down bookkeeping with its reconnect loop.

`TaskGroupOwner` is the async context manager skeleton of the links and the poller.
`LinkHealth` is the half of a link that does not depend on the protocol: the counters behind
`statistics()`, the outage cause, the break and the recovery each logged once, and the reconnect
loop with exponential back-off. `ReconnectingLink` gives both links the same face over it, so
each keeps only how it connects, asks and drops.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import types
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any, Self

from cell import Clock


@dataclass(frozen=True, slots=True)
class LinkStatistics:
    """Counters of a PLC link, for diagnostics."""

    up: bool
    requests: int
    failures: int
    connects: int
    reconnects: int
    down_since_ns: int
    last_outage_ms: int
    last_cause: str


class TaskGroupOwner(abc.ABC):
    """An async context manager owning a TaskGroup of background workers.

    Entered once; `aclose()` (or leaving the context) cancels the workers, waits for them and
    then releases what they used, even when stopping them fails, and is safe to call twice.
    """

    def __init__(self) -> None:
        self._tasks: asyncio.TaskGroup | None = None
        self._workers: list[asyncio.Task[None]] = []
        self._closed = False

    @abc.abstractmethod
    async def _start(self) -> None:
        """Get ready and `_spawn` the workers; on an exception the owner releases and re-raises."""

    @abc.abstractmethod
    def _closing(self) -> None:
        """The first step of closing, before the workers stop: refuse new work."""

    @abc.abstractmethod
    async def _release(self) -> None:
        """The last step of closing (and of a failed start): free what the workers used."""

    def _spawn(self, work: Coroutine[Any, Any, None], name: str) -> None:
        """Run `work` in the owned TaskGroup until close."""
        if self._tasks is None:
            raise RuntimeError("workers start only inside __aenter__")
        self._workers.append(self._tasks.create_task(work, name=name))

    async def __aenter__(self) -> Self:
        if self._tasks is not None:
            name = type(self).__name__
            article = "an" if name[0] in "AEIOU" else "a"
            raise RuntimeError(f"{article} {name} can be entered only once")
        self._tasks = asyncio.TaskGroup()
        await self._tasks.__aenter__()
        try:
            await self._start()
        except BaseException:
            self._closed = True
            # Any worker spawned before the failure would keep the TaskGroup from exiting.
            for worker in self._workers:
                worker.cancel()
            await self._release()
            await self._tasks.__aexit__(None, None, None)
            raise
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: types.TracebackType | None,
    ) -> None:
        await self._close(exc_type, exc, tb)

    async def aclose(self) -> None:
        """Stop the background work and release what it held; safe to call twice."""
        await self._close(None, None, None)

    async def _close(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: types.TracebackType | None,
    ) -> None:
        if self._closed:
            return
        self._closed = True
        self._closing()
        try:
            for worker in self._workers:
                worker.cancel()
            if self._tasks is not None:
                await self._tasks.__aexit__(exc_type, exc, tb)
        finally:
            await self._release()


class LinkHealth:
    """Whether a PLC link is up, why it is not, and the counters of both.

    The link reports what happens (`connected`, `broke`, `attempt_failed`) and runs
    `keep_connected` as a worker. The break is logged once (warning, with the cause) and the
    recovery once (info, with the outage duration), on the link's own logger.
    """

    def __init__(
        self,
        address: str,
        *,
        clock: Clock,
        log: logging.Logger,
        reconnect_delay_s: float,
        reconnect_delay_max_s: float,
    ) -> None:
        self._address = address
        self._clock = clock
        self._log = log
        self._reconnect_delay_s = reconnect_delay_s
        self._reconnect_delay_max_s = reconnect_delay_max_s
        self._up = False
        self._broken = asyncio.Event()
        self._down_since_ns = 0
        self._cause = ""
        self._requests = 0
        self._failures = 0
        self._connects = 0
        self._reconnects = 0
        self._last_outage_ms = 0
        self._closed = False

    @property
    def address(self) -> str:
        """The link as a URL."""
        return self._address

    @property
    def is_up(self) -> bool:
        """Whether the link currently works."""
        return self._up

    @property
    def reconnects(self) -> int:
        """How many times the link has been re-established after a break."""
        return self._reconnects

    @property
    def cause(self) -> str:
        """Why the link is (or last was) down, "" before the first failure."""
        return self._cause

    def statistics(self) -> LinkStatistics:
        """Counters for the console and /metrics."""
        return LinkStatistics(
            up=self._up,
            requests=self._requests,
            failures=self._failures,
            connects=self._connects,
            reconnects=self._reconnects,
            down_since_ns=0 if self._up else self._down_since_ns,
            last_outage_ms=self._last_outage_ms,
            last_cause=self._cause,
        )

    def down_text(self) -> str:
        """What a request refused while the link is down says."""
        down_ms = (self._clock.monotonic_ns() - self._down_since_ns) // 1_000_000
        cause = self._cause or "not connected yet"
        return f"PLC link {self._address} down for {down_ms} ms: {cause}"

    def starting(self) -> None:
        """The link starts down: its first outage lasts from now until it first connects."""
        self._down_since_ns = self._clock.monotonic_ns()

    def down_at_start(self, *, logged: bool = False) -> None:
        """The first attempt failed: say so (unless `logged` already) and let the loop retry."""
        if not logged:
            self._log.warning(
                "PLC link %s down: %s", self._address, self._cause, extra={"plc": self._address}
            )
        self._broken.set()

    def counted_request(self) -> None:
        """A request goes out to the PLC."""
        self._requests += 1

    def counted_failure(self) -> None:
        """A request failed without breaking the link (the PLC answered with a refusal)."""
        self._failures += 1

    def attempt_failed(self, cause: str, *, count_failure: bool = True) -> None:
        """A connection attempt failed for `cause`; the next down message says so."""
        if count_failure:
            self._failures += 1
        self._cause = cause

    def connected(self) -> None:
        """A connection attempt worked: the link is up."""
        self._up = True
        self._connects += 1
        self._broken.clear()

    def broke(self, cause: str) -> bool:
        """A request or the transport failed; True when this starts an outage (drop the client)."""
        self._failures += 1
        if not self._up:
            # Already down (or a reconnect's proving request failed): the same outage goes on.
            return False
        self._up = False
        self._cause = cause
        self._down_since_ns = self._clock.monotonic_ns()
        self._broken.set()
        self._log.warning(
            "PLC link %s down: %s", self._address, cause, extra={"plc": self._address}
        )
        return True

    def closing(self) -> None:
        """The link closes: it is down for good, without an outage to report."""
        self._up = False
        self._closed = True
        self._broken.set()  # wake the reconnect worker, which then sees `_closed` and ends

    async def keep_connected(self, connect: Callable[[], Awaitable[bool]]) -> None:
        """The reconnect worker: after every break, retry `connect` with exponential back-off."""
        # `_closed` ends it too, not only cancellation: see PlcPoller's loops for why.
        while not self._closed:
            await self._broken.wait()
            delay_s = self._reconnect_delay_s
            while not self._closed:
                await self._clock.sleep(delay_s)
                if self._closed or await connect():
                    break
                delay_s = min(2 * delay_s, self._reconnect_delay_max_s)
            if self._closed:
                return
            self._reconnects += 1
            self._last_outage_ms = (self._clock.monotonic_ns() - self._down_since_ns) // 1_000_000
            self._log.info(
                "PLC link %s recovered after %d ms",
                self._address,
                self._last_outage_ms,
                extra={"plc": self._address, "outage_ms": self._last_outage_ms},
            )


class ReconnectingLink(TaskGroupOwner):
    """A PLC link (a `PlcLink`) that reconnects on its own, whatever its protocol.

    The subclass connects, runs its requests and tells `self._health` what happened; its
    `_start` makes the first attempt and spawns `self._health.keep_connected`, its `_release`
    drops the client. This answers `is_up`, `reconnects` and `statistics()` from the health
    and marks the link down as closing begins, so no request starts while the workers stop.
    """

    def __init__(self, health: LinkHealth) -> None:
        super().__init__()
        self._health = health

    @property
    def address(self) -> str:
        """The link as a URL, for logs and the snapshot's `source`."""
        return self._health.address

    @property
    def is_up(self) -> bool:
        """Whether the connection currently works."""
        return self._health.is_up

    @property
    def reconnects(self) -> int:
        """How many times the connection has been re-established after a break."""
        return self._health.reconnects

    def statistics(self) -> LinkStatistics:
        """Counters for the console and /metrics."""
        return self._health.statistics()

    def _closing(self) -> None:
        self._health.closing()
