"""`GET /api/events`: live status as Server-Sent Events, coalesced, with a heartbeat."""

from __future__ import annotations

from collections.abc import AsyncIterator

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import StreamingResponse

from web._console import ConsoleDep
from web._hub import StatusHub

router = APIRouter(prefix="/api", tags=["events"])

# Browsers wait this long before reconnecting after the stream ends (the SSE `retry` field).
RECONNECT_MS = 2000

# A comment line (for proxies that drop idle connections) plus a named event, because a page
# script never sees comments and needs something to tell a silent stream from a dead one.
HEARTBEAT = ": heartbeat\nevent: heartbeat\ndata: {}\n\n"


@router.get(
    "/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream."}},
)
async def stream_events(console: ConsoleDep) -> StreamingResponse:
    """A `status` event with the `/api/status` JSON on connect and on every change."""
    if not console.hub.serving:
        # Without the lifespan nothing follows the feeds, and a stream would silently go stale.
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "event stream not available")
    return StreamingResponse(
        _status_events(console.hub, console.heartbeat_s),
        media_type="text/event-stream",
        headers={"X-Accel-Buffering": "no"},
    )


async def _status_events(hub: StatusHub, heartbeat_s: float) -> AsyncIterator[str]:
    with hub.stream():
        yield f"retry: {RECONNECT_MS}\n\n"
        seen = -1
        while not hub.closed:
            if hub.version != seen:
                seen = hub.version
                yield f"event: status\ndata: {hub.status_json}\n\n"
            elif not await hub.wait_newer(seen, heartbeat_s):
                yield HEARTBEAT
