"""The MES gateway process: the OPC UA server for the plant MES (DESIGN §9).

It holds jobOrders, jobResults, cellStatus, safetyState, alarmView, alarmActions (an OPC UA
Acknowledge is relayed with the caller's identity session), stop, identity (OPC UA
passwords are checked there) and its auditWriter, and never a connection to the PLC. The
server listens on settings.opcua_host:opcua_port and is stopped with the service.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator

from cell import (
    ActionResult,
    Actor,
    AlarmAction,
    AlarmActionsClient,
    AlarmInfo,
    AlarmViewClient,
    CellStatus,
    CommandResult,
    Exports,
    Feed,
    IdentityClient,
    JobOrder,
    JobOrdersClient,
    JobResultsClient,
    JobStatus,
    LoginResult,
    Role,
    SafetySnapshot,
    ServiceContext,
    StopClient,
    Transition,
    TransitionResult,
    mirror_safety,
    mirror_status,
    unknown_safety,
)
from cell._freshgrant import FreshGrant
from gateways.mes._diagnostics import follow_diagnostics
from gateways.mes._nodesets import NodeSetsMissing, missing_files, nodeset_dir
from gateways.mes._security import follow_trust_store
from gateways.mes._server import MesServer

log = logging.getLogger(__name__)


class _Jobs:
    """The JobsPort over the current jobOrders and jobResults grants."""

    def __init__(
        self, orders: FreshGrant[JobOrdersClient], results: FreshGrant[JobResultsClient]
    ) -> None:
        self._orders = orders
        self._results = results

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Relay."""
        return await self._orders.client.submit(actor, order, start)

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Relay."""
        return await self._orders.client.update(actor, order)

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str
    ) -> TransitionResult:
        """Relay."""
        return await self._orders.client.control(actor, job_order_id, transition, reason)

    async def list(self) -> list[JobStatus]:
        """Relay."""
        return await self._orders.client.list()

    async def results(self, job_order_id: str) -> JobStatus | None:
        """Relay."""
        return await self._results.client.results(job_order_id)


class _Stop:
    """The StopPort over the current stop grant."""

    def __init__(self, grant: FreshGrant[StopClient]) -> None:
        self._grant = grant

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Relay."""
        return await self._grant.client.stop(actor, reason)


class _Alarms:
    """The condition manager's AlarmsPort over the current alarmView and alarmActions grants."""

    def __init__(
        self, view: FreshGrant[AlarmViewClient], actions: FreshGrant[AlarmActionsClient]
    ) -> None:
        self._view = view
        self._actions = actions

    async def active(self) -> list[AlarmInfo]:
        """Relay."""
        return await self._view.client.active()

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
        session_token: str,
    ) -> ActionResult:
        """Relay, with the person's identity session: the alarm service verifies it itself."""
        return await self._actions.client.act(
            key, action, actor, roles, comment, duration_s, session_token
        )


class _Identity:
    """The security side's IdentityPort over the current identity grant."""

    def __init__(self, grant: FreshGrant[IdentityClient]) -> None:
        self._grant = grant

    async def login(self, username: str, password: str, terminal: str) -> LoginResult:
        """Relay: the identity service checks the password, never this process."""
        return await self._grant.client.login(username, password, terminal)

    async def logout(self, token: str) -> None:
        """Relay."""
        await self._grant.client.logout(token)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Serve OPC UA on the configured address; stop it on the way out."""
    settings = context.settings
    folder = nodeset_dir()
    if missing_files(folder):
        raise NodeSetsMissing(
            f"the OPC UA NodeSets are missing from {folder}: run `make setup` "
            "(it fetches them from the npm package node-opcua-nodesets)"
        )
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    context.tasks.create_task(mirror_safety(context.grants, safety, context.clock))
    context.tasks.create_task(mirror_status(context.grants, status, context.clock))
    orders = FreshGrant(context, "jobOrders", JobOrdersClient)
    results = FreshGrant(context, "jobResults", JobResultsClient)
    stop = FreshGrant(context, "stop", StopClient)
    identity = FreshGrant(context, "identity", IdentityClient)
    alarm_view = FreshGrant(context, "alarmView", AlarmViewClient)
    alarm_actions = FreshGrant(context, "alarmActions", AlarmActionsClient)
    for grant in (orders, results, stop, identity, alarm_view, alarm_actions):
        context.tasks.create_task(grant.keep_fresh())
    record = context.recorder()
    server = MesServer(
        settings,
        _Jobs(orders, results),
        _Stop(stop),
        context.clock,
        folder,
        identity=_Identity(identity),
        record=record,
        alarms=_Alarms(alarm_view, alarm_actions),
    )
    await server.start()
    context.tasks.create_task(follow_trust_store(settings, record, context.clock))
    context.tasks.create_task(server.follow_jobs())
    context.tasks.create_task(follow_diagnostics(server.opcua, context.clock))
    context.tasks.create_task(server.follow_cell(status, safety))
    context.tasks.create_task(server.follow_alarms())
    log.info("OPC UA server listening", extra={"url": server.endpoint})
    try:
        yield Exports()
    finally:
        await server.stop()
        log.info("OPC UA server stopped", extra={"url": server.endpoint})
