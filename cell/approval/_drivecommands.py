"""Signed drive commands (enable, disable, fault reset of one drive), executed by the approval
service itself through `gateways.canopen`'s DriveCommand.

Each is executed once: the approval moves to executing durably first (a restart turns it into
failed, never into a second command), the cell and the drive are checked again, and only then
does the command go out, in a CommandFrame naming its approver, which the gateway checks once
more. Its outcome settles the approval and goes to the ledger.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Protocol

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import ApprovalRecord, ApprovalRequest
from cell._drivetypes import DriveAction, DriveBoard
from cell._feed import Feed
from cell._types import (
    CellMode,
    CellStatus,
    CommandFrame,
    CommandOutcome,
    CommandResult,
    SafetySnapshot,
)
from cell.approval._approvalaudit import ApprovalAudit
from cell.approval._drivechecks import DRIVE_COMMAND, drive_action_precondition
from cell.approval._frames import FrameIssuer
from cell.approval._leaseterms import ExecutionLog, LeasePolicy
from cell.approval._store import ApprovalStore


class DrivePort(Protocol):
    """Where drive commands go: `cell.DriveCommandClient` in production."""

    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        """Carry out one drive command; the gateway checks the frame again."""
        ...


class DriveCommands:
    """Executes signed drive actions, each once, in its approver's name."""

    def __init__(
        self,
        *,
        store: ApprovalStore,
        execution: ExecutionLog,
        port: DrivePort | None,
        frames: FrameIssuer,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        alarms: Feed[ActiveAlarms | None],
        drives: Feed[DriveBoard] | None,
        cycle_running: Callable[[], bool],
        audit: ApprovalAudit,
        policy: LeasePolicy,
    ) -> None:
        self._store = store
        self._execution = execution
        self._port = port
        self._frames = frames
        self._safety = safety
        self._status = status
        self._alarms = alarms
        self._drives = drives
        self._cycle_running = cycle_running
        self._audit = audit
        self._policy = policy

    def precondition(self, request: ApprovalRequest) -> str:
        """Why the request's drive may not be commanded now, or ""."""
        return drive_action_precondition(
            request.action,
            request.drive,
            board=self._drives.latest if self._drives is not None else None,
            safety=self._safety.latest,
            status=self._status.latest,
            alarms=self._alarms.latest,
            cycle_running=self._cycle_running(),
        )

    async def execute(self, record: ApprovalRecord, approver: str, terminal: str) -> str:
        """Execute a signed drive action once: durably executing first, then the command."""
        approval_id = record.approval_id
        why_not = await self._execution.begin_execution(approval_id)
        if why_not:
            return f"not sent: {why_not}"
        action = DRIVE_COMMAND[record.request.action]
        drive = record.request.drive
        why_not = self.precondition(record.request)
        if not why_not and self._port is None:
            why_not = "this approval service holds no DriveCommand"
        if why_not or self._port is None:
            result = CommandResult(CommandOutcome.REJECTED_NOT_READY, f"not sent: {why_not}")
        else:
            frame = self._frames.frame(
                approver, terminal, approval_id, self._safety.latest, CellMode.AUTO
            )
            try:
                result = await asyncio.wait_for(
                    self._port.execute(action, frame, drive), self._policy.frame_deadline_s + 1.0
                )
            except Exception as err:  # the gateway died or hung mid-call: its fate is unknown
                result = CommandResult(
                    CommandOutcome.LINK_DOWN,
                    f"the CANopen gateway could not be reached: {err!r}; the drive may or may "
                    "not have carried it out",
                )
        await self._execution.end_execution(
            approval_id,
            started=True,
            succeeded=result.accepted,
            cancelled=False,
            reason=result.detail or result.outcome.value,
        )
        await self._audit.entry_quietly(
            "approval.drive_command",
            result.outcome.value,
            self._store.get(approval_id) or record,
            record.request,
            person=approver,
            extra={
                "drive": drive,
                "command": action.value,
                "detail": result.detail,
                "terminal": terminal,
            },
        )
        return result.outcome.value
