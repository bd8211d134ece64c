"""What the console needs from other services, as Protocols: the cell's client facades fit them,
and tests hand in in-memory fakes with the same methods.

Every method may raise `cell.CapabilityError` when its service is down or restarting; the app
turns that into one 503 answer (see `web._errors`).
"""

from __future__ import annotations

from typing import Protocol

from cell._alarmtypes import (
    ActionResult,
    AlarmAction,
    AlarmInfo,
    AlarmKpis,
    JournalEntry,
    JournalQuery,
)
from cell._approvaltypes import (
    AdminResult,
    ApprovalRecord,
    Decision,
    LeaseInfo,
    LoginResult,
    Role,
    Session,
    Signature,
    UserListing,
)
from cell._audittypes import AuditQuery, AuditRecord, AuditVerdict
from cell._drivetypes import DriveAction
from cell._jobtypes import JobOrder, JobStatus, Transition, TransitionResult
from cell._types import Actor, CommandResult


class IdentityPort(Protocol):
    """Logs people in with their own credentials and vouches for their sessions."""

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Verify the credentials (the identity service does, never the web) and open a session.

        `source` is where the attempt came from (`http:<address>`): the identity service counts
        failed logins per source and refuses a locked one with `retry_after_s` set.
        """
        ...

    async def check(self, token: str, touch: bool = True) -> Session | None:
        """The session behind a token, or None when it is not valid.

        With `touch` (the default) the check refreshes the session's inactivity expiry; a
        background reader such as the event stream passes False so it does not keep it alive.
        """
        ...

    async def logout(self, token: str) -> None:
        """End the session; idempotent."""
        ...


class UserAdminPort(Protocol):
    """Relays an administrator's user management; every call carries the admin's own session
    token, and the identity service checks it (valid, role admin) and the guard rails itself."""

    async def list_users(self, admin_token: str) -> UserListing:
        """Every user, by name."""
        ...

    async def add_user(
        self, admin_token: str, username: str, roles: frozenset[Role], password: str
    ) -> AdminResult:
        """Create an enabled user with an initial password."""
        ...

    async def reset_password(self, admin_token: str, username: str, password: str) -> AdminResult:
        """Give a user a new password; their sessions end."""
        ...

    async def disable(self, admin_token: str, username: str) -> AdminResult:
        """Disable a user; their sessions end."""
        ...

    async def enable(self, admin_token: str, username: str) -> AdminResult:
        """Let a disabled user log in again."""
        ...

    async def set_roles(
        self, admin_token: str, username: str, roles: frozenset[Role]
    ) -> AdminResult:
        """Replace a user's roles."""
        ...


class ApprovalDeskPort(Protocol):
    """Lists approval requests and takes people's signatures on them."""

    async def pending(self) -> list[ApprovalRecord]:
        """Every request still waiting for a signature."""
        ...

    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request in whatever state it is, or None when there is no such request."""
        ...

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Sign a request; the service re-verifies the password itself."""
        ...

    async def leases(self) -> list[LeaseInfo]:
        """The cycle leases in force."""
        ...

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on a person's signature: (done, reason)."""
        ...


class JobOrdersPort(Protocol):
    """Submits and steers job orders on behalf of the person named in each call."""

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store a job order, or store and start it."""
        ...

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Change a stored job order."""
        ...

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str = ""
    ) -> TransitionResult:
        """Every other ISA-95 transition (start, pause, stop, ...)."""
        ...

    async def list(self) -> list[JobStatus]:
        """Every job order the service holds."""
        ...

    async def get(self, job_order_id: str) -> JobStatus | None:
        """One job order, or None when there is none with that id."""
        ...

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """The cell was stopped from outside the jobs service (the console's cell Stop): the
        job it ran goes Interrupted/Suspended, saying who stopped it."""
        ...

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Ask for a robot fault reset behind approval; the result and the approval id."""
        ...

    async def request_drive_action(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """Ask for a drive's enable, disable or fault reset behind approval; the result and the
        approval id."""
        ...


class StopPort(Protocol):
    """Asks the PLC gateway for a normal cycle stop (not an e-stop) through the console's own
    grant; it never waits for an approval, and the gateway ledgers it with the actor's person."""

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Stop the cycle; the outcome is the gateway's."""
        ...


class AlarmsPort(Protocol):
    """Reads alarms, the journal and the KPIs, and relays a person's alarm actions."""

    async def active(self) -> list[AlarmInfo]:
        """The alarm list: highest priority first, then oldest."""
        ...

    async def journal(self, query: JournalQuery) -> list[JournalEntry]:
        """Search the alarm journal, oldest first."""
        ...

    async def kpis(self, from_ns: int, to_ns: int) -> AlarmKpis:
        """The KPIs over a window; zeros mean the last 24 h."""
        ...

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
        session_token: str = "",
    ) -> ActionResult:
        """Ask the alarm service for an action; it checks the session and role again."""
        ...


class AuditPort(Protocol):
    """Searches and verifies the audit ledger; it grants no write."""

    async def search(self, query: AuditQuery) -> list[AuditRecord]:
        """Stored entries matching every filter of the query, newest first."""
        ...

    async def verify(self) -> AuditVerdict:
        """Check the ledger's whole keyed hash chain (slow on a large ledger)."""
        ...
