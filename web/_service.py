"""The web service process: mirrors the granted read-only state, relays people's requests to the
services that decide them, and serves the console."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Generator

import uvicorn

from cell import (
    CellStatus,
    DriveAction,
    DriveBoard,
    Exports,
    Feed,
    SafetySnapshot,
    ServiceContext,
    ServiceStartError,
    drive_nodes,
    mirror_drives,
    mirror_safety,
    mirror_status,
    unknown_safety,
)
from cell._alarmcaps import AlarmActionsClient, AlarmViewClient
from cell._approvalcaps import ApprovalDeskClient, IdentityClient, UserAdminClient
from cell._approvaltypes import (
    AdminResult,
    ApprovalRecord,
    Decision,
    LeaseInfo,
    Role,
    Signature,
    UserListing,
)
from cell._auditcaps import AuditReaderClient
from cell._audittypes import AuditQuery, AuditRecord, AuditVerdict
from cell._caps import StopClient
from cell._drillcaps import (
    CurrentRun,
    DrillBenchClient,
    DrillInfo,
    ProgressPage,
    ReportFile,
    StartAnswer,
)
from cell._freshgrant import FreshGrant
from cell._jobcaps import JobOrdersClient
from cell._jobtypes import TransitionResult
from cell._relays import AlarmsRelay, IdentityRelay, JobOrdersRelay, StopRelay
from cell._serviceusers import runs_as_service_user
from cell._types import Actor
from cell._webtls import WebTlsError, check_web_tls_files
from web._app import create_app
from web._confinement import give_confinement
from web._programs import give_programs
from web._secret import load_or_create_secret, secret_path
from web._server import ConsoleServer

log = logging.getLogger(__name__)


class _EmbeddedServer(ConsoleServer):
    """The console server without its own signal handling: the runtime owns SIGTERM/SIGINT."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        """Leave signals to the service runtime."""
        yield


class _UserAdmin:
    """UserAdminPort over the current userAdmin grant."""

    def __init__(self, grant: FreshGrant[UserAdminClient]) -> None:
        self._grant = grant

    async def list_users(self, admin_token: str) -> UserListing:
        """Relay, with the admin's session so the identity service can verify it itself."""
        return await self._grant.client.list_users(admin_token)

    async def add_user(
        self, admin_token: str, username: str, roles: frozenset[Role], password: str
    ) -> AdminResult:
        """Relay."""
        return await self._grant.client.add_user(admin_token, username, roles, password)

    async def reset_password(self, admin_token: str, username: str, password: str) -> AdminResult:
        """Relay."""
        return await self._grant.client.reset_password(admin_token, username, password)

    async def disable(self, admin_token: str, username: str) -> AdminResult:
        """Relay."""
        return await self._grant.client.disable(admin_token, username)

    async def enable(self, admin_token: str, username: str) -> AdminResult:
        """Relay."""
        return await self._grant.client.enable(admin_token, username)

    async def set_roles(
        self, admin_token: str, username: str, roles: frozenset[Role]
    ) -> AdminResult:
        """Relay."""
        return await self._grant.client.set_roles(admin_token, username, roles)


class _ApprovalDesk:
    """ApprovalDeskPort over the current approvalDesk grant."""

    def __init__(self, grant: FreshGrant[ApprovalDeskClient]) -> None:
        self._grant = grant

    async def pending(self) -> list[ApprovalRecord]:
        """Relay."""
        return await self._grant.client.pending()

    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """Relay."""
        return await self._grant.client.get(approval_id)

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Relay."""
        return await self._grant.client.sign(approval_id, signature)

    async def leases(self) -> list[LeaseInfo]:
        """Relay."""
        return await self._grant.client.leases()

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """Relay."""
        return await self._grant.client.revoke_lease(lease_id, signature)


class _JobOrders(JobOrdersRelay):
    """JobOrdersPort over the current jobOrders grant, with the drive requests."""

    def __init__(self, orders: FreshGrant[JobOrdersClient]) -> None:
        super().__init__(orders)
        self._grant = orders

    async def request_drive_action(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """Relay."""
        return await self._grant.client.request_drive_action(actor, action, drive)


class _AuditReader:
    """AuditPort over the current auditReader grant."""

    def __init__(self, grant: FreshGrant[AuditReaderClient]) -> None:
        self._grant = grant

    async def search(self, query: AuditQuery) -> list[AuditRecord]:
        """Relay."""
        return await self._grant.client.search(query)

    async def verify(self) -> AuditVerdict:
        """Relay."""
        return await self._grant.client.verify()


class _DrillBench:
    """DrillBench over the current drillBench grant (the launcher's, in --sim only)."""

    def __init__(self, grant: FreshGrant[DrillBenchClient]) -> None:
        self._grant = grant

    async def library(self) -> tuple[DrillInfo, ...]:
        """Relay."""
        return await self._grant.client.library()

    async def start(self, names: tuple[str, ...]) -> StartAnswer:
        """Relay."""
        return await self._grant.client.start(names)

    async def progress(self, run_id: str, since: int) -> ProgressPage:
        """Relay."""
        return await self._grant.client.progress(run_id, since)

    async def report(self, run_id: str, file: str) -> ReportFile:
        """Relay."""
        return await self._grant.client.report(run_id, file)

    async def cancel(self, run_id: str) -> bool:
        """Relay."""
        return await self._grant.client.cancel(run_id)

    async def current(self) -> CurrentRun:
        """Relay."""
        return await self._grant.client.current()


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Start the HTTP console on the configured address; stop it on the way out."""
    settings = context.settings
    tls = bool(settings.web_tls_cert and settings.web_tls_key)
    if tls:
        # Again, as the console's own user: a launcher started as root may not read the pair
        # in this service's folder, and a refusal here is one line, not uvicorn's traceback.
        try:
            check_web_tls_files(settings.web_tls_cert, settings.web_tls_key)
        except WebTlsError as err:
            raise ServiceStartError(str(err)) from err
    secret = load_or_create_secret(secret_path(settings.state_path))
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
    identity = FreshGrant(context, "identity", IdentityClient)
    desk = FreshGrant(context, "approvalDesk", ApprovalDeskClient)
    orders = FreshGrant(context, "jobOrders", JobOrdersClient)
    alarm_view = FreshGrant(context, "alarmView", AlarmViewClient)
    alarm_actions = FreshGrant(context, "alarmActions", AlarmActionsClient)
    audit_reader = FreshGrant(context, "auditReader", AuditReaderClient)
    user_admin = FreshGrant(context, "userAdmin", UserAdminClient)
    # The console's own cell Stop (POST /api/cell/stop): straight to the PLC gateway.
    stop = FreshGrant(context, "stop", StopClient)
    grants = (identity, desk, orders, alarm_view, alarm_actions, audit_reader, user_admin, stop)
    for grant in grants:
        context.tasks.create_task(grant.keep_fresh())
    # The launcher grants its drill bench in --sim only; without it the drills page does not exist.
    drills = None
    if settings.sim and "drillBench" in context.grants.names:
        bench = FreshGrant(context, "drillBench", DrillBenchClient)
        context.tasks.create_task(bench.keep_fresh())
        drills = _DrillBench(bench)
    app = create_app(
        safety=safety,
        cell=status,
        sim=settings.sim,
        identity=IdentityRelay(identity),
        approvals=_ApprovalDesk(desk),
        jobs=_JobOrders(orders),
        alarms=AlarmsRelay(alarm_view, alarm_actions),
        audit=_AuditReader(audit_reader),
        users=_UserAdmin(user_admin),
        stop=StopRelay(stop),
        drills=drills,
        drives=drives,
        drive_age_limit_ms=settings.canopen_data_age_limit_ms,
        secret=secret,
        clock=context.clock,
        # Secure whenever the browser speaks HTTPS: to this server, or to a proxy in front.
        secure_cookies=tls or settings.web_tls_in_front,
        seat_idle_s=settings.web_seat_idle_s,
        record=context.recorder(),
    )
    give_programs(app, settings.programs)
    if context.confinement is not None:
        # Its own user: a root launcher started it as cell-web (`cell setup users`).
        give_confinement(
            app, context.confinement.as_dict(), own_user=runs_as_service_user(context.name)
        )
    config = uvicorn.Config(
        app,
        host=settings.web_host,
        port=settings.web_port,
        log_config=None,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=1,
        ssl_certfile=settings.web_tls_cert if tls else None,
        ssl_keyfile=settings.web_tls_key if tls else None,
    )
    server = _EmbeddedServer(config)
    # Not one of the service's tasks, which a stop cancels before this context exits: uvicorn
    # is ended by `should_exit` below and shuts its lifespan down cleanly, not by a cancel.
    serving = asyncio.ensure_future(server.serve())
    while not server.started:
        if serving.done():
            raise RuntimeError(
                f"the console could not listen on {settings.web_host}:{settings.web_port}"
            )
        await context.clock.sleep(0.02)
    scheme = "https" if tls else "http"
    url = f"{scheme}://{settings.web_host}:{settings.web_port}/"
    log.info("console listening", extra={"url": url})
    try:
        yield Exports()
    finally:
        server.should_exit = True
        # At a stop the runtime has cancelled `serving` already: awaiting it would raise that
        # cancellation here (a traceback and exit status 1); wait for its end instead.
        await asyncio.wait({serving})
        if not serving.cancelled():
            with contextlib.suppress(Exception):
                serving.result()
