"""Fixtures for the web console, built on one another: feeds and fake services → the app on
them → an in-process client (anonymous or logged in) or a real server."""

from __future__ import annotations

import asyncio
import secrets
from collections.abc import AsyncIterator

import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from cell import Settings
from cell._clock import FakeClock
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._types import AuditEntryDraft
from tests.web.web_support import (
    SIM_DRIVES,
    SIM_USERS,
    FakeApprovalDesk,
    FakeIdentity,
    FakeJobOrders,
    Feeds,
    LoggedIn,
    RunningConsole,
    Services,
    log_in,
    running_cell_status,
    safe_snapshot,
)
from web import create_app
from web._programs import give_programs
from web._server import ConsoleServer


@pytest.fixture
def feeds() -> Feeds:
    """Feeds holding a safe snapshot and a running cell."""
    return Feeds(safety=Feed(safe_snapshot()), cell=Feed(running_cell_status()))


@pytest.fixture
def drive_board() -> Feed[DriveBoard]:
    """The console's drive board: the sim cell's two drives, nothing heard of them yet."""
    return Feed(DriveBoard.unknown(SIM_DRIVES, "", "nothing heard from gateways.canopen yet"))


@pytest.fixture
def heartbeat_s() -> float:
    """The console's heartbeat; tests that watch heartbeats override this."""
    return 15.0


@pytest.fixture
def services() -> Services:
    """Fakes of the identity, approval and jobs services, on one fake clock."""
    clock = FakeClock()
    identity = FakeIdentity(clock, SIM_USERS)
    return Services(
        clock=clock,
        identity=identity,
        desk=FakeApprovalDesk(identity, clock),
        jobs=FakeJobOrders(clock),
    )


@pytest.fixture
def recorded() -> list[AuditEntryDraft]:
    """What the console appended to the ledger."""
    return []


@pytest.fixture
def seat_idle_s() -> float:
    """How long the control seat stays with an idle holder; tests of the seat override it."""
    return 300.0


@pytest.fixture
def app(
    feeds: Feeds,
    services: Services,
    heartbeat_s: float,
    recorded: list[AuditEntryDraft],
    seat_idle_s: float,
    drive_board: Feed[DriveBoard],
) -> FastAPI:
    """The console app on the test's feeds and fakes, in simulation mode, its ledger entries
    kept in `recorded`."""

    async def record(draft: AuditEntryDraft) -> int:
        recorded.append(draft)
        return len(recorded)

    app = create_app(
        safety=feeds.safety,
        cell=feeds.cell,
        sim=True,
        identity=services.identity,
        approvals=services.desk,
        jobs=services.jobs,
        alarms=services.alarms,
        audit=services.audit,
        secret=secrets.token_bytes(32),
        clock=services.clock,
        heartbeat_s=heartbeat_s,
        record=record,
        seat_idle_s=seat_idle_s,
        stop=services.stop,
        drives=drive_board,
    )
    give_programs(app, Settings().programs)  # the sim cell's, as the web service hands them over
    return app


@pytest.fixture
async def client(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """An in-process client with no session; it runs no lifespan, so no event stream."""
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
        yield client


@pytest.fixture
async def viewer(client: httpx.AsyncClient) -> LoggedIn:
    """The client, logged in as a viewer."""
    return await log_in(client, "viewer")


@pytest.fixture
async def operator(client: httpx.AsyncClient) -> LoggedIn:
    """The client, logged in as an operator (op1)."""
    return await log_in(client, "op1")


@pytest.fixture
async def supervisor(client: httpx.AsyncClient) -> LoggedIn:
    """The client, logged in as a supervisor."""
    return await log_in(client, "sup1")


@pytest.fixture
async def running_console(app: FastAPI) -> AsyncIterator[RunningConsole]:
    """The app behind uvicorn on 127.0.0.1 and a free port, in the test's event loop."""
    config = uvicorn.Config(
        app, host="127.0.0.1", port=0, lifespan="on", log_level="warning", ws="none"
    )
    server = ConsoleServer(config)
    serving = asyncio.create_task(server.serve())
    async with asyncio.timeout(5):
        while not server.started:
            if serving.done():
                serving.result()
                pytest.fail("uvicorn stopped before it started")
            await asyncio.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    console = RunningConsole(base_url=f"http://127.0.0.1:{port}", server=server, serving=serving)
    try:
        yield console
    finally:
        if not serving.done():
            await console.stop()
