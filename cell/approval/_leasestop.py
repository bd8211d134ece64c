"""Whether a cycle lease that has ended owes the cell a STOP, and when it is sent.

When a lease that has touched the PLC dies, the service sends a normal STOP through the
CellCommand it holds unless the PLC positively reports the robot stopped: data that is fresh
and trusted, showing no program running. Unknown is never "not moving": a stale, corrupt or
missing status gets a stop at once. Only where the PLC stops the robot by itself (a safety trip
on trusted data, a robot fault, a mode change) does the service first give the status a
moment to show it, so an e-stop does not also bring a STOP write. A lease that expires in the
middle of a cycle lets that cycle finish first when its program allows it (`stop_at_cycle_end`),
and says which it did in the ledger.
"""

from __future__ import annotations

import logging

from cell._clock import Clock
from cell._feed import Feed
from cell._types import CellStatus, SafetySnapshot
from cell.approval._leaselimits import CycleCounter
from cell.approval._leaseterms import LeaseEnd, LeasePolicy, ProgramTiming
from cell.approval._preconditions import positively_stopped

log = logging.getLogger(__name__)


class StopDecision:
    """Decides, for one lease whose START went out, whether its ending needs a STOP."""

    def __init__(
        self,
        lease_id: str,
        *,
        clock: Clock,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        policy: LeasePolicy,
        timing: ProgramTiming,
        cycles: CycleCounter,
    ) -> None:
        self._lease_id = lease_id
        self._clock = clock
        self._safety = safety
        self._status = status
        self._policy = policy
        self._timing = timing
        self._cycles = cycles

    async def stop_needed(
        self, end: LeaseEnd, *, run_accepted: bool, since_ns: int
    ) -> tuple[bool, str]:
        """Whether a STOP must go out now that the lease has ended for `end` (the caller holds
        the lease's lock), and what the ledger entry says about when and why.

        `since_ns` is when the lease last sent a command: only a status read after it shows
        what the command did.
        """
        if end.always_stops:
            return True, "at once"
        if self.positively_stopped(since_ns):
            return False, "not needed: the PLC reports the robot stopped"
        if end is LeaseEnd.EXPIRED and self._timing.stop_at_cycle_end and run_accepted:
            if await self._cycle_ended():
                note = "at the end of its cycle (the program stops between cycles)"
            else:
                note = "at once: the cycle did not end in time"
            return not self.positively_stopped(since_ns), note
        if end.plc_stops_by_itself and self._trusted_now():
            if await self._stopped_within_grace(end, since_ns):
                return False, "not needed: the PLC stopped the robot itself"
            return True, f"the robot still moved {self._policy.trip_grace_s:g} s later"
        note = "at once" if self._trusted_now() else "at once: the PLC's state cannot be trusted"
        return True, note

    def positively_stopped(self, since_ns: int) -> bool:
        """Whether the PLC's trusted data, read at or after `since_ns`, shows the robot stopped."""
        return positively_stopped(self._safety.latest, self._status.latest, since_ns)

    def _trusted_now(self) -> bool:
        return self._safety.latest.data_trusted and self._status.latest.known

    async def _stopped_within_grace(self, end: LeaseEnd, since_ns: int) -> bool:
        deadline_ns = self._clock.monotonic_ns() + round(self._policy.trip_grace_s * 1e9)
        while not self.positively_stopped(since_ns):
            if not self._trusted_now() or self._clock.monotonic_ns() >= deadline_ns:
                log.warning("lease %s: the robot still moves after %s", self._lease_id, end)
                return False
            await self._clock.sleep(0.02)
        return True

    async def _cycle_ended(self) -> bool:
        """Wait (bounded by one cycle with its margin) for the cycle under way to end."""
        start_count = self._status.latest.cycle_count
        limit_s = self._timing.cycle_s * self._policy.cycle_margin
        deadline_ns = self._clock.monotonic_ns() + round(limit_s * 1e9)
        while self._clock.monotonic_ns() < deadline_ns:
            status = self._status.latest
            if not self._trusted_now() or not status.moving:
                return False
            if status.cycle_count != start_count:
                self._cycles.count(status)
                return True
            await self._clock.sleep(0.02)
        return False
