"""Asking for a robot fault reset on a person's behalf: only asking, never resetting.

The console and the MES reach the cell's approvals only through the jobs service, so a fault
reset is asked from here; the approval service checks the cell, waits for a second person's
signature and only then sends FAULT_RESET (the robot controller's fault, never a safety reset).
A job the fault interrupted resumes only after its own fresh approval.
"""

from __future__ import annotations

import asyncio
import logging

from cell import Actor, CapabilityError
from cell._approvaltypes import ApprovalAction, ApprovalRequest
from cell._jobtypes import Refusal, TransitionResult
from jobs._model import via_for
from jobs._ports import ApprovalPort

log = logging.getLogger(__name__)

ASK_TIMEOUT_S = 5.0


class FaultResetAsker:
    """Files fault-reset requests with the approval service for the person who asks."""

    def __init__(self, approvals: ApprovalPort) -> None:
        self._approvals = approvals

    async def ask(self, actor: Actor) -> tuple[TransitionResult, str]:
        """File the request; the result in words and the approval id ("" when refused)."""
        request = ApprovalRequest(
            action=ApprovalAction.FAULT_RESET,
            job_order_id="",
            program=0,
            runs=1,
            requester=actor,
            via=via_for(actor),
        )
        try:
            asked = await asyncio.wait_for(self._approvals.ask(request), ASK_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            log.warning("cannot ask for a fault reset: %s", err or "no answer in time")
            detail = "the approval service cannot be reached; try again"
            return TransitionResult(Refusal.UNABLE_TO_ACCEPT, detail), ""
        if not asked.accepted:
            return TransitionResult(Refusal.UNABLE_TO_ACCEPT, asked.reason), ""
        who = actor.person or actor.service
        log.info("fault reset asked by %s: approval %s", who, asked.approval_id)
        detail = f"fault reset asked ({asked.approval_id}); it waits for a second person"
        return TransitionResult(Refusal.NONE, detail), asked.approval_id
