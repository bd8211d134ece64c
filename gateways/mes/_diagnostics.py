"""The standard session and subscription counts of the MES server, kept current.

`Server/ServerDiagnostics/ServerDiagnosticsSummary` (OPC 10000-5 §6.3.3) has CurrentSessionCount
and CurrentSubscriptionCount, which asyncua does not maintain; an MES engineer with a generic
client, and the test that SIGKILLs clients, read them to see abandoned sessions go away once
their timeout has passed. Sessions are counted once activated (what the session cap counts: a
session still being created is part of a connection that is opening). RejectedSessionCount and
RejectedRequestsCount show the sessions and subscriptions the slots refused
(gateways/mes/_slots.py).
"""

from __future__ import annotations

import logging

from asyncua import Server, ua
from asyncua.server.internal_session import SessionState

from cell._clock import Clock
from gateways.mes._slots import slots_of

log = logging.getLogger(__name__)

PERIOD_S = 1.0
CURRENT_SESSION_COUNT = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_CurrentSessionCount
)
CURRENT_SUBSCRIPTION_COUNT = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_CurrentSubscriptionCount
)
REJECTED_SESSION_COUNT = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_RejectedSessionCount
)
REJECTED_REQUESTS_COUNT = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_RejectedRequestsCount
)


def counts(server: Server) -> tuple[int, int]:
    """(sessions, subscriptions) the server holds now, the internal session excluded."""
    iserver = server.iserver
    sessions = sum(
        1
        for session in getattr(iserver, "_external_sessions", {}).values()
        if session.state == SessionState.Activated
    )
    subscriptions = len(iserver.subscription_service.subscriptions)
    return sessions, subscriptions


def refused(server: Server) -> tuple[int, int]:
    """(sessions, subscriptions) the slots have refused since the server started."""
    slots = slots_of(server)
    stats = slots.statistics() if slots is not None else {}
    return stats.get("session", 0), stats.get("subscription", 0)


async def _write_count(server: Server, node: ua.NodeId, value: int) -> None:
    await server.write_attribute_value(node, ua.DataValue(ua.Variant(value, ua.VariantType.UInt32)))


async def follow_diagnostics(server: Server, clock: Clock) -> None:
    """Write the counts into the standard variables every `PERIOD_S`, until cancelled."""
    shown = (-1, -1)
    shown_refused = (-1, -1)
    while True:
        now_refused = refused(server)
        if now_refused != shown_refused:
            await _write_count(server, REJECTED_SESSION_COUNT, now_refused[0])
            await _write_count(server, REJECTED_REQUESTS_COUNT, now_refused[1])
            shown_refused = now_refused
        now = counts(server)
        if now != shown:
            sessions, subscriptions = now
            await _write_count(server, CURRENT_SESSION_COUNT, sessions)
            await _write_count(server, CURRENT_SUBSCRIPTION_COUNT, subscriptions)
            if shown != (-1, -1):
                log.info(
                    "OPC UA sessions %d, subscriptions %d",
                    sessions,
                    subscriptions,
                    extra={"sessions": sessions, "subscriptions": subscriptions},
                )
            shown = now
        await clock.sleep(PERIOD_S)
