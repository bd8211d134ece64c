"""What one cycle lease sends out in its approver's name: its commands to the PLC gateway, and
its entries in the ledger.

Each command goes in a fresh frame, decided now; a gateway that dies mid-call is answered as an
outcome whose fate is unknown, and a STOP is bounded in time, so a frozen gateway cannot hold the
lease. A ledger entry that fails is logged: the gateway has recorded the commands themselves.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable

from cell._clock import Clock
from cell._feed import Feed
from cell._types import (
    AuditEntryDraft,
    CellMode,
    CommandKind,
    CommandOutcome,
    CommandResult,
    SafetySnapshot,
)
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._leaseterms import LeaseGrantInfo, LeasePolicy

log = logging.getLogger(__name__)

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]


class LeaseCommands:
    """One lease's commands to the gateway and entries to the ledger, in its approver's name."""

    def __init__(
        self,
        grant: LeaseGrantInfo,
        *,
        clock: Clock,
        port: CommandPort,
        frames: FrameIssuer,
        safety: Feed[SafetySnapshot],
        record: Recorder,
        policy: LeasePolicy,
    ) -> None:
        self._grant = grant
        self._clock = clock
        self._port = port
        self._frames = frames
        self._safety = safety
        self._record = record
        self._policy = policy
        self._last_command_ns = 0

    @property
    def last_command_ns(self) -> int:
        """When the last command's call ended (CLOCK_MONOTONIC); 0 before the first."""
        return self._last_command_ns

    async def send(self, kind: CommandKind, program: int | None = None) -> CommandResult:
        """Send one command in a fresh frame; a failed call is an outcome, not an exception."""
        safety = self._safety.latest
        mode = CellMode.AUTO if kind is not CommandKind.STOP else safety.mode
        if mode is CellMode.UNKNOWN:
            mode = CellMode.AUTO  # the gateway checks no mode for a stop
        grant = self._grant
        frame = self._frames.frame(
            grant.approver, grant.approver_terminal, grant.record.approval_id, safety, mode
        )
        try:
            return await self._port.execute(kind, frame, program)
        except Exception as err:  # the gateway died mid-call: the command's fate is unknown
            log.error("%s for lease %s failed: %s", kind.value, grant.lease_id, err)
            return CommandResult(
                CommandOutcome.LINK_DOWN,
                f"The PLC gateway could not be reached for {kind.value} ({err}); the PLC may or "
                "may not have carried it out.",
            )
        finally:
            # Only a status read after this is evidence of what the command did.
            self._last_command_ns = self._clock.monotonic_ns()

    async def send_stop(self) -> CommandResult:
        """A STOP with a fresh frame, bounded in time: a frozen gateway must not hold the lease."""
        try:
            return await asyncio.wait_for(
                self.send(CommandKind.STOP), timeout=self._policy.stop_timeout_s
            )
        except TimeoutError:
            log.error(
                "lease %s: no answer to the stop within %g s",
                self._grant.lease_id,
                self._policy.stop_timeout_s,
            )
            return CommandResult(
                CommandOutcome.ACK_TIMEOUT,
                f"The PLC gateway did not answer the stop within {self._policy.stop_timeout_s:g} "
                "s; the PLC stops the cycle itself when the supervisor heartbeat stops.",
            )

    async def record(self, action: str, result: str, parameters: dict[str, object]) -> None:
        """Put one entry about the lease in the ledger, with the cell's state now."""
        safety = self._safety.latest
        grant = self._grant
        try:
            await self._record(
                AuditEntryDraft(
                    action=action,
                    result=result,
                    person=grant.approver,
                    parameters={
                        "lease_id": grant.lease_id,
                        "program": grant.record.request.program,
                        "cycles_allowed": grant.record.request.runs,
                    }
                    | parameters,
                    cell_mode=safety.mode.value,
                    safety_revision=safety.revision,
                    approval_id=grant.record.approval_id,
                )
            )
        except Exception as err:  # the gateway recorded the commands themselves
            log.error("ledger entry %s of lease %s failed: %s", action, grant.lease_id, err)
