"""What the routes see: the console's feeds, ports and settings, handed in by `create_app`."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, FastAPI, Request
from fastapi.templating import Jinja2Templates

from cell._clock import Clock
from cell._drillcaps import DrillBench
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._jobtypes import JobStatus
from cell._types import AuditEntryDraft, CellStatus, SafetySnapshot
from web._hub import StatusHub
from web._latecalls import LateCalls
from web._ports import (
    AlarmsPort,
    ApprovalDeskPort,
    AuditPort,
    IdentityPort,
    JobOrdersPort,
    StopPort,
    UserAdminPort,
)
from web._seat import ControlSeat

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
"""Appends one entry to the audit ledger and returns its sequence number."""


@dataclass(frozen=True, slots=True)
class Console:
    """The console's state for one app: feeds, the services it relays to and how it runs."""

    safety: Feed[SafetySnapshot]
    cell: Feed[CellStatus]
    current_job: Feed[JobStatus | None]
    hub: StatusHub
    templates: Jinja2Templates
    sim: bool
    heartbeat_s: float
    identity: IdentityPort
    approvals: ApprovalDeskPort
    jobs: JobOrdersPort
    clock: Clock
    secure_cookies: bool
    # Which console session controls the cell (see web._seat).
    seat: ControlSeat
    # Calls a person's answer stopped waiting for (the jobs service told of a stop, say).
    late_calls: LateCalls
    # The CSRF key; kept out of repr so it never reaches a log line.
    secret: bytes = field(repr=False)
    # Where refusals of verified people go (the ledger); None in tests that do not care.
    record: Recorder | None = None
    # The alarm service; None where a console is built without one (its routes answer 503).
    alarms: AlarmsPort | None = None
    # The ledger's reader; None where a console is built without one (its routes answer 503).
    audit: AuditPort | None = None
    # Held while a ledger verification runs: one at a time per console, it reads the whole file.
    audit_verifying: asyncio.Lock = field(default_factory=asyncio.Lock, repr=False)
    # User management (admins); None where a console is built without it (its routes answer 503).
    users: UserAdminPort | None = None
    # The console's own cell Stop; None where a console is built without it (its route answers
    # 503 naming the PLC gateway).
    stop: StopPort | None = None
    # The launcher's drill bench, held in --sim only; None elsewhere, and then the drills page
    # and its API do not exist (web/_drills.py).
    drills: DrillBench | None = None
    # The drive board, mirrored from the CANopen gateway and aged against `drive_age_limit_ms`
    # (web/_drivemodels.py); a console built without one has no drives.
    drives: Feed[DriveBoard] = field(
        default_factory=lambda: Feed(DriveBoard.unknown((), "", "no drives are configured"))
    )
    drive_age_limit_ms: int = 500


def console_of(app: FastAPI) -> Console:
    """The console an app built by `create_app` carries."""
    console = app.state.console
    if not isinstance(console, Console):
        raise TypeError("this app was not built by web.create_app")
    return console


def _request_console(request: Request) -> Console:
    return console_of(request.app)


ConsoleDep = Annotated[Console, Depends(_request_console)]
