"""A signed robot fault reset, executed by the approval service itself.

A fault reset clears the robot controller's fault only; it never touches the safety PLC, whose
latch only the physical reset button at the cell clears. It is executed once: the approval moves
to executing durably first, the cell is checked again, and then FAULT_RESET goes to the gateway;
its outcome settles the approval and goes to the ledger.
"""

from __future__ import annotations

import asyncio

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import ApprovalRecord
from cell._feed import Feed
from cell._types import (
    CellMode,
    CellStatus,
    CommandKind,
    CommandOutcome,
    CommandResult,
    SafetySnapshot,
)
from cell.approval._approvalaudit import ApprovalAudit
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._leaseterms import ExecutionLog, LeasePolicy
from cell.approval._preconditions import fault_reset_precondition
from cell.approval._store import ApprovalStore


class FaultReset:
    """Executes signed robot fault resets, each once, in its approver's name."""

    def __init__(
        self,
        *,
        store: ApprovalStore,
        execution: ExecutionLog,
        port: CommandPort,
        frames: FrameIssuer,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        alarms: Feed[ActiveAlarms | None],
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
        self._audit = audit
        self._policy = policy

    async def execute(self, record: ApprovalRecord, approver: str, terminal: str) -> str:
        """Execute a signed robot fault reset once: durably executing first, then FAULT_RESET."""
        approval_id = record.approval_id
        why_not = await self._execution.begin_execution(approval_id)
        if why_not:
            return f"not sent: {why_not}"
        why_not = fault_reset_precondition(
            self._safety.latest, self._status.latest, self._alarms.latest
        )
        if why_not:
            result = CommandResult(CommandOutcome.REJECTED_NOT_READY, f"not sent: {why_not}")
        else:
            frame = self._frames.frame(
                approver, terminal, approval_id, self._safety.latest, CellMode.AUTO
            )
            try:
                result = await asyncio.wait_for(
                    self._port.execute(CommandKind.FAULT_RESET, frame),
                    self._policy.frame_deadline_s + 1.0,
                )
            except Exception as err:  # the gateway died or hung mid-call: its fate is unknown
                result = CommandResult(
                    CommandOutcome.LINK_DOWN, f"the PLC gateway could not be reached: {err!r}"
                )
        await self._execution.end_execution(
            approval_id,
            started=True,
            succeeded=result.accepted,
            cancelled=False,
            reason=result.detail or result.outcome.value,
        )
        await self._audit.entry_quietly(
            "approval.fault_reset",
            result.outcome.value,
            self._store.get(approval_id) or record,
            record.request,
            person=approver,
            extra={"detail": result.detail, "terminal": terminal},
        )
        return result.outcome.value
