"""The MES gateway process: the OPC UA server for the plant MES (DESIGN §9).

It holds jobOrders, jobResults, cellStatus, safetyState, alarmView, alarmActions (an OPC UA
Acknowledge is relayed with the caller's identity session), stop, identity (OPC UA
passwords are checked there) and its auditWriter, and never a connection to the PLC. The
server listens on settings.opcua_host:opcua_port and is stopped with the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path

from cell import (
    AlarmActionsClient,
    AlarmViewClient,
    CellStatus,
    DriveBoard,
    Exports,
    Feed,
    FeedSubscription,
    IdentityClient,
    JobOrdersClient,
    JobResultsClient,
    JobStatus,
    SafetySnapshot,
    ServiceContext,
    Settings,
    StopClient,
    drive_nodes,
    mirror_drives,
    mirror_safety,
    mirror_status,
    unknown_safety,
)
from cell._approvalcaps import CertificateSessionsClient
from cell._freshgrant import FreshGrant
from cell._relays import AlarmsRelay, IdentityRelay, JobOrdersRelay, StopRelay
from cell._runtime import BuildService
from gateways.mes._accounts import follow_accounts
from gateways.mes._diagnostics import follow_diagnostics
from gateways.mes._nodesets import NodeSetsMissing, missing_files, nodeset_dir
from gateways.mes._server import MesModel, MesServer, load_model
from gateways.mes._truststore import follow_trust_store

log = logging.getLogger(__name__)


class _JobsSubscription:
    """A JobOrders subscription made through one jobOrders grant; it has ended once that grant
    is revoked (the jobs service died: nothing more comes through it)."""

    def __init__(
        self,
        subscription: FeedSubscription,
        grant: FreshGrant[JobOrdersClient],
        client: JobOrdersClient,
        revoked: asyncio.Event,
    ) -> None:
        self._subscription = subscription
        self._grant = grant
        self._client = client
        self._revoked = revoked

    async def ended(self) -> None:
        """Return once the grant it came through is revoked (or already replaced)."""
        # The event is cleared by the regrant that replaces the client, so a revocation that
        # came and went before this wait shows as a client replaced.
        if self._grant.client is self._client:
            await self._revoked.wait()

    async def cancel(self) -> None:
        """End it; safe twice and on a dead service."""
        await self._subscription.cancel()


class _Jobs(JobOrdersRelay):
    """The JobsPort over the current jobOrders and jobResults grants."""

    def __init__(
        self,
        orders: FreshGrant[JobOrdersClient],
        results: FreshGrant[JobResultsClient],
        orders_revoked: asyncio.Event,
    ) -> None:
        super().__init__(orders)
        self._orders_grant = orders
        self._results = results
        self._orders_revoked = orders_revoked

    async def results(self, job_order_id: str) -> JobStatus | None:
        """Relay."""
        return await self._results.client.results(job_order_id)

    async def subscribe(
        self, on_change: Callable[[JobStatus], Awaitable[None]]
    ) -> _JobsSubscription:
        """Subscribe through the current jobOrders grant."""
        client = self._orders_grant.client
        subscription = await client.subscribe(on_change)
        return _JobsSubscription(subscription, self._orders_grant, client, self._orders_revoked)


async def prepare(settings: Settings) -> BuildService:
    """Load the information model (most of the start-up) before connecting to the launcher."""
    model = await load_model(settings, _nodeset_folder())
    return functools.partial(build, model=model)


def _nodeset_folder() -> Path:
    folder = nodeset_dir()
    if missing_files(folder):
        raise NodeSetsMissing(
            f"the OPC UA NodeSets are missing from {folder}: run `make setup` "
            "(it fetches them from the npm package node-opcua-nodesets)"
        )
    return folder


@contextlib.asynccontextmanager
async def build(context: ServiceContext, model: MesModel | None = None) -> AsyncIterator[Exports]:
    """Serve OPC UA on the configured address (the `model` prepared, or one built now); stop it
    on the way out."""
    settings = context.settings
    folder = _nodeset_folder()
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    context.tasks.create_task(
        mirror_safety(context.grants, safety, context.clock, context.settings.plc_data_age_limit_ms)
    )
    context.tasks.create_task(mirror_status(context.grants, status, context.clock))
    drives: Feed[DriveBoard] = Feed(
        DriveBoard.unknown(drive_nodes(settings), "", "nothing heard from gateways.canopen yet")
    )
    context.tasks.create_task(
        mirror_drives(context.grants, drives, context.clock, settings.canopen_data_age_limit_ms)
    )
    orders = FreshGrant(context, "jobOrders", JobOrdersClient)
    results = FreshGrant(context, "jobResults", JobResultsClient)
    stop = FreshGrant(context, "stop", StopClient)
    identity = FreshGrant(context, "identity", IdentityClient)
    certificates = FreshGrant(context, "certificateSessions", CertificateSessionsClient)
    alarm_view = FreshGrant(context, "alarmView", AlarmViewClient)
    alarm_actions = FreshGrant(context, "alarmActions", AlarmActionsClient)
    for grant in (orders, results, stop, identity, certificates, alarm_view, alarm_actions):
        context.tasks.create_task(grant.keep_fresh())
    record = context.recorder()
    accounts = IdentityRelay(identity, certificates)
    server = MesServer(
        settings,
        _Jobs(orders, results, context.grants.revoked("jobOrders")),
        StopRelay(stop),
        context.clock,
        folder,
        identity=accounts,
        record=record,
        alarms=AlarmsRelay(alarm_view, alarm_actions),
        model=model,
    )
    await server.start()
    context.tasks.create_task(follow_trust_store(settings, record, context.clock))
    context.tasks.create_task(follow_accounts(server.opcua, accounts, context.clock, record))
    context.tasks.create_task(server.follow_jobs())
    context.tasks.create_task(follow_diagnostics(server.opcua, context.clock))
    context.tasks.create_task(server.follow_cell(status, safety))
    context.tasks.create_task(server.follow_drives(drives))
    context.tasks.create_task(server.follow_alarms())
    log.info("OPC UA server listening", extra={"url": server.endpoint})
    try:
        yield Exports()
    finally:
        await server.stop()
        log.info("OPC UA server stopped", extra={"url": server.endpoint})
