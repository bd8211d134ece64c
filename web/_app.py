"""The console app factory: everything the app needs is handed in, nothing is global."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from cell._feed import Feed
from cell._types import CellStatus, SafetySnapshot
from web import _events, _pages, _status
from web._console import Console, console_of
from web._headers import SecurityHeaders
from web._hub import StatusHub

_HERE = Path(__file__).parent


def create_app(
    *,
    safety: Feed[SafetySnapshot],
    cell: Feed[CellStatus],
    sim: bool,
    heartbeat_s: float = 15.0,
) -> FastAPI:
    """Build the console app on read-only feeds of safety state and cell status."""
    if heartbeat_s <= 0:
        raise ValueError(f"heartbeat_s must be positive, got {heartbeat_s}")

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        hub = console_of(app).hub
        async with asyncio.TaskGroup() as tasks:
            tasks.create_task(hub.run())
            try:
                yield
            finally:
                hub.close()

    app = FastAPI(
        title="Cell supervisor console",
        summary="Operator console of the robot-cell supervisor. Not a safety function.",
        version="0.1.0",
        lifespan=lifespan,
        # The Swagger and ReDoc pages load scripts from a CDN, which the CSP forbids;
        # the schema itself stays at /openapi.json.
        docs_url=None,
        redoc_url=None,
    )
    app.state.console = Console(
        safety=safety,
        cell=cell,
        hub=StatusHub(safety, cell),
        templates=Jinja2Templates(directory=_HERE / "templates"),
        sim=sim,
        heartbeat_s=heartbeat_s,
    )
    app.add_middleware(SecurityHeaders)
    app.include_router(_status.router)
    app.include_router(_events.router)
    app.include_router(_pages.router)
    app.mount("/static", StaticFiles(directory=_HERE / "static"), name="static")
    return app
