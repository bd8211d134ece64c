"""`GET /api/events` over a real uvicorn: first state, changes, heartbeat, leaving, shutdown."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from starlette.types import Message, Scope

from tests.web.web_support import (
    Feeds,
    RunningConsole,
    Services,
    estop_snapshot,
    log_in,
    running_cell_status,
)
from web._console import console_of

# Generous for a loaded CI machine; a healthy run takes milliseconds.
WAIT_S = 3.0

# The named events that carry data (the rest are heartbeat and session-ended).
TOPICS = {"status", "drives", "approvals", "jobs", "leases", "alarms", "seat"}


@dataclass
class ServerSentEvent:
    """One event block as a browser's EventSource would parse it, comments kept for the test."""

    event: str = "message"
    data: str = ""
    retry_ms: int | None = None
    comments: list[str] = field(default_factory=list)

    def json(self) -> object:
        """The data field as JSON."""
        return json.loads(self.data)


async def read_events(response: httpx.Response) -> AsyncIterator[ServerSentEvent]:
    """Split a `text/event-stream` body into its event blocks."""
    block = ServerSentEvent()
    data: list[str] = []
    async for line in response.aiter_lines():
        if line == "":
            block.data = "\n".join(data)
            yield block
            block, data = ServerSentEvent(), []
        elif line.startswith(":"):
            block.comments.append(line[1:].strip())
        else:
            name, _, value = line.partition(":")
            value = value.removeprefix(" ")
            if name == "event":
                block.event = value
            elif name == "data":
                data.append(value)
            elif name == "retry":
                block.retry_ms = int(value)


async def next_status(events: AsyncIterator[ServerSentEvent]) -> dict[str, Any]:
    """The next `status` event's JSON, skipping heartbeats and the retry block."""
    async with asyncio.timeout(WAIT_S):
        async for event in events:
            if event.event == "status":
                status = event.json()
                assert isinstance(status, dict)
                return status
    raise AssertionError("the stream ended before a status event")


@asynccontextmanager
async def _logged_in(client: httpx.AsyncClient) -> AsyncIterator[None]:
    await log_in(client, "viewer")
    yield


async def test_stream_starts_with_the_current_status_then_follows_changes(
    running_console: RunningConsole, feeds: Feeds
) -> None:
    async with (
        httpx.AsyncClient(base_url=running_console.base_url) as client,
        _logged_in(client),
        client.stream("GET", "/api/events") as response,
    ):
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        assert response.headers["cache-control"] == "no-store"
        events = read_events(response)

        first = await anext(events)
        assert first.retry_ms is not None
        current = await next_status(events)
        assert current["safety"] == {
            "ok": True,
            "unknown": False,
            "reasons": [],
            "reason_texts": [],
            "revision": 1,
            "stop_cause": "none",
            "mode": "auto",
            "age_ms": 12,
            "detail": "",
        }

        await feeds.safety.publish(estop_snapshot(revision=2))
        changed = await next_status(events)

        # The same JSON as GET /api/status, byte for byte in meaning.
        status = (await client.get("/api/status")).json()
        assert changed == status
        assert changed["safety"]["ok"] is False
        assert changed["safety"]["reasons"][0] == "estop"

        await feeds.cell.publish(running_cell_status(cycle_count=42, revision=2))
        counted = await next_status(events)
        assert counted["cell"]["cycle_count"] == 42


async def test_a_burst_of_changes_is_coalesced_to_the_newest(
    running_console: RunningConsole, feeds: Feeds
) -> None:
    async with (
        httpx.AsyncClient(base_url=running_console.base_url) as client,
        _logged_in(client),
        client.stream("GET", "/api/events") as response,
    ):
        events = read_events(response)
        await next_status(events)

        for count in range(1, 201):
            await feeds.cell.publish(running_cell_status(cycle_count=count, revision=count))

        seen = 0
        while True:
            status = await next_status(events)
            seen += 1
            if status["cell"]["cycle_count"] == 200:
                break
        assert seen < 20


@pytest.mark.parametrize("heartbeat_s", [0.05])
async def test_an_idle_stream_sends_heartbeats(
    running_console: RunningConsole, heartbeat_s: float
) -> None:
    async with (
        httpx.AsyncClient(base_url=running_console.base_url) as client,
        _logged_in(client),
        client.stream("GET", "/api/events") as response,
    ):
        events = read_events(response)
        await next_status(events)
        async with asyncio.timeout(WAIT_S):
            beat = await anext(events)
            while beat.event in TOPICS:
                beat = await anext(events)
        # A comment for proxies, and a named event so the page can tell silence from death.
        assert beat.comments == ["heartbeat"]
        assert beat.event == "heartbeat"


async def test_a_client_that_leaves_leaves_nothing_behind(
    running_console: RunningConsole, app: FastAPI
) -> None:
    async with (
        httpx.AsyncClient(base_url=running_console.base_url) as client,
        _logged_in(client),
        client.stream("GET", "/api/events") as response,
    ):
        await next_status(read_events(response))
        requests = set(running_console.server.server_state.tasks)
        assert len(requests) == 1
        assert console_of(app).hub.statistics().streams_open == 1

    # The request's task ends once the browser has gone, and the server holds nothing for it.
    _, still_running = await asyncio.wait(requests, timeout=WAIT_S)
    assert not still_running
    assert not running_console.server.server_state.tasks
    assert not running_console.server.server_state.connections
    assert console_of(app).hub.statistics().streams_open == 0


async def test_shutdown_does_not_wait_for_open_streams(
    running_console: RunningConsole, feeds: Feeds
) -> None:
    async with (
        httpx.AsyncClient(base_url=running_console.base_url) as client,
        _logged_in(client),
        client.stream("GET", "/api/events") as response,
    ):
        events = read_events(response)
        await next_status(events)

        stopping = asyncio.create_task(running_console.stop(timeout_s=WAIT_S))
        async with asyncio.timeout(WAIT_S):
            rest = [event async for event in events]
        await stopping

    # The stream ended cleanly (no truncated chunk), with no status sent after the close.
    assert all(event.event != "status" for event in rest)
    assert running_console.serving.done()
    assert not running_console.server.server_state.connections


async def test_streams_end_on_lifespan_shutdown(app: FastAPI, services: Services) -> None:
    # For servers that send the lifespan shutdown before draining connections; driven as raw
    # ASGI because httpx's ASGITransport buffers whole responses.
    started = asyncio.Event()
    messages: list[Message] = []
    client_gone = asyncio.Event()

    async def receive() -> Message:
        await client_gone.wait()
        return {"type": "http.disconnect"}

    async def send(message: Message) -> None:
        messages.append(message)
        started.set()

    # The identity service's own session, as if the browser had logged in before.
    login = await services.identity.login("viewer", "viewer-sim", "test")
    assert login.session is not None
    cookie = f"cell_session={login.session.token}".encode()
    scope: Scope = {
        "type": "http",
        "asgi": {"version": "3.0", "spec_version": "2.3"},
        "http_version": "1.1",
        "method": "GET",
        "scheme": "http",
        "path": "/api/events",
        "raw_path": b"/api/events",
        "query_string": b"",
        "root_path": "",
        "headers": [(b"host", b"console"), (b"cookie", cookie)],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8080),
    }
    async with app.router.lifespan_context(app):
        call = asyncio.create_task(app(scope, receive, send))
        async with asyncio.timeout(WAIT_S):
            await started.wait()
    async with asyncio.timeout(WAIT_S):
        await call

    assert messages[0]["status"] == 200
    assert messages[-1] == {"type": "http.response.body", "body": b"", "more_body": False}
    assert b"event: status" in b"".join(m.get("body", b"") for m in messages)


async def test_a_stream_needs_a_session(running_console: RunningConsole) -> None:
    async with httpx.AsyncClient(base_url=running_console.base_url) as client:
        response = await client.get("/api/events")

    assert response.status_code == 401
    assert response.json() == {"error": "log in first"}


@pytest.mark.parametrize("heartbeat_s", [0.05])
async def test_a_stream_ends_when_its_session_does(
    running_console: RunningConsole, services: Services, heartbeat_s: float
) -> None:
    async with (
        httpx.AsyncClient(base_url=running_console.base_url) as client,
        _logged_in(client),
        client.stream("GET", "/api/events") as response,
    ):
        events = read_events(response)
        await next_status(events)
        checks = len(services.identity.called("check"))

        # Still valid: a check a heartbeat later keeps the stream open.
        await services.clock.advance(heartbeat_s * 2)
        async with asyncio.timeout(WAIT_S):
            while len(services.identity.called("check")) == checks:
                assert (await anext(events)).event in {"heartbeat", *TOPICS}

        services.identity.expire_all()
        await services.clock.advance(heartbeat_s * 2)
        async with asyncio.timeout(WAIT_S):
            rest = [event.event async for event in events]

    assert rest[-1] == "session-ended"
    assert "status" not in rest
