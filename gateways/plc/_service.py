"""The `gateways.plc` process: the one PLC connection, adapted to capabilities.

It serves the read-only SafetyState and CellStatus, the CellCommand (held only by the approval
service) and the Stop attenuation. Every command accept and reject goes to the ledger through the
AuditWriter minted for this service; when that writer is revoked (the ledger service restarted)
a fresh one is asked for once, and a command that cannot be recorded is not executed.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator

from cell import (
    CellCommandServer,
    CellStatus,
    CellStatusServer,
    Exports,
    Feed,
    SafetySnapshot,
    SafetyStateServer,
    ServiceContext,
    StopServer,
)
from gateways.plc._commands import CommandExecutor
from gateways.plc._link import ModbusPlcLink
from gateways.plc._poller import PlcPoller

log = logging.getLogger(__name__)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Connect to the PLC, poll it, and serve its state and commands."""
    settings = context.settings
    if settings.plc_protocol != "modbus":
        raise ValueError(f"PLC protocol {settings.plc_protocol!r} is not supported yet")
    # pymodbus logs every reconnect attempt and every timeout; the link logs an outage once.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    source = f"modbus://{settings.plc_host}:{settings.plc_port}/{settings.plc_unit}"
    safety: Feed[SafetySnapshot] = Feed(SafetySnapshot.unknown(source))
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    async with (
        ModbusPlcLink(
            settings.plc_host,
            settings.plc_port,
            clock=context.clock,
            device_id=settings.plc_unit,
            timeout_s=settings.plc_timeout_s,
        ) as link,
        PlcPoller(
            link,
            context.clock,
            source=source,
            on_safety=safety.publish,
            on_status=status.publish,
            poll_period_s=settings.poll_period_ms / 1000,
        ) as poller,
    ):
        executor = CommandExecutor(link, context.clock, poller.view, context.recorder())
        log.info("polling the PLC", extra={"plc": source, "poll_ms": settings.poll_period_ms})
        yield Exports(
            servers={
                "safetyState": SafetyStateServer(safety, context.tasks),
                "cellStatus": CellStatusServer(status, context.tasks),
                "cellCommand": CellCommandServer(executor),
                "stop": StopServer(executor),
            }
        )
