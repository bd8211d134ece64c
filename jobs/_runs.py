"""A program run under one cycle lease, as the sequencer holds it: commands through the lease,
its keep-alive, and its end.

A lease command that cannot reach the approval service, or gets no answer in time, reads as a
refusal, never as an exception; a lease that dies is noted on its run, and the sequencer is
woken to react.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from cell import CapabilityError, Clock, CommandOutcome, CommandResult
from jobs._ports import LeasePort
from jobs._waiting import Waits

log = logging.getLogger(__name__)

KEEP_ALIVE_PERIOD_S = 0.5  # the approval service wants one at least every second
KEEP_ALIVE_SILENCE_S = 2.5  # unanswered this long, the lease is lost (it dies at 3 s)
RUN_TIMEOUT_S = 5.0  # select handshake plus start, each acked by the PLC
COMMAND_TIMEOUT_S = 2.0  # hold, resume, finish


@dataclass
class Run:
    """One program run under one cycle lease."""

    job_order_id: str
    job_seq: int
    program: int
    lease: LeasePort
    approval_id: str
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)  # one lease command at a time
    void: bool = False  # a safety trip voided it: nothing more goes through it
    dead_reason: str = ""
    dead_at_ns: int = 0
    released: bool = False
    keeper: asyncio.Task[None] | None = None
    stopped_since_ns: int | None = None  # when the program was first seen stopped

    @property
    def usable(self) -> bool:
        """Whether commands may still go through the lease."""
        return not (self.void or self.dead_reason or self.released)


class Leases:
    """What the sequencer does with the lease of a run."""

    def __init__(self, clock: Clock, waits: Waits, wake: asyncio.Event) -> None:
        self._clock = clock
        self._waits = waits
        self._wake = wake
        self.last_end = ""  # why the last lease ended, for a job held when it did
        self.keep_alive_misses = 0

    async def command(
        self, call: Callable[[], Awaitable[CommandResult]], timeout_s: float
    ) -> CommandResult:
        """A lease command; a broken capability or no answer reads as a refusal."""
        try:
            return await self._waits.bounded(call(), timeout_s)
        except TimeoutError:
            return CommandResult(CommandOutcome.ACK_TIMEOUT, f"no answer within {timeout_s:g} s")
        except CapabilityError as err:
            return CommandResult(CommandOutcome.LINK_DOWN, f"the lease could not be reached: {err}")

    async def quietly(self, call: Awaitable[object]) -> None:
        """A call whose failure changes nothing (finishing a lease nobody wants any more)."""
        try:
            await self._waits.bounded(call, COMMAND_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            log.info("ignored: %s", err)

    async def keep_alive(self, run: Run) -> None:
        """Keep the run's lease alive while it is usable; note its death."""
        last_answer_ns = self._clock.monotonic_ns()
        while run.usable:
            await self._clock.sleep(KEEP_ALIVE_PERIOD_S)
            if not run.usable:
                return
            alive: bool | None
            try:
                alive = await self._waits.bounded(run.lease.keep_alive(), 2 * KEEP_ALIVE_PERIOD_S)
            except TimeoutError:
                alive = None
                self.keep_alive_misses += 1
            except CapabilityError as err:
                self.dead(run, f"the lease could not be reached: {err}")
                return
            now = self._clock.monotonic_ns()
            if alive:
                last_answer_ns = now
            elif alive is False:
                self.dead(run, await self._end_reason(run))
                return
            elif (now - last_answer_ns) / 1e9 >= KEEP_ALIVE_SILENCE_S:
                self.dead(run, f"no answer to keep-alive for {KEEP_ALIVE_SILENCE_S:g} s")
                return

    async def alive(self, run: Run) -> bool:
        """Whether the approval service still holds the run's lease alive."""
        try:
            state = await self._waits.bounded(run.lease.state(), COMMAND_TIMEOUT_S)
        except (CapabilityError, TimeoutError):
            return False
        return state.alive

    def dead(self, run: Run, reason: str) -> None:
        """The run's lease has ended (the first reason given is kept)."""
        if not run.dead_reason:
            run.dead_reason = reason
            run.dead_at_ns = self._clock.monotonic_ns()
            self.last_end = reason
            log.info("cycle lease of job %s ended: %s", run.job_order_id, reason)
        self._wake.set()

    async def finish(self, run: Run) -> CommandResult | None:
        """End the run: finish its lease unless it is void or dead; None when nothing was sent."""
        usable = run.usable
        run.released = True
        if run.keeper is not None:
            run.keeper.cancel()
        if run.dead_reason:
            self.last_end = run.dead_reason
        if not usable:
            return None
        async with run.lock:
            return await self.command(run.lease.finish, COMMAND_TIMEOUT_S)

    async def _end_reason(self, run: Run) -> str:
        try:
            state = await self._waits.bounded(run.lease.state(), COMMAND_TIMEOUT_S)
        except (CapabilityError, TimeoutError):
            return "the approval service ended it"
        return state.reason or "the approval service ended it"
