"""`POST /api/cell/fault-reset`: ask for a robot fault reset, behind a second person's approval.

A fault reset clears the robot controller's fault (FAULT_RESET), never a safety stop: the safety
PLC's latch is cleared only by the physical reset button at the cell. The console only asks,
through the jobs service; the approval service checks the cell (a fault to reset, safety ok,
AUTO, no latched alarm), waits for another person's signature on the approvals page, and then
sends the reset once. A job the fault interrupted resumes only after its own fresh approval.
"""

from __future__ import annotations

from fastapi import APIRouter, status
from pydantic import BaseModel, ConfigDict, Field

from web._auth import CallerDep
from web._console import ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, Responses, answer

router = APIRouter(prefix="/api/cell", tags=["cell"], responses=COMMON_RESPONSES)


class FaultResetOut(BaseModel):
    """The request filed: it waits for a second person on the approvals page."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    approval_id: str = Field(description="The approval request to sign on the approvals page.")
    detail: str


_RESPONSES: Responses = {
    409: answer("The cell cannot take it now (no fault to reset, not safe, a latched alarm)."),
}


@router.post(
    "/fault-reset",
    response_model=FaultResetOut,
    status_code=status.HTTP_202_ACCEPTED,
    responses=_RESPONSES,
)
async def request_fault_reset(caller: CallerDep, console: ConsoleDep) -> FaultResetOut:
    """Ask for a robot fault reset; a second person approves it before it is sent."""
    result, approval_id = await console.jobs.request_fault_reset(caller.actor)
    if not result.ok or not approval_id:
        raise ApiError(409, result.detail or "the fault reset was not accepted")
    return FaultResetOut(approval_id=approval_id, detail=result.detail)
