"""`/api/approvals`: the queue, and signing a request as the logged-in person.

The signer is always the session's user; the approval service re-verifies the password, applies
four-eyes and the role rules, and re-checks safety itself. The web only relays and reports.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from cell._approvaltypes import ApprovalRecord, ApprovalState, Decision, Signature
from web._approvalmodels import ApprovalOut, ApproveIn, RejectIn, approval_out
from web._auth import Caller, CallerDep
from web._console import Console, ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, Responses, answer
from web._seatroutes import SeatDep

router = APIRouter(prefix="/api/approvals", tags=["approvals"], responses=COMMON_RESPONSES)

_SIGN_RESPONSES: Responses = {
    403: answer("Refused because of who signs: password, role, four-eyes, or not said why."),
    404: answer("No approval request with that id."),
    409: answer("Refused because of the request: it is no longer pending, or has expired."),
}


@router.get("", response_model=list[ApprovalOut])
async def list_approvals(
    console: ConsoleDep,
    state: Annotated[
        Literal["pending"], Query(description="Only pending requests can be listed.")
    ] = "pending",
) -> list[ApprovalOut]:
    """Requests waiting for a signature, with the safety state then and now."""
    records = await console.approvals.pending()
    now = console.safety.latest
    return [approval_out(record, now) for record in records]


@router.get(
    "/{approval_id}", response_model=ApprovalOut, responses={404: answer("No such request.")}
)
async def read_approval(approval_id: str, console: ConsoleDep) -> ApprovalOut:
    """One request in whatever state it is."""
    record = await console.approvals.get(approval_id)
    if record is None:
        raise ApiError(404, f"no approval request {approval_id!r}")
    return approval_out(record, console.safety.latest)


@router.post(
    "/{approval_id}/approve",
    response_model=ApprovalOut,
    responses=_SIGN_RESPONSES,
    # Approving leads straight to motion: it needs the control seat (see web._seat).
    dependencies=[SeatDep],
)
async def approve(
    approval_id: str, body: ApproveIn, caller: CallerDep, console: ConsoleDep
) -> ApprovalOut:
    """Approve with your password (and an optional comment); executes once approved."""
    return await _sign(console, caller, approval_id, "approve", body.password, body.comment)


@router.post("/{approval_id}/reject", response_model=ApprovalOut, responses=_SIGN_RESPONSES)
async def reject(
    approval_id: str, body: RejectIn, caller: CallerDep, console: ConsoleDep
) -> ApprovalOut:
    """Reject with your password and a comment saying why (required)."""
    return await _sign(console, caller, approval_id, "reject", body.password, body.comment)


async def _sign(
    console: Console, caller: Caller, approval_id: str, meaning: str, password: str, comment: str
) -> ApprovalOut:
    signature = Signature(
        username=caller.session.username,
        password=password,
        meaning=meaning,
        comment=comment,
        terminal=caller.terminal,
    )
    decision = await console.approvals.sign(approval_id, signature)
    record = decision.record or await console.approvals.get(approval_id)
    if not decision.accepted:
        raise _refusal(console, approval_id, decision, record)
    if record is None:
        raise ApiError(
            502, "the signature was accepted, but the approval service no longer shows the request"
        )
    return approval_out(record, console.safety.latest)


def _refusal(
    console: Console, approval_id: str, decision: Decision, record: ApprovalRecord | None
) -> ApiError:
    reason = decision.reason or "the approval service refused the signature"
    if record is None:
        return ApiError(404, decision.reason or f"no approval request {approval_id!r}")
    # The Decision does not say whether it was about the signer or the request, so read it off
    # the record: a request no longer pending or past its expiry is a conflict; anything else
    # (password, role, four-eyes, and unsafe too, which the record cannot show) is a 403.
    expired = 0 < record.expires_at_ns <= console.clock.wall_ns()
    if record.state is not ApprovalState.PENDING or expired:
        return ApiError(409, reason, extra={"state": record.state.value})
    return ApiError(403, reason)
