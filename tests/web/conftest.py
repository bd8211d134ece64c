"""Fixtures for the web console: feeds a test publishes into, the app on them, a real server."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from cell._feed import Feed
from tests.web.web_support import Feeds, RunningConsole, running_cell_status, safe_snapshot
from web import create_app
from web._server import ConsoleServer


@pytest.fixture
def feeds() -> Feeds:
    """Feeds holding a safe snapshot and a running cell."""
    return Feeds(safety=Feed(safe_snapshot()), cell=Feed(running_cell_status()))


@pytest.fixture
def heartbeat_s() -> float:
    """The console's heartbeat; tests that watch heartbeats override this."""
    return 15.0


@pytest.fixture
def app(feeds: Feeds, heartbeat_s: float) -> FastAPI:
    """The console app on the test's feeds, in simulation mode."""
    return create_app(safety=feeds.safety, cell=feeds.cell, sim=True, heartbeat_s=heartbeat_s)


@pytest.fixture
async def client(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """An in-process client; it runs no lifespan, so it cannot hold an event stream open."""
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
        yield client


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
