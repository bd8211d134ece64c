"""What `/api/approvals` and `/api/leases` accept and return."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from cell._approvaltypes import ApprovalAction, ApprovalRecord, ApprovalState, LeaseInfo
from cell._types import SafetyReason, SafetySnapshot
from web._models import wall_time

Password = Annotated[
    str,
    Field(min_length=1, max_length=1024, description="Re-entered at signing; never stored."),
]
OptionalComment = Annotated[str, StringConstraints(strip_whitespace=True, max_length=2000)]
RequiredComment = Annotated[
    str, StringConstraints(strip_whitespace=True, min_length=1, max_length=2000)
]


class _Signing(BaseModel):
    # Fields the API does not know are ignored, never honoured: above all a `username`, since
    # the signer is always the person of the verified session.
    model_config = ConfigDict(frozen=True, extra="ignore", strict=True)


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ApproveIn(_Signing):
    """An approval: the approver's password again, and an optional comment."""

    password: Password
    comment: OptionalComment = ""


class RejectIn(_Signing):
    """A rejection: the password again and the reason, which is required."""

    password: Password
    comment: RequiredComment


class RevokeIn(_Signing):
    """Ending a cycle lease early: the password again and the reason, which is required."""

    password: Password
    comment: RequiredComment


class SafetySeenOut(_Response):
    """The safety state as it was seen at one moment."""

    ok: bool
    reasons: list[SafetyReason]
    revision: int


class ApprovalOut(_Response):
    """An approval request: what, who asked, and the safety state then and now."""

    id: str
    action: ApprovalAction
    state: ApprovalState
    job_id: str
    program: int
    runs: int
    drive: str | None = Field(
        default=None, description="The drive a drive action commands; null for the others."
    )
    requested_by: str = Field(description="The requester's user name (for the MES: its user).")
    requested_via: str = Field(description="`web`, `mes` or `cli`.")
    requested_at: datetime | None
    expires_at: datetime | None
    safety_then: SafetySeenOut = Field(description="When the request was made.")
    safety_now: SafetySeenOut = Field(description="The live safety state as this answer left.")
    decided_by: str | None
    decided_at: datetime | None
    meaning: str | None = Field(description="`approve` or `reject`, once signed.")
    comment: str | None
    reason: str | None = Field(description="Why it failed, expired or was refused, if it did.")


class LeaseOut(_Response):
    """A cycle lease in force: the program it may run, for how many cycles, until when."""

    id: str
    approval_id: str
    program: int
    cycles_allowed: int
    expires_at: datetime | None = Field(
        description="When it expires if nothing changes; time held is not counted, so while "
        "`held` this moves on."
    )
    holder: str
    held: bool = Field(default=False, description="The cycle is held through this lease.")
    cycles_done: int = Field(default=0, description="Cycles run under it so far.")


class LeaseRevokedOut(_Response):
    """A lease that was ended."""

    id: str
    revoked: bool
    reason: str


def safety_seen(snapshot: SafetySnapshot) -> SafetySeenOut:
    """The short form of a safety snapshot that an approver weighs."""
    return SafetySeenOut(ok=snapshot.ok, reasons=list(snapshot.reasons), revision=snapshot.revision)


def approval_out(record: ApprovalRecord, safety_now: SafetySnapshot) -> ApprovalOut:
    """A request as the approvals queue shows it."""
    request = record.request
    return ApprovalOut(
        id=record.approval_id,
        action=request.action,
        state=record.state,
        job_id=request.job_order_id,
        program=request.program,
        runs=request.runs,
        drive=request.drive or None,
        # A request from a service with no person behind it names the service instead.
        requested_by=request.requester.person or request.requester.service,
        requested_via=request.via,
        requested_at=wall_time(record.requested_at_ns),
        expires_at=wall_time(record.expires_at_ns),
        safety_then=safety_seen(record.safety_then),
        safety_now=safety_seen(safety_now),
        decided_by=record.decided_by or None,
        decided_at=wall_time(record.decided_at_ns),
        meaning=record.meaning or None,
        comment=record.comment or None,
        reason=record.reason or None,
    )


def lease_out(lease: LeaseInfo) -> LeaseOut:
    """A lease as the console lists it."""
    return LeaseOut(
        id=lease.lease_id,
        approval_id=lease.approval_id,
        program=lease.program,
        cycles_allowed=lease.cycles_allowed,
        expires_at=wall_time(lease.expires_at_ns),
        holder=lease.holder,
        held=lease.held,
        cycles_done=lease.cycles_done,
    )
