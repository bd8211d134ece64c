"""The approval service process, for now: it holds CellCommand and grants nothing.

Requests are refused with a clear reason until approvals are built (issue 3), so nothing can
move: the worst any caller can do is ask and be told no.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator
from typing import Any

from cell import _schema as schema
from cell._runtime import Exports, ServiceContext

log = logging.getLogger(__name__)

NOT_YET = "operator approval is not available in this version; nothing was approved"


class _Desk(schema.approval.ApprovalDesk.Server):  # type: ignore[misc]
    async def pending(self, _context: Any, **_: Any) -> None:
        _context.results.init("requests", 0)

    async def sign(self, approvalId: str, signature: Any, _context: Any, **_: Any) -> None:
        decision = _context.results.init("decision")
        decision.accepted = False
        decision.reason = NOT_YET

    async def leases(self, _context: Any, **_: Any) -> None:
        _context.results.init("leases", 0)

    async def revokeLease(self, leaseId: str, signature: Any, _context: Any, **_: Any) -> None:
        _context.results.done = False
        _context.results.reason = "no lease with that id"


class _Requests(schema.approval.ApprovalRequests.Server):  # type: ignore[misc]
    async def ask(self, request: Any, _context: Any, **_: Any) -> None:
        _context.results.accepted = False
        _context.results.reason = NOT_YET


class _Identity(schema.identity.Identity.Server):  # type: ignore[misc]
    async def login(
        self, username: str, password: str, terminal: str, _context: Any, **_: Any
    ) -> None:
        result = _context.results.init("result")
        result.ok = False
        result.reason = "no users exist yet: user management arrives with approvals"

    async def check(self, token: str, _context: Any, **_: Any) -> None:
        _context.results.valid = False

    async def logout(self, token: str, **_: Any) -> None:
        return None


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Serve the approval desk, requests and identity (all refusing for now)."""
    log.info("approval service up; every request is refused until approvals are built")
    yield Exports(
        servers={"approvalDesk": _Desk(), "approvalRequests": _Requests(), "identity": _Identity()}
    )
