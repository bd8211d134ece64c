"""Identity and operator approval: the values that cross process boundaries."""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field

from cell._types import Actor, RobotMode, SafetySnapshot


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
    # Set when a failed-login limit refused the attempt: the seconds until this source may try.
    retry_after_s: int = 0


class ApprovalAction(enum.Enum):
    """What can be asked for."""

    RUN_PROGRAM = "run_program"
    RESUME_AFTER_TRIP = "resume_after_trip"
    FAULT_RESET = "fault_reset"
    DRIVE_ENABLE = "drive_enable"
    DRIVE_DISABLE = "drive_disable"
    DRIVE_FAULT_RESET = "drive_fault_reset"

    @property
    def drive_action(self) -> bool:
        """True for the actions that command one drive (its name in the parameters)."""
        return self in _DRIVE_ACTIONS


_DRIVE_ACTIONS = frozenset(
    {ApprovalAction.DRIVE_ENABLE, ApprovalAction.DRIVE_DISABLE, ApprovalAction.DRIVE_FAULT_RESET}
)


class ApprovalState(enum.Enum):
    """Where a request stands. Only `approved` can be executed, and only once."""

    PENDING = "pending"
    APPROVED = "approved"
    REJECTED = "rejected"
    EXPIRED = "expired"
    CANCELLED = "cancelled"
    EXECUTED = "executed"
    FAILED = "failed"
    # Written durably before the first command is sent; a restart turns it into `failed`.
    EXECUTING = "executing"

    @property
    def decided(self) -> bool:
        """True once a request is no longer waiting for a signature."""
        return self is not ApprovalState.PENDING


@dataclass(frozen=True, slots=True)
class ApprovalRequest:
    """What a requester asks to be approved."""

    action: ApprovalAction
    job_order_id: str
    program: int
    runs: int
    requester: Actor
    via: str  # "web", "mes" or "cli"
    # What the action needs besides the program: {"drive": NAME} for the drive actions.
    parameters: Mapping[str, str] = field(default_factory=dict)

    @property
    def drive(self) -> str:
        """The drive a drive action commands ("" for the other actions)."""
        return self.parameters.get("drive", "")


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
    robot_mode_then: RobotMode = RobotMode.DISCONNECTED
    decided_terminal: str = ""


@dataclass(frozen=True, slots=True)
class Signature:
    """A person's signature; the password is re-entered at signing and never stored."""

    username: str
    password: str
    meaning: str  # "approve" or "reject"
    comment: str = ""
    terminal: str = ""
    # The service the signature came through: the desk's holder, from the grant (never the wire).
    via: str = ""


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
    approver: str = ""
    cycles_done: int = 0
    started: bool = False
    # Held through the lease: the lifetime stands still and `expires_at_ns` moves on.
    held: bool = False


@dataclass(frozen=True, slots=True)
class LeaseState:
    """Whether a cycle lease still grants anything, and why not."""

    alive: bool
    reason: str
    cycles_allowed: int
    expires_at_ns: int
    cycles_done: int = 0
    started: bool = False
    lease_id: str = ""
    approval_id: str = ""


@dataclass(frozen=True, slots=True)
class PendingApprovals:
    """The approval queue with the safety state the approval service sees now."""

    records: tuple[ApprovalRecord, ...]
    safety_now: SafetySnapshot


@dataclass(frozen=True, slots=True)
class UserInfo:
    """A user as an administrator sees it; never the password hash."""

    username: str
    roles: frozenset[Role]
    disabled: bool
    created_at_ns: int
    updated_at_ns: int


class AdminRefusal(enum.Enum):
    """Why the identity service did not carry out an administrator's user-management call."""

    NOT_LOGGED_IN = "not_logged_in"  # the admin token is not a valid session
    NOT_ADMIN = "not_admin"  # a valid session without the admin role
    UNKNOWN_USER = "unknown_user"
    USER_EXISTS = "user_exists"
    INVALID = "invalid"  # a user name, role list or password breaks the rules; see `field`
    SELF_LOCKOUT = "self_lockout"  # disabling oneself or taking away one's own admin role
    LAST_ADMIN = "last_admin"  # the last enabled admin would be disabled or demoted


@dataclass(frozen=True, slots=True)
class AdminResult:
    """The answer to a user-management call: done, or refused with a typed reason."""

    done: bool
    reason: str = ""
    refusal: AdminRefusal | None = None
    field: str = ""  # with INVALID: `username`, `roles` or `password`
    user: UserInfo | None = None  # the user as it stands after the change
    sessions_ended: int = 0


@dataclass(frozen=True, slots=True)
class UserListing:
    """The answer to listing users: every user when allowed, or the refusal."""

    result: AdminResult
    users: tuple[UserInfo, ...] = ()
