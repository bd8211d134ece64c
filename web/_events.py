"""`GET /api/events`: the console's live topics as Server-Sent Events, coalesced, with a heartbeat.

Named events, each carrying the JSON of its GET route: `status` (/api/status), `drives`
(/api/drives), `approvals` (/api/approvals), `jobs` (/api/jobs), `leases` (/api/leases),
`alarms` (/api/alarms) and `seat` (/api/seat, without the caller's own fields). Each is sent on
connect and on every change.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator

from fastapi import APIRouter
from fastapi.responses import StreamingResponse

from cell._errors import CapabilityError
from web._auth import CallerDep
from web._console import Console, ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError
from web._hub import StatusHub
from web._seatledger import end_seat_of

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api", tags=["events"], responses=COMMON_RESPONSES)

# Browsers wait this long before reconnecting after the stream ends (the SSE `retry` field).
RECONNECT_MS = 2000

# A comment line (for proxies that drop idle connections) plus a named event, because a page
# script never sees comments and needs something to tell a silent stream from a dead one.
HEARTBEAT = ": heartbeat\nevent: heartbeat\ndata: {}\n\n"

# Sent before the stream ends because the session did: the page goes to the login page
# instead of reconnecting into a 401 it cannot see.
SESSION_ENDED = "event: session-ended\ndata: {}\n\n"


@router.get(
    "/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream."}},
)
async def stream_events(caller: CallerDep, console: ConsoleDep) -> StreamingResponse:
    """Named events (`status`, `drives`, `approvals`, `jobs`, `leases`, `alarms`, `seat`), each
    with the JSON of its GET route, on connect and on every change.

    The session is checked again about every heartbeat, without counting as activity (an open
    page does not keep its session alive); the stream ends (after a `session-ended` event) once
    it is no longer valid.
    """
    if not console.hub.serving:
        # Without the lifespan nothing follows the feeds, and a stream would silently go stale.
        raise ApiError(503, "event stream not available")
    return StreamingResponse(
        _status_events(console, caller.session.token),
        media_type="text/event-stream",
        headers={"X-Accel-Buffering": "no"},
    )


async def _status_events(console: Console, token: str) -> AsyncIterator[str]:
    hub: StatusHub = console.hub
    check_every_ns = int(console.heartbeat_s * 1e9)
    checked_ns = console.clock.monotonic_ns()
    with hub.stream():
        yield f"retry: {RECONNECT_MS}\n\n"
        seen = -1
        while not hub.closed:
            if console.clock.monotonic_ns() - checked_ns >= check_every_ns:
                try:
                    valid = await console.identity.check(token, touch=False) is not None
                except CapabilityError as err:
                    # Fail closed, but it is not a logout: the page reconnects into a 503 and
                    # shows the connection lost until the identity service is back.
                    log.warning("event stream ended: identity service unavailable (%s)", err)
                    return
                if not valid:
                    await end_seat_of(console, token)
                    yield SESSION_ENDED
                    return
                checked_ns = console.clock.monotonic_ns()
            changes = hub.changed_since(seen)
            if changes:
                seen = hub.version
                for topic, payload in changes:
                    yield f"event: {topic}\ndata: {payload}\n\n"
            elif not await hub.wait_newer(seen, console.heartbeat_s):
                yield HEARTBEAT
