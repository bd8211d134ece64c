"""The approval service's entries in the ledger: each names the request it is about (its action,
program, runs, requester and state, and the safety state it was asked in) and the cell's state
when it is written."""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from typing import Any

from cell._approvaltypes import ApprovalRecord, ApprovalRequest
from cell._feed import Feed
from cell._types import AuditEntryDraft, SafetySnapshot

log = logging.getLogger(__name__)

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]


class ApprovalAudit:
    """Writes the approval service's ledger entries, with the safety state now."""

    def __init__(self, record: Recorder, safety: Feed[SafetySnapshot]) -> None:
        self._record = record
        self._safety = safety

    async def entry(
        self,
        action: str,
        result: str,
        record: ApprovalRecord | None,
        request: ApprovalRequest | None,
        *,
        person: str | None = None,
        extra: dict[str, object] | None = None,
    ) -> int:
        """Record an entry about a request; raises when the ledger does not take it.

        The person is the requester's unless named.
        """
        parameters: dict[str, Any] = {}
        if request is not None:
            parameters = {
                "action": request.action.value,
                "job_order_id": request.job_order_id,
                "program": request.program,
                "runs": request.runs,
                "via": request.via,
                "requester_service": request.requester.service,
                "requester_terminal": request.requester.terminal,
            }
            if request.action.drive_action:
                parameters["drive"] = request.drive
        if record is not None:
            parameters["state"] = record.state.value
            parameters["safety_ok_then"] = record.safety_then.ok
            parameters["robot_mode_then"] = record.robot_mode_then.value
        safety = self._safety.latest
        if person is None:
            person = request.requester.person if request is not None else ""
        return await self._record(
            AuditEntryDraft(
                action=action,
                result=result,
                person=person,
                parameters=parameters | (extra or {}),
                cell_mode=safety.mode.value,
                safety_revision=safety.revision,
                approval_id=record.approval_id if record else "",
            )
        )

    async def entry_quietly(
        self,
        action: str,
        result: str,
        record: ApprovalRecord | None,
        request: ApprovalRequest | None,
        *,
        person: str | None = None,
        extra: dict[str, object] | None = None,
    ) -> None:
        """Record an entry about a request; a ledger that does not take it is only logged."""
        try:
            await self.entry(action, result, record, request, person=person, extra=extra)
        except Exception as err:
            log.error("ledger entry %s failed: %s", action, err)

    async def plain_entry_quietly(
        self,
        action: str,
        result: str,
        person: str,
        parameters: dict[str, object],
        approval_id: str,
        safety: SafetySnapshot | None = None,
    ) -> None:
        """Record an entry with the given parameters only (no request's facts); a ledger that
        does not take it is only logged. `safety` is the state to name, when not the one now."""
        safety = safety or self._safety.latest
        try:
            await self._record(
                AuditEntryDraft(
                    action=action,
                    result=result,
                    person=person,
                    parameters=parameters,
                    cell_mode=safety.mode.value,
                    safety_revision=safety.revision,
                    approval_id=approval_id,
                )
            )
        except Exception as err:
            log.error("ledger entry %s failed: %s", action, err)
