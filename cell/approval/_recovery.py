"""What a restart of the approval service does with the requests it finds.

A request still pending waits on (or expires, when its time is up); whatever was approved or
executing turns `failed`, so an approval cannot execute twice across a crash (a drive command
that was executing is never sent again; whether it reached the drive, the drive board shows).
When a lease was running, its cycle may still run with nobody left to stop it: the service sends
a STOP first.
"""

from __future__ import annotations

import asyncio
import logging

from cell._approvaltypes import ApprovalState
from cell._feed import Feed
from cell._types import AuditEntryDraft, CellMode, CommandKind, SafetySnapshot
from cell.approval._approvalaudit import ApprovalAudit
from cell.approval._approvalstates import ApprovalStates
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._identity import Recorder
from cell.approval._store import ApprovalStore

log = logging.getLogger(__name__)

INTERRUPTED = "interrupted by a restart of the approval service; ask again"


async def recover(
    store: ApprovalStore, states: ApprovalStates, audit: ApprovalAudit, now_ns: int
) -> list[str]:
    """After a start: restore what may wait, expire what is late, fail what was underway.

    Returns the approvals whose lease was executing, whose cycle may still run.
    """
    for record in store.in_states([ApprovalState.PENDING]):
        if now_ns >= record.expires_at_ns:
            await states.expire(record)
        else:
            await audit.entry_quietly("approval.restored", "pending", record, record.request)
    interrupted_running: list[str] = []
    for record in store.in_states([ApprovalState.APPROVED, ApprovalState.EXECUTING]):
        failed = store.transition(
            record.approval_id,
            [record.state],
            ApprovalState.FAILED,
            reason=INTERRUPTED,
        )
        if failed is None:
            continue
        # A drive command runs no cycle: failing it is all (it is never sent again).
        if record.state is ApprovalState.EXECUTING and not record.request.action.drive_action:
            interrupted_running.append(record.approval_id)
        await audit.entry_quietly(
            "approval.abandoned",
            "failed",
            failed,
            failed.request,
            person=record.decided_by,
            extra={"previous_state": record.state.value, "reason": INTERRUPTED},
        )
    return interrupted_running


async def stop_after_restart(
    approval_ids: list[str],
    *,
    port: CommandPort,
    frames: FrameIssuer,
    safety: Feed[SafetySnapshot],
    record: Recorder,
) -> None:
    """Send a STOP for the leases a restart interrupted, and record how it went."""
    # The cycle of an interrupted lease may still run, with nobody left to stop it.
    frame = frames.frame("", "", "", safety.latest, CellMode.AUTO)
    try:
        result = await asyncio.wait_for(port.execute(CommandKind.STOP, frame), 5.0)
        outcome, detail = result.outcome.value, result.detail
    except Exception as err:
        outcome, detail = "failed", f"the stop could not be sent: {err!r}"
    log.warning("approval service restarted while a lease ran; stop: %s (%s)", outcome, detail)
    try:
        await record(
            AuditEntryDraft(
                action="approval.restart_stop",
                result=outcome,
                parameters={"detail": detail, "interrupted": approval_ids},
                cell_mode=safety.latest.mode.value,
                safety_revision=safety.latest.revision,
            )
        )
    except Exception as err:
        log.error("ledger entry approval.restart_stop failed: %s", err)
