"""The jobs service process, for now: holds its grants, refuses new job orders clearly."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator
from typing import Any

from cell import Exports, ServiceContext, schema

log = logging.getLogger(__name__)

NOT_YET = "job orders are not accepted by this version"


class _Orders(schema.jobs.JobOrders.Server):  # type: ignore[misc]
    def _refuse(self, context: Any) -> None:
        result = context.results.init("result")
        result.refusal = "unableToAccept"
        result.detail = NOT_YET

    async def submit(self, actor: Any, order: Any, start: bool, _context: Any, **_: Any) -> None:
        self._refuse(_context)

    async def update(self, actor: Any, order: Any, _context: Any, **_: Any) -> None:
        self._refuse(_context)

    async def control(
        self, actor: Any, jobOrderId: str, transition: Any, reason: str, _context: Any, **_: Any
    ) -> None:
        result = _context.results.init("result")
        result.refusal = "unknownJobOrderId"
        result.detail = f"no job order {jobOrderId!r}"

    async def list(self, _context: Any, **_: Any) -> None:
        _context.results.init("jobs", 0)

    async def get(self, jobOrderId: str, _context: Any, **_: Any) -> None:
        _context.results.found = False

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        raise PermissionError("job subscriptions are not available in this version")


class _Results(schema.jobs.JobResults.Server):  # type: ignore[misc]
    async def results(self, jobOrderId: str, _context: Any, **_: Any) -> None:
        _context.results.found = False

    async def ended(self, sinceNs: int, _context: Any, **_: Any) -> None:
        _context.results.init("jobs", 0)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Serve JobOrders and JobResults (empty for now)."""
    log.info("jobs service up; job orders are refused until the job store is built")
    yield Exports(servers={"jobOrders": _Orders(), "jobResults": _Results()})
