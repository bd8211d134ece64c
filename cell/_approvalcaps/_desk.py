"""The ApprovalDesk capability: the queue of requests, their history, signing them, and the
leases in force with their revocation, as the web console uses them.

The server adapts an `ApprovalDeskHandler`; the client returns frozen values. A refused
signature is a `Decision`, not an exception.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._approvalcaps._approvalwire import (
    decision_from_wire,
    decision_to_wire,
    lease_info_from_wire,
    lease_info_to_wire,
    record_from_wire,
    record_to_wire,
    signature_from_wire,
    signature_to_wire,
)
from cell._approvaltypes import ApprovalRecord, Decision, LeaseInfo, PendingApprovals, Signature
from cell._binding import HolderBinding, Recorder, minter_server
from cell._errors import rpc_call


class ApprovalDeskHandler(Protocol):
    """What an ApprovalDesk server delegates to."""

    async def pending(self) -> PendingApprovals:
        """The requests waiting for a signature, and the safety state now."""
        ...

    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request in any state; None when there is none."""
        ...

    async def history(self, limit: int) -> list[ApprovalRecord]:
        """The newest requests in any state, newest first."""
        ...

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Verify the signature and decide the request, or say why not."""
        ...

    async def leases(self) -> list[LeaseInfo]:
        """The leases in force."""
        ...

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on a person's signature."""
        ...


class ApprovalDeskServer(schema.approval.ApprovalDesk.Server):  # type: ignore[misc]
    """Serves an ApprovalDeskHandler as the ApprovalDesk capability of one holder (`binding`):
    every signature is recorded as given through that holder, whatever the caller says."""

    def __init__(self, handler: ApprovalDeskHandler, binding: HolderBinding) -> None:
        self._handler = handler
        self._binding = binding

    async def pending(self, _context: Any, **_: Any) -> None:
        """The queue and the safety state now."""
        queue = await self._handler.pending()
        out = _context.results.init("requests", len(queue.records))
        for slot, record in zip(out, queue.records, strict=True):
            record_to_wire(record, slot)
        _context.results.safetyNow = wire.safety_to_wire(queue.safety_now)

    async def get(self, approvalId: str, _context: Any, **_: Any) -> None:
        """One request."""
        record = await self._handler.get(str(approvalId))
        _context.results.found = record is not None
        if record is not None:
            record_to_wire(record, _context.results.init("record"))

    async def history(self, limit: int, _context: Any, **_: Any) -> None:
        """The newest requests."""
        records = await self._handler.history(int(limit))
        out = _context.results.init("records", len(records))
        for slot, record in zip(out, records, strict=True):
            record_to_wire(record, slot)

    async def sign(self, approvalId: str, signature: Any, _context: Any, **_: Any) -> None:
        """Verify and decide."""
        signed = dataclasses.replace(signature_from_wire(signature), via=self._binding.holder)
        decision = await self._handler.sign(str(approvalId), signed)
        decision_to_wire(decision, _context.results.init("decision"))

    async def leases(self, _context: Any, **_: Any) -> None:
        """The leases in force."""
        leases = await self._handler.leases()
        out = _context.results.init("leases", len(leases))
        for slot, info in zip(out, leases, strict=True):
            lease_info_to_wire(info, slot)

    async def revokeLease(self, leaseId: str, signature: Any, _context: Any, **_: Any) -> None:
        """End a lease on a signature."""
        signed = dataclasses.replace(signature_from_wire(signature), via=self._binding.holder)
        done, reason = await self._handler.revoke_lease(str(leaseId), signed)
        _context.results.done = done
        _context.results.reason = reason


def approval_desk_minter(handler: ApprovalDeskHandler, record: Recorder) -> Any:
    """The ApprovalDeskMinter the approval service exports: one ApprovalDesk per holder."""
    return minter_server(
        schema.approval.ApprovalDeskMinter,
        lambda holder: ApprovalDeskServer(handler, HolderBinding("approvalDesk", holder, record)),
    )


class ApprovalDeskClient:
    """The approval desk, as the web console uses it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def pending(self) -> list[ApprovalRecord]:
        """Every request still waiting for a signature, oldest first."""
        return list((await self.pending_with_safety()).records)

    @rpc_call
    async def pending_with_safety(self) -> PendingApprovals:
        """The queue and the safety state the approval service sees now ("safety now")."""
        response = await self._cap.pending()
        return PendingApprovals(
            records=tuple(record_from_wire(r) for r in response.requests),
            safety_now=wire.safety_from_wire(response.safetyNow),
        )

    @rpc_call
    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request in any state; None when there is no such request."""
        response = await self._cap.get(approval_id)
        return record_from_wire(response.record) if response.found else None

    @rpc_call
    async def history(self, limit: int = 100) -> list[ApprovalRecord]:
        """The newest requests in any state, newest first."""
        response = await self._cap.history(max(0, min(limit, 0xFFFFFFFF)))
        return [record_from_wire(r) for r in response.records]

    @rpc_call
    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Sign a request; the service verifies the password and the role itself."""
        call = self._cap.sign_request()
        call.approvalId = approval_id
        signature_to_wire(signature, call.signature)
        response = await call.send()
        return decision_from_wire(response.decision)

    @rpc_call
    async def leases(self) -> list[LeaseInfo]:
        """The cycle leases in force."""
        response = await self._cap.leases()
        return [lease_info_from_wire(info) for info in response.leases]

    @rpc_call
    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on a person's signature: (done, reason)."""
        call = self._cap.revokeLease_request()
        call.leaseId = lease_id
        signature_to_wire(signature, call.signature)
        response = await call.send()
        return bool(response.done), str(response.reason)
