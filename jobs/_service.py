"""The `jobs` service process: the job store, the sequencer, and JobOrders/JobResults served.

It holds ApprovalRequests, CellStatus, SafetyState, DriveStatus, Stop and its AuditWriter,
nothing that can move the robot by itself: starting or resuming a job only asks a person to
approve it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from pathlib import Path

from cell import (
    Actor,
    CapabilityError,
    CapabilityRevoked,
    CellStatus,
    CommandResult,
    DriveBoard,
    Exports,
    Feed,
    SafetySnapshot,
    ServiceContext,
    StopClient,
    drive_nodes,
    mirror_drives,
    mirror_safety,
    mirror_status,
    unknown_safety,
)
from cell._approvalcaps import ApprovalRequestsClient, ApprovalTicketClient, AskResult
from cell._approvaltypes import ApprovalRequest
from cell._jobcaps import JobResultsServer, job_orders_minter
from jobs._book import JobBook
from jobs._callers import CallerResolver, GrantedSessionCheck
from jobs._control import JobOrderControl
from jobs._driveasks import DriveActionAsker
from jobs._faultreset import FaultResetAsker
from jobs._sequencer import Sequencer
from jobs._store import JobStore

log = logging.getLogger(__name__)

STOP_REGRANT_TIMEOUT_S = 2.0


def store_path(state_dir: str | Path) -> Path:
    """Where the job store lives under the cell's state folder."""
    return Path(state_dir) / "jobs" / "jobs.sqlite3"


class _Approvals:
    """ApprovalRequests through the granted capability; asks again once after a revocation."""

    def __init__(self, context: ServiceContext) -> None:
        self._context = context
        self._client = ApprovalRequestsClient(context.grants.raw("approvalRequests"))

    async def _regrant(self) -> None:
        cap = await self._context.grants.regrant("approvalRequests")
        self._client = ApprovalRequestsClient(cap)

    async def ask(self, request: ApprovalRequest) -> AskResult:
        """Ask; a revoked wrapper refused the call before it arrived, so asking again is safe."""
        try:
            return await self._client.ask(request)
        except CapabilityRevoked:
            await self._regrant()
            return await self._client.ask(request)

    async def ticket(self, approval_id: str) -> ApprovalTicketClient | None:
        """Follow an earlier request again."""
        try:
            return await self._client.ticket(approval_id)
        except CapabilityRevoked:
            await self._regrant()
            return await self._client.ticket(approval_id)


class _Stop:
    """The granted Stop; asks for a fresh grant once after a revocation (stop is idempotent)."""

    def __init__(self, context: ServiceContext) -> None:
        self._context = context
        self._client = StopClient(context.grants.raw("stop"))

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Stop the cycle."""
        try:
            return await self._client.stop(actor, reason)
        except CapabilityRevoked:
            # Wait only briefly for the gateway to come back: a stop delivered much later
            # could stop a cycle that was started, and approved, after this one ended.
            try:
                cap = await asyncio.wait_for(
                    self._context.grants.regrant("stop"), STOP_REGRANT_TIMEOUT_S
                )
            except TimeoutError as err:
                raise CapabilityError("the PLC gateway is not back; the stop was dropped") from err
            self._client = StopClient(cap)
            return await self._client.stop(actor, reason)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Open the job store, start the sequencer, and serve JobOrders and JobResults."""
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    context.tasks.create_task(
        mirror_safety(context.grants, safety, context.clock, context.settings.plc_data_age_limit_ms)
    )
    context.tasks.create_task(mirror_status(context.grants, status, context.clock))
    drives: Feed[DriveBoard] = Feed(
        DriveBoard.unknown(
            drive_nodes(context.settings), "", "nothing heard from gateways.canopen yet"
        )
    )
    context.tasks.create_task(
        mirror_drives(
            context.grants, drives, context.clock, context.settings.canopen_data_age_limit_ms
        )
    )
    record = context.recorder()
    with JobStore(store_path(context.settings.state_dir)) as store:
        book = JobBook(store, context.clock, safety=safety)
        approvals = _Approvals(context)
        async with Sequencer(
            book,
            approvals,
            _Stop(context),
            safety,
            status,
            context.clock,
            context.recorder(),
            drives=drives,
        ) as sequencer:
            control = JobOrderControl(
                book,
                sequencer,
                context.settings.programs,
                context.clock,
                fault_resets=FaultResetAsker(approvals),
                drive_actions=DriveActionAsker(
                    approvals, tuple(name for name, _ in drive_nodes(context.settings))
                ),
                submit_delay_s=context.settings.sim_jobs_submit_delay_s
                if context.settings.sim
                else 0.0,
            )
            stats = store.statistics()
            log.info(
                "job store open",
                extra={"db": stats.path, "live": stats.live_jobs, "removed": stats.removed_jobs},
            )
            yield Exports(
                servers={
                    "jobOrdersMinter": job_orders_minter(
                        control,
                        context.tasks,
                        record,
                        CallerResolver(GrantedSessionCheck(context), record, context.clock),
                    ),
                    "jobResults": JobResultsServer(control),
                }
            )
