"""Keeps the console's list topics current for the event streams: the approval queue, the
leases, the alarm list, the jobs and the control seat.

Each list is read by one watcher per console process, in the same JSON its GET route answers,
and published to the hub only when it changed; browsers get it pushed instead of each polling.
The watchers only ask while at least one stream is open, so an idle console costs nothing.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass

from pydantic import BaseModel

from cell._clock import Clock
from cell._errors import CapabilityError
from web._alarms import alarm_out
from web._approvalmodels import approval_out, lease_out
from web._console import Console
from web._hub import StatusHub
from web._seatmodels import seat_out

log = logging.getLogger(__name__)

# Fast enough that a new approval request shows within a second of being asked.
APPROVALS_PERIOD_S = 0.25
ALARMS_PERIOD_S = 0.25
LEASES_PERIOD_S = 0.5
ANSWER_TIMEOUT_S = 2.0


def list_json(items: Sequence[BaseModel]) -> str:
    """A list of response models as the GET route serialises it."""
    return "[" + ",".join(item.model_dump_json() for item in items) + "]"


@dataclass(frozen=True, slots=True)
class ListWatch:
    """Reads one list every `period_s` while streams are open and publishes it when it changes."""

    topic: str
    read: Callable[[], Awaitable[str]]
    period_s: float
    hub: StatusHub
    clock: Clock

    async def run(self) -> None:
        """Watch until cancelled."""
        failing = False
        while True:
            if self.hub.streams_open > 0:
                failing = await self._once(failing)
            await self.clock.sleep(self.period_s)

    async def _once(self, failing: bool) -> bool:
        try:
            async with asyncio.timeout(ANSWER_TIMEOUT_S):
                payload = await self.read()
        except (CapabilityError, TimeoutError) as err:
            # The page keeps what it showed; its actions get the 503 that names the service.
            if not failing:
                log.warning("%s list unavailable: %s", self.topic, err or "timeout")
            return True
        if failing:
            log.info("%s list available again", self.topic)
        self.hub.publish(self.topic, payload)
        return False


def list_watches(console: Console) -> list[ListWatch]:
    """The watchers for every list the console shows, on its ports."""

    async def approvals() -> str:
        now = console.safety.latest
        return list_json(
            [approval_out(record, now) for record in await console.approvals.pending()]
        )

    async def leases() -> str:
        return list_json([lease_out(lease) for lease in await console.approvals.leases()])

    watches = [
        ListWatch("approvals", approvals, APPROVALS_PERIOD_S, console.hub, console.clock),
        ListWatch("leases", leases, LEASES_PERIOD_S, console.hub, console.clock),
    ]
    alarm_port = console.alarms
    if alarm_port is not None:

        async def alarms() -> str:
            return list_json([alarm_out(alarm) for alarm in await alarm_port.active()])

        watches.append(ListWatch("alarms", alarms, ALARMS_PERIOD_S, console.hub, console.clock))
    return watches


async def follow_seat(console: Console) -> None:
    """Publish the control seat on every change (it lives in this process: nothing to poll)."""
    seat = console.seat
    while True:
        seen = seat.version
        console.hub.publish("seat", seat_out(seat, console.clock).model_dump_json())
        await seat.wait_changed(seen, timeout_s=3600)
