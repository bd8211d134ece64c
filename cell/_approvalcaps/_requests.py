"""The ApprovalRequests capability and its tickets: asking for approval, as the jobs service
does, and following a request until it is decided (granted with a CycleLease, or not).

Servers adapt an `ApprovalRequestsHandler` and its `TicketHandler`s; clients return frozen values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from cell import _schema as schema
from cell._approvalcaps._approvalwire import (
    record_from_wire,
    record_to_wire,
    request_from_wire,
    request_to_wire,
)
from cell._approvalcaps._lease import CycleLeaseClient, CycleLeaseServer, LeaseGrant, LeaseOffer
from cell._approvaltypes import ApprovalRecord, ApprovalRequest
from cell._errors import rpc_call


class TicketHandler(Protocol):
    """What an ApprovalTicket server delegates to: one request, followed by its requester."""

    async def status(self) -> ApprovalRecord:
        """The request as it stands."""
        ...

    async def lease(self) -> LeaseOffer:
        """Wait until the request is decided; the lease when approved."""
        ...

    async def cancel(self) -> None:
        """Withdraw the request."""
        ...


@dataclass(frozen=True)
class AskOutcome:
    """The server side of an answer to `ask`."""

    accepted: bool
    reason: str
    approval_id: str = ""
    ticket: TicketHandler | None = None


class ApprovalRequestsHandler(Protocol):
    """What an ApprovalRequests server delegates to."""

    async def ask(self, request: ApprovalRequest) -> AskOutcome:
        """Check and record a request."""
        ...

    async def ticket(self, approval_id: str) -> TicketHandler | None:
        """A ticket for an existing request; None when there is none."""
        ...


class ApprovalTicketServer(schema.approval.ApprovalTicket.Server):  # type: ignore[misc]
    """Serves one ticket handler as an ApprovalTicket capability."""

    def __init__(self, ticket: TicketHandler) -> None:
        self._ticket = ticket

    async def status(self, _context: Any, **_: Any) -> None:
        """The request as it stands."""
        record_to_wire(await self._ticket.status(), _context.results.init("record"))

    async def lease(self, _context: Any, **_: Any) -> None:
        """Wait for the decision."""
        offer = await self._ticket.lease()
        _context.results.granted = offer.granted and offer.lease is not None
        _context.results.reason = offer.reason
        if offer.granted and offer.lease is not None:
            _context.results.lease = CycleLeaseServer(offer.lease)

    async def cancel(self, **_: Any) -> None:
        """Withdraw the request."""
        await self._ticket.cancel()


class ApprovalRequestsServer(schema.approval.ApprovalRequests.Server):  # type: ignore[misc]
    """Serves an ApprovalRequestsHandler as the ApprovalRequests capability."""

    def __init__(self, handler: ApprovalRequestsHandler) -> None:
        self._handler = handler

    async def ask(self, request: Any, _context: Any, **_: Any) -> None:
        """Check and record a request."""
        outcome = await self._handler.ask(request_from_wire(request))
        _context.results.accepted = outcome.accepted
        _context.results.reason = outcome.reason
        _context.results.approvalId = outcome.approval_id
        if outcome.ticket is not None:
            _context.results.ticket = ApprovalTicketServer(outcome.ticket)

    async def ticket(self, approvalId: str, _context: Any, **_: Any) -> None:
        """A fresh ticket for an earlier request."""
        handler = await self._handler.ticket(str(approvalId))
        _context.results.found = handler is not None
        if handler is not None:
            _context.results.ticket = ApprovalTicketServer(handler)


class ApprovalTicketClient:
    """One request, as its requester follows it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def status(self) -> ApprovalRecord:
        """The request as it stands."""
        return record_from_wire((await self._cap.status()).record)

    @rpc_call
    async def lease(self) -> LeaseGrant:
        """Wait until the request is decided; the lease when it was approved."""
        response = await self._cap.lease()
        if response.granted:
            return LeaseGrant(True, str(response.reason), CycleLeaseClient(response.lease))
        return LeaseGrant(False, str(response.reason), None)

    @rpc_call
    async def cancel(self) -> None:
        """Withdraw the request (pending, or approved and not yet run)."""
        await self._cap.cancel()


@dataclass(frozen=True)
class AskResult:
    """The answer to a request: accepted with an id and a ticket, or refused with the reason."""

    accepted: bool
    reason: str
    approval_id: str
    ticket: ApprovalTicketClient | None


class ApprovalRequestsClient:
    """Asking for approval, as the jobs service does."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def ask(self, request: ApprovalRequest) -> AskResult:
        """Ask; the service checks the program, the runs and the requester's role."""
        call = self._cap.ask_request()
        request_to_wire(request, call.request)
        response = await call.send()
        ticket = ApprovalTicketClient(response.ticket) if response.accepted else None
        return AskResult(
            bool(response.accepted), str(response.reason), str(response.approvalId), ticket
        )

    @rpc_call
    async def ticket(self, approval_id: str) -> ApprovalTicketClient | None:
        """A fresh ticket for a request asked earlier; None when there is no such request."""
        response = await self._cap.ticket(approval_id)
        return ApprovalTicketClient(response.ticket) if response.found else None
