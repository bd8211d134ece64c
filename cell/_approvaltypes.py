"""Identity and operator approval: the values that cross process boundaries."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from cell._types import Actor, SafetySnapshot


class Role(enum.Enum):
    """What a user may do; `mes` is the machine role of the plant MES."""

    VIEWER = "viewer"
    OPERATOR = "operator"
    SUPERVISOR = "supervisor"
    ADMIN = "admin"
    MES = "mes"


@dataclass(frozen=True, slots=True)
class Session:
    """A logged-in person as the identity service vouches for it."""

    username: str
    roles: frozenset[Role]
    token: str
    expires_at_ns: int


@dataclass(frozen=True, slots=True)
class LoginResult:
    """The answer to a login: a session, or a reason that reveals nothing to a guesser."""

    ok: bool
    reason: str = ""
    session: Session | None = None


class ApprovalAction(enum.Enum):
    """What can be asked for."""

    RUN_PROGRAM = "run_program"
    RESUME_AFTER_TRIP = "resume_after_trip"
    FAULT_RESET = "fault_reset"
    DRIVE_ENABLE = "drive_enable"


class ApprovalState(enum.Enum):
    """Where a request stands. Only `approved` can be executed, and only once."""

    PENDING = "pending"
    APPROVED = "approved"
    REJECTED = "rejected"
    EXPIRED = "expired"
    CANCELLED = "cancelled"
    EXECUTED = "executed"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class ApprovalRequest:
    """What a requester asks to be approved."""

    action: ApprovalAction
    job_order_id: str
    program: int
    runs: int
    requester: Actor
    via: str  # "web", "mes" or "cli"


@dataclass(frozen=True, slots=True)
class ApprovalRecord:
    """A request as the approval service keeps it."""

    approval_id: str
    request: ApprovalRequest
    state: ApprovalState
    requested_at_ns: int
    expires_at_ns: int
    safety_then: SafetySnapshot
    decided_by: str = ""
    decided_at_ns: int = 0
    meaning: str = ""
    comment: str = ""
    reason: str = ""  # why it failed, expired or was refused at execution


@dataclass(frozen=True, slots=True)
class Signature:
    """A person's signature; the password is re-entered at signing and never stored."""

    username: str
    password: str
    meaning: str  # "approve" or "reject"
    comment: str = ""
    terminal: str = ""


@dataclass(frozen=True, slots=True)
class Decision:
    """The outcome of a signing attempt."""

    accepted: bool
    reason: str
    record: ApprovalRecord | None = None


@dataclass(frozen=True, slots=True)
class LeaseInfo:
    """A cycle lease in force."""

    lease_id: str
    approval_id: str
    program: int
    cycles_allowed: int
    expires_at_ns: int
    holder: str


@dataclass(frozen=True, slots=True)
class LeaseState:
    """Whether a cycle lease still grants anything, and why not."""

    alive: bool
    reason: str
    cycles_allowed: int
    expires_at_ns: int
