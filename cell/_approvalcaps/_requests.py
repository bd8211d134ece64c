"""The ApprovalRequests capability and its tickets: asking for approval, as the jobs service
does, and following a request until it is decided (granted with a CycleLease, or not).

Servers adapt an `ApprovalRequestsHandler` and its `TicketHandler`s; clients return frozen values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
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
from cell._binding import HolderBinding, Recorder, minter_server, via_of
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
    """Serves an ApprovalRequestsHandler as the ApprovalRequests capability of one holder.

    The requester's service is the holder's (or one it relays for), from the grant. `via` says
    which service a request came through: a relay (the jobs service, asking on behalf of the web
    and the MES gateway, which hold its JobOrders) names one of the services it relays for; any
    other holder's requests are labelled by the holder. A request that names another service,
    or a `via` the holder may not give, is refused and ledgered."""

    def __init__(self, handler: ApprovalRequestsHandler, binding: HolderBinding) -> None:
        self._handler = handler
        self._binding = binding

    async def _bound(self, request: ApprovalRequest) -> ApprovalRequest | str:
        binding = self._binding
        requester = await binding.bind(request.requester, "ask")
        if isinstance(requester, str):
            return requester
        if requester.service == binding.holder and binding.relays_for:
            allowed = sorted({via_of(service) for service in binding.relays_for})
        else:
            allowed = [via_of(requester.service)]
        via = request.via or (allowed[0] if len(allowed) == 1 else "")
        if via not in allowed:
            return await binding.forged(requester, "ask", f"via {request.via}")
        return dataclasses.replace(request, requester=requester, via=via)

    async def ask(self, request: Any, _context: Any, **_: Any) -> None:
        """Check and record a request."""
        bound = await self._bound(request_from_wire(request))
        if isinstance(bound, str):
            _context.results.accepted = False
            _context.results.reason = bound
            return
        outcome = await self._handler.ask(bound)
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


def approval_requests_minter(
    handler: ApprovalRequestsHandler, record: Recorder, relays: Callable[[str], frozenset[str]]
) -> Any:
    """The ApprovalRequestsMinter the approval service exports: one ApprovalRequests per holder,
    which may name as the requester's service itself or one of `relays(holder)`."""
    return minter_server(
        schema.approval.ApprovalRequestsMinter,
        lambda holder: ApprovalRequestsServer(
            handler,
            HolderBinding("approvalRequests", holder, record, relays_for=relays(holder)),
        ),
    )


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
