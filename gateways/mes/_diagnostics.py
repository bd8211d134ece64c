"""The standard session and subscription counts of the MES server, kept current.

`Server/ServerDiagnostics/ServerDiagnosticsSummary` (OPC 10000-5 §6.3.3) has CurrentSessionCount
and CurrentSubscriptionCount, which asyncua does not maintain; an MES engineer with a generic
client, and the test that SIGKILLs clients, read them to see abandoned sessions go away once
their timeout has passed.
"""

from __future__ import annotations

import logging

from asyncua import Server, ua

from cell._clock import Clock

log = logging.getLogger(__name__)

PERIOD_S = 1.0
CURRENT_SESSION_COUNT = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_CurrentSessionCount
)
CURRENT_SUBSCRIPTION_COUNT = ua.NodeId(
    ua.ObjectIds.Server_ServerDiagnostics_ServerDiagnosticsSummary_CurrentSubscriptionCount
)


def counts(server: Server) -> tuple[int, int]:
    """(sessions, subscriptions) the server holds now, the internal session excluded."""
    iserver = server.iserver
    sessions = len(getattr(iserver, "_external_sessions", {}))
    subscriptions = len(iserver.subscription_service.subscriptions)
    return sessions, subscriptions


async def follow_diagnostics(server: Server, clock: Clock) -> None:
    """Write the counts into the standard variables every `PERIOD_S`, until cancelled."""
    shown = (-1, -1)
    while True:
        now = counts(server)
        if now != shown:
            sessions, subscriptions = now
            await server.write_attribute_value(
                CURRENT_SESSION_COUNT, ua.DataValue(ua.Variant(sessions, ua.VariantType.UInt32))
            )
            await server.write_attribute_value(
                CURRENT_SUBSCRIPTION_COUNT,
                ua.DataValue(ua.Variant(subscriptions, ua.VariantType.UInt32)),
            )
            if shown != (-1, -1):
                log.info(
                    "OPC UA sessions %d, subscriptions %d",
                    sessions,
                    subscriptions,
                    extra={"sessions": sessions, "subscriptions": subscriptions},
                )
            shown = now
        await clock.sleep(PERIOD_S)
