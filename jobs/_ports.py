"""What the jobs service needs from the outside world, as the narrowest protocols it can use.

In production these are the typed facades of `cell` (ApprovalRequestsClient, StopClient, the
ledger writer); tests hand in fakes with the same methods.
"""

from __future__ import annotations

from typing import Protocol

from cell import Actor, AuditEntryDraft, CommandResult
from cell._approvaltypes import ApprovalRecord, ApprovalRequest, LeaseState


class LeasePort(Protocol):
    """A cycle lease: run the approved program once, hold, resume, finish, keep it alive."""

    async def run(self) -> CommandResult:
        """Select the program and start it; at most once per lease."""
        ...

    async def hold(self) -> CommandResult:
        """Hold the running cycle."""
        ...

    async def resume(self) -> CommandResult:
        """Resume the held cycle."""
        ...

    async def finish(self) -> CommandResult:
        """Stop the cycle and end the lease."""
        ...

    async def keep_alive(self) -> bool:
        """The holder lives (at least every second); False once the lease is dead."""
        ...

    async def state(self) -> LeaseState:
        """Whether the lease still grants anything, and why not."""
        ...


class GrantPort(Protocol):
    """A decided request: a lease when approved, else the reason."""

    @property
    def granted(self) -> bool:
        """Whether it was approved and a lease minted."""
        ...

    @property
    def reason(self) -> str:
        """Why not, or how it was decided."""
        ...

    @property
    def lease(self) -> LeasePort | None:
        """The lease, when granted."""
        ...


class TicketPort(Protocol):
    """One approval request, as its requester follows it."""

    async def status(self) -> ApprovalRecord:
        """The request as it stands."""
        ...

    async def lease(self) -> GrantPort:
        """Wait until the request is decided."""
        ...

    async def cancel(self) -> None:
        """Withdraw the request."""
        ...


class AskPort(Protocol):
    """The answer to a request: accepted with an id and a ticket, or refused with the reason."""

    @property
    def accepted(self) -> bool:
        """Whether the request was recorded."""
        ...

    @property
    def reason(self) -> str:
        """Why it was refused."""
        ...

    @property
    def approval_id(self) -> str:
        """The request's id."""
        ...

    @property
    def ticket(self) -> TicketPort | None:
        """The handle to follow it, when accepted."""
        ...


class ApprovalPort(Protocol):
    """Where the sequencer asks for approval (ApprovalRequestsClient in production)."""

    async def ask(self, request: ApprovalRequest) -> AskPort:
        """Ask; nothing runs until a person signs."""
        ...

    async def ticket(self, approval_id: str) -> TicketPort | None:
        """Follow a request asked before a restart again; None when it is not known."""
        ...


class StopPort(Protocol):
    """The cell's normal cycle stop: never needs approval, never waits, idempotent."""

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Stop the cycle."""
        ...


class AuditRecorder(Protocol):
    """Appends one entry to the ledger; raises when the ledger cannot take it."""

    async def __call__(self, draft: AuditEntryDraft) -> int:
        """Append; returns the entry's sequence number."""
        ...
