"""Asking for a drive command on a person's behalf: only asking, never commanding a drive.

The console and the MES reach the cell's approvals only through the jobs service, so a drive's
enable, disable or fault reset is asked from here, as the robot fault reset is. The drive must
be one of the cell's (`[canopen] nodes`); the approval service checks the cell and the drive,
waits for a person's signature and only then sends the command to `gateways.canopen`, once.
"""

from __future__ import annotations

import asyncio
import logging

from cell import Actor, CapabilityError
from cell._approvaltypes import ApprovalAction, ApprovalRequest
from cell._drivetypes import DriveAction
from cell._jobtypes import Refusal, TransitionResult
from jobs._model import via_for
from jobs._ports import ApprovalPort

log = logging.getLogger(__name__)

ASK_TIMEOUT_S = 5.0

APPROVAL_ACTION = {
    DriveAction.ENABLE: ApprovalAction.DRIVE_ENABLE,
    DriveAction.DISABLE: ApprovalAction.DRIVE_DISABLE,
    DriveAction.FAULT_RESET: ApprovalAction.DRIVE_FAULT_RESET,
}
_WORDS = {
    DriveAction.ENABLE: "enable",
    DriveAction.DISABLE: "disable",
    DriveAction.FAULT_RESET: "fault reset",
}


class DriveActionAsker:
    """Files drive-command requests with the approval service for the person who asks."""

    def __init__(self, approvals: ApprovalPort, drives: tuple[str, ...]) -> None:
        self._approvals = approvals
        # The cell's drives by name, from its settings (`cell.drive_nodes`).
        self._drives = drives

    async def ask(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """File the request; the result in words and the approval id ("" when refused)."""
        if drive not in self._drives:
            known = ", ".join(self._drives) or "none configured"
            shown = drive if len(drive) <= 40 else drive[:40] + "..."
            detail = f"{shown!r} is not one of the cell's drives ({known})"
            return TransitionResult(Refusal.INVALID_REQUEST, detail, "drive"), ""
        request = ApprovalRequest(
            action=APPROVAL_ACTION[action],
            job_order_id="",
            program=0,
            runs=1,
            requester=actor,
            via=via_for(actor),
            parameters={"drive": drive},
        )
        words = f"drive {drive} {_WORDS[action]}"
        try:
            asked = await asyncio.wait_for(self._approvals.ask(request), ASK_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            log.warning("cannot ask for a %s: %s", words, err or "no answer in time")
            detail = "the approval service cannot be reached; try again"
            return TransitionResult(Refusal.UNABLE_TO_ACCEPT, detail), ""
        if not asked.accepted:
            return TransitionResult(Refusal.UNABLE_TO_ACCEPT, asked.reason), ""
        who = actor.person or actor.service
        log.info("%s asked by %s: approval %s", words, who, asked.approval_id)
        detail = f"{words} asked ({asked.approval_id}); it waits for a person's approval"
        return TransitionResult(Refusal.NONE, detail), asked.approval_id
