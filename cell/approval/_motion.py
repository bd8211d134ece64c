"""No motion without a lease: the approval service stops a robot that runs while no lease is
behind it.

A cycle lease is the only way an approval turns into motion, so a robot the PLC reports
running (or holding a program) while no lease covers it was started by something else: a
hand start at the cell's panel, a lease of a dead instance, a fault that let a cycle run on.
A PLC whose status cannot be read while its link is up may be hiding exactly that. Either way
the guard sends a normal STOP and says why in the ledger. It waits a moment first (`settle_s`),
so a lease that just ended can stop its own cycle, and repeats the stop with a growing pause
while the robot keeps moving; an unreadable status gets one stop per episode, since no answer
could show whether more are needed.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cell._clock import Clock
from cell._feed import Feed
from cell._types import AuditEntryDraft, CellStatus, CommandKind, CommandOutcome, SafetySnapshot
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._identity import Recorder

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class GuardPolicy:
    """How quickly the guard acts and how often it repeats itself."""

    # Motion with no lease must be seen this long before a stop (a lease's own stop comes first).
    settle_s: float = 0.3
    retry_first_s: float = 1.0
    retry_max_s: float = 30.0
    stop_timeout_s: float = 3.0


@dataclass(frozen=True, slots=True)
class GuardStatistics:
    """What the guard has done, for diagnostics."""

    stops_sent: int
    episodes: int
    suspicion: str


class MotionGuard:
    """Watches the cell status and stops motion that no lease covers."""

    def __init__(
        self,
        *,
        clock: Clock,
        port: CommandPort,
        frames: FrameIssuer,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        covered: Callable[[], bool],
        record: Recorder,
        policy: GuardPolicy | None = None,
    ) -> None:
        self._clock = clock
        self._port = port
        self._frames = frames
        self._safety = safety
        self._status = status
        self._covered = covered
        self._record = record
        self._policy = policy or GuardPolicy()
        self._stops_sent = 0
        self._episodes = 0
        self._suspicion = ""

    def statistics(self) -> GuardStatistics:
        """Counters for diagnostics."""
        return GuardStatistics(self._stops_sent, self._episodes, self._suspicion)

    def suspicion(self) -> tuple[str, str]:
        """("moving" | "unknown" | "", why in words): what the cell shows with no lease."""
        status = self._status.latest
        if not status.link_up or self._covered():
            return "", ""
        if not status.known:
            reasons = ", ".join(r.text for r in self._safety.latest.reasons) or "no reason given"
            return "unknown", (
                f"the PLC answers but its status cannot be trusted ({reasons}) and no cycle "
                "lease is alive"
            )
        if status.moving:
            return "moving", (
                f"the PLC reports the robot {status.robot_mode.value} (program "
                f"{status.active_program}) and no cycle lease is alive"
            )
        return "", ""

    async def run(self) -> None:
        """Watch for ever."""
        changes = aiter(self._status.follow())
        pending: asyncio.Future[Any] | None = None
        kind_seen = ""
        since_ns = 0
        next_stop_ns = 0
        retry_s = self._policy.retry_first_s
        stops_this_episode = 0
        try:
            while True:
                kind, why = self.suspicion()
                now_ns = self._clock.monotonic_ns()
                wait_s: float | None = None
                if not kind:
                    kind_seen, stops_this_episode = "", 0
                    retry_s = self._policy.retry_first_s
                    self._suspicion = ""
                else:
                    if not kind_seen:
                        # A new episode. A status that flips between moving and unreadable (a
                        # PLC refusing every other read) is one episode: restarting the settle
                        # time at each flip would never let the stop go out.
                        self._episodes += 1
                        since_ns = now_ns
                        next_stop_ns = since_ns + round(self._policy.settle_s * 1e9)
                        stops_this_episode = 0
                    elif kind != kind_seen and kind == "unknown":
                        # Moving, then unreadable: one stop for the unreadable spell as well.
                        stops_this_episode = 0
                    kind_seen = kind
                    self._suspicion = why
                    once_only = kind == "unknown" and stops_this_episode > 0
                    if not once_only and now_ns >= next_stop_ns:
                        stops_this_episode += 1
                        await self._stop(why, stops_this_episode)
                        next_stop_ns = self._clock.monotonic_ns() + round(retry_s * 1e9)
                        retry_s = min(retry_s * 2, self._policy.retry_max_s)
                        continue
                    if not once_only:
                        wait_s = max(0.0, (next_stop_ns - now_ns) / 1e9)
                if pending is None:
                    pending = asyncio.ensure_future(anext(changes))
                # Leases are not a feed: look again now and then, even when nothing changes.
                if wait_s is None:
                    wait_s = self._policy.retry_first_s
                timer = asyncio.ensure_future(self._clock.sleep(wait_s))
                try:
                    await asyncio.wait([pending, timer], return_when="FIRST_COMPLETED")
                finally:
                    timer.cancel()
                if pending.done():
                    pending.result()
                    pending = None
        finally:
            if pending is not None:
                pending.cancel()

    async def _stop(self, why: str, attempt: int) -> None:
        status = self._status.latest
        safety = self._safety.latest
        frame = self._frames.frame("", "", "", safety, safety.mode)
        log.warning("stopping the robot: %s (stop %d of this episode)", why, attempt)
        self._stops_sent += 1
        try:
            result = await asyncio.wait_for(
                self._port.execute(CommandKind.STOP, frame), self._policy.stop_timeout_s
            )
            outcome, detail = result.outcome.value, result.detail
        except TimeoutError:
            outcome = CommandOutcome.ACK_TIMEOUT.value
            detail = f"no answer from the PLC gateway within {self._policy.stop_timeout_s:g} s"
        except Exception as err:
            outcome, detail = CommandOutcome.LINK_DOWN.value, f"the stop could not be sent: {err}"
        if outcome != CommandOutcome.ACCEPTED.value:
            log.error("the stop of unleased motion was not confirmed: %s", detail)
        try:
            await self._record(
                AuditEntryDraft(
                    action="approval.unleased_motion_stop",
                    result=outcome,
                    parameters={
                        "reason": why,
                        "attempt": attempt,
                        "robot_mode": status.robot_mode.value,
                        "program": status.active_program,
                        "status_known": status.known,
                        "detail": detail,
                    },
                    cell_mode=safety.mode.value,
                    safety_revision=safety.revision,
                )
            )
        except Exception as err:  # the gateway recorded the stop itself
            log.error("ledger entry approval.unleased_motion_stop failed: %s", err)
