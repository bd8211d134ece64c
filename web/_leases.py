"""`/api/leases`: the cycle leases in force, and ending one early on a person's signature."""

from __future__ import annotations

from fastapi import APIRouter

from cell._approvaltypes import Signature
from web._approvalmodels import LeaseOut, LeaseRevokedOut, RevokeIn, lease_out
from web._auth import CallerDep
from web._console import ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, answer

router = APIRouter(prefix="/api/leases", tags=["leases"], responses=COMMON_RESPONSES)


@router.get("", response_model=list[LeaseOut])
async def list_leases(console: ConsoleDep) -> list[LeaseOut]:
    """Every cycle lease in force."""
    return [lease_out(lease) for lease in await console.approvals.leases()]


@router.post(
    "/{lease_id}/revoke",
    response_model=LeaseRevokedOut,
    responses={
        403: answer("Refused: your password or role, or the approval service's reason."),
        404: answer("No lease in force with that id."),
    },
)
async def revoke_lease(
    lease_id: str, body: RevokeIn, caller: CallerDep, console: ConsoleDep
) -> LeaseRevokedOut:
    """End a lease now, with your password and a reason; no further cycle runs under it."""
    signature = Signature(
        username=caller.session.username,
        password=body.password,
        meaning="revoke",
        comment=body.comment,
        terminal=caller.terminal,
    )
    done, reason = await console.approvals.revoke_lease(lease_id, signature)
    if done:
        return LeaseRevokedOut(id=lease_id, revoked=True, reason=reason)
    if all(lease.lease_id != lease_id for lease in await console.approvals.leases()):
        raise ApiError(404, reason or f"no lease in force with id {lease_id!r}")
    raise ApiError(403, reason or "the approval service refused to revoke the lease")
