"""The console app factory: everything the app needs is handed in, nothing is global."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from cell._clock import Clock, SystemClock
from cell._drillcaps import DrillBench
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._jobtypes import JobStatus
from cell._types import CellStatus, SafetySnapshot
from web import (
    _alarms,
    _approvals,
    _audit,
    _cellstop,
    _drills,
    _drives,
    _events,
    _faultreset,
    _jobs,
    _leases,
    _pages,
    _pages_alarms,
    _pages_audit,
    _pages_console,
    _pages_users,
    _programs,
    _seatroutes,
    _session,
    _status,
    _users,
)
from web._auth import AuthoriseDep
from web._bodylimit import BodyLimit
from web._console import Console, Recorder, console_of
from web._errors import install_error_handlers
from web._headers import SecurityHeaders
from web._hub import StatusHub
from web._jobwatch import CurrentJobWatch, jobs_json
from web._latecalls import LateCalls
from web._lists import follow_seat, list_watches
from web._ports import (
    AlarmsPort,
    ApprovalDeskPort,
    AuditPort,
    IdentityPort,
    JobOrdersPort,
    StopPort,
    UserAdminPort,
)
from web._roles import rule_for
from web._seat import DEFAULT_IDLE_S, ControlSeat
from web._seatroutes import sweep_seat

_HERE = Path(__file__).parent

# Far above any job order or signature; a larger body is refused (413) before it is parsed.
MAX_BODY_BYTES = 64 * 1024
MIN_SECRET_BYTES = 32


class _ConsoleApp(FastAPI):
    """FastAPI, with each operation's security and roles in OpenAPI taken from the role table."""

    def openapi(self) -> dict[str, Any]:
        """The schema, each operation's security from its rule (not cookie-or-header for all)."""
        schema = super().openapi()
        for path, operations in schema.get("paths", {}).items():
            for method, operation in operations.items():
                rule = rule_for(method.upper(), path)
                if rule is None or rule.public:
                    operation["security"] = []
                    continue
                required: dict[str, list[str]] = {"session": []}
                if rule.mutating:
                    required["csrf"] = []
                operation["security"] = [required]
                operation["x-roles"] = sorted(role.value for role in rule.roles)
        return schema


def create_app(
    *,
    safety: Feed[SafetySnapshot],
    cell: Feed[CellStatus],
    sim: bool,
    identity: IdentityPort,
    approvals: ApprovalDeskPort,
    jobs: JobOrdersPort,
    secret: bytes,
    heartbeat_s: float = 15.0,
    clock: Clock | None = None,
    secure_cookies: bool = False,
    job_poll_s: float = 1.0,
    record: Recorder | None = None,
    alarms: AlarmsPort | None = None,
    audit: AuditPort | None = None,
    users: UserAdminPort | None = None,
    seat_idle_s: float = DEFAULT_IDLE_S,
    stop: StopPort | None = None,
    drills: DrillBench | None = None,
    drives: Feed[DriveBoard] | None = None,
    drive_age_limit_ms: int = 500,
) -> FastAPI:
    """Build the console app on read-only feeds and the services it relays people's requests to.

    `secret` keys the CSRF tokens (per install, at least 32 random bytes); `secure_cookies` marks
    the session cookie Secure, for when TLS terminates in front of the console; `seat_idle_s`
    is how long the control seat's holder may be idle before the seat is released; `stop` is the
    console's own cell Stop (`POST /api/cell/stop`); `drills` the launcher's drill bench, which
    only a simulated cell grants: the drills page and its API exist only with it and `sim`.
    `drives` is the drive board mirrored from the CANopen gateway, read as unknown once the
    gateway has not stood behind it for `drive_age_limit_ms`.
    """
    if not sim:
        drills = None
    if heartbeat_s <= 0:
        raise ValueError(f"heartbeat_s must be positive, got {heartbeat_s}")
    if len(secret) < MIN_SECRET_BYTES:
        raise ValueError(f"the console secret must be at least {MIN_SECRET_BYTES} bytes")
    clock = SystemClock() if clock is None else clock
    current_job: Feed[JobStatus | None] = Feed(None)
    job_watch = CurrentJobWatch(jobs, current_job, clock, period_s=job_poll_s)
    seat = ControlSeat(clock, idle_s=seat_idle_s)
    late_calls = LateCalls(clock)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        console = console_of(app)
        hub = console.hub
        job_watch.on_list = lambda jobs: hub.publish("jobs", jobs_json(jobs))
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(hub.run())
            watchers = [
                tasks.create_task(job_watch.run()),
                tasks.create_task(follow_seat(console)),
                tasks.create_task(sweep_seat(console)),
                tasks.create_task(_drives.follow_drives(console, hub)),
            ]
            watchers += [tasks.create_task(watch.run()) for watch in list_watches(console)]
            try:
                yield
            finally:
                for watcher in watchers:
                    watcher.cancel()
                hub.close()
                await late_calls.aclose()

    app = _ConsoleApp(
        title="Cell supervisor console",
        summary="Operator console of the robot-cell supervisor. Not a safety function.",
        version="0.1.0",
        lifespan=lifespan,
        # Deny by default: every route runs the session and role check of its rule.
        dependencies=[AuthoriseDep],
        # The Swagger and ReDoc pages load scripts from a CDN, which the CSP forbids;
        # the schema itself stays at /openapi.json.
        docs_url=None,
        redoc_url=None,
    )
    app.state.console = Console(
        safety=safety,
        cell=cell,
        current_job=current_job,
        hub=StatusHub(safety, cell, current_job),
        templates=Jinja2Templates(directory=_HERE / "templates"),
        sim=sim,
        heartbeat_s=heartbeat_s,
        identity=identity,
        approvals=approvals,
        jobs=jobs,
        clock=clock,
        secure_cookies=secure_cookies,
        seat=seat,
        late_calls=late_calls,
        secret=secret,
        record=record,
        alarms=alarms,
        audit=audit,
        users=users,
        stop=stop,
        drills=drills,
        drives=Feed(DriveBoard.unknown((), "", "no drives are configured"))
        if drives is None
        else drives,
        drive_age_limit_ms=drive_age_limit_ms,
    )
    install_error_handlers(app, secure_cookies=secure_cookies, clock=clock)
    # Added first, so it runs inside SecurityHeaders and its 413 gets the headers too.
    app.add_middleware(BodyLimit, max_bytes=MAX_BODY_BYTES)
    app.add_middleware(SecurityHeaders)
    for module in (
        _session,
        _status,
        _events,
        _jobs,
        _programs,
        _cellstop,
        _faultreset,
        _drives,
        _approvals,
        _leases,
        _alarms,
        _audit,
        _pages,
        _pages_alarms,
        _pages_audit,
        _pages_console,
        _seatroutes,
        _users,
        _pages_users,
    ):
        app.include_router(module.router)
    if drills is not None:
        # Not registered at all outside --sim: 404 for everyone, absent from /openapi.json.
        app.include_router(_drills.router)
        app.include_router(_drills.pages)
    app.mount("/static", StaticFiles(directory=_HERE / "static"), name="static")
    _check_every_route_has_a_rule(app)
    return app


def _check_every_route_has_a_rule(app: FastAPI) -> None:
    # A route without a row would be refused at run time anyway; failing here makes it a bug
    # the first test finds instead of a 403 an integrator finds.
    missing = [
        f"{method} {context.path_format}"
        for context in iter_route_contexts(app.routes)
        if isinstance(context.original_route, APIRoute)
        for method in sorted(context.methods or ())
        if rule_for(method, context.path_format or "") is None
    ]
    if missing:
        raise RuntimeError(f"routes without an authorisation rule: {', '.join(missing)}")
