"""The `gateways.plc` process: the one PLC connection, adapted to capabilities.

It serves the read-only SafetyState and CellStatus, the CellCommand (held only by the approval
service) and the Stop attenuation. Every command accept and reject goes to the ledger through the
AuditWriter minted for this service; when that writer is revoked (the ledger service restarted)
a fresh one is asked for once, and a command that cannot be recorded is not executed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
from collections.abc import AsyncIterator
from pathlib import Path

from cell import (
    CellCommandServer,
    CellStatus,
    CellStatusServer,
    Clock,
    Exports,
    Feed,
    SafetySnapshot,
    SafetyStateServer,
    ServiceContext,
    Settings,
    stop_minter,
)
from cell._certs import PlcCertificateStore
from gateways.plc._commands import CommandExecutor
from gateways.plc._link import ModbusPlcLink
from gateways.plc._opcua_link import OpcUaPlcLink
from gateways.plc._opcua_security import OpcUaClientSecurity, read_user_file
from gateways.plc._poller import PlcPoller
from gateways.plc._safety import SafetyLimits

log = logging.getLogger(__name__)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Connect to the PLC, poll it, and serve its state and commands."""
    settings = context.settings
    # pymodbus and asyncua log every reconnect attempt and every timeout (asyncua even every
    # publish); the link logs an outage once.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    link: ModbusPlcLink | OpcUaPlcLink
    if settings.plc_protocol == "opcua":
        source = opcua_endpoint(settings)
        link = OpcUaPlcLink(
            source,
            clock=context.clock,
            # Only the simulator's loopback endpoint; the config check refuses it elsewhere.
            allow_no_security=settings.sim and settings.plc_opcua_security == "none",
            security=opcua_security(settings),
            timeout_s=settings.plc_timeout_s,
            publishing_interval_s=settings.poll_period_ms / 1000,
        )
    elif settings.plc_protocol == "modbus":
        source = f"modbus://{settings.plc_host}:{settings.plc_port}/{settings.plc_unit}"
        link = ModbusPlcLink(
            settings.plc_host,
            settings.plc_port,
            clock=context.clock,
            device_id=settings.plc_unit,
            timeout_s=settings.plc_timeout_s,
        )
    else:
        raise ValueError(f"PLC protocol {settings.plc_protocol!r} is not supported")
    safety: Feed[SafetySnapshot] = Feed(SafetySnapshot.unknown(source))
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    limits = SafetyLimits(data_age_limit_ms=settings.plc_data_age_limit_ms)
    async with (
        link,
        PlcPoller(
            link,
            context.clock,
            source=source,
            on_safety=safety.publish,
            on_status=status.publish,
            poll_period_s=settings.poll_period_ms / 1000,
            limits=limits,
        ) as poller,
    ):
        executor = CommandExecutor(
            link,
            context.clock,
            poller.view,
            context.recorder(),
            data_age_limit_ms=limits.data_age_limit_ms,
            on_stop_undelivered=poller.note_stop_undelivered,
        )
        context.tasks.create_task(_keep_cmd_seq_known(executor, context.clock))
        if settings.sim and os.environ.get(TEST_HOOKS_ENV) == "1":
            _install_push_pause_hook(poller)
        log.info(
            "polling the PLC",
            extra={
                "plc": source,
                "protocol": settings.plc_protocol,
                "poll_ms": settings.poll_period_ms,
            },
        )
        yield Exports(
            servers={
                "safetyState": SafetyStateServer(safety, context.tasks),
                "cellStatus": CellStatusServer(status, context.tasks),
                "cellCommand": CellCommandServer(executor),
                "stopMinter": stop_minter(executor, context.recorder()),
            }
        )


# Test hook, honoured only in --sim with this variable set to 1: SIGUSR1 stops the safety push
# stream while `current()` keeps answering, SIGUSR2 restarts it (tests/cell/test_freshness.py).
TEST_HOOKS_ENV = "CELL_TEST_HOOKS"
CMD_SEQ_RECHECK_S = 0.5


async def _keep_cmd_seq_known(executor: CommandExecutor, clock: Clock) -> None:
    """Keep CMD_SEQ known (at start, and again after a write whose fate was unknown)."""
    while True:
        await executor.learn_cmd_seq()
        await clock.sleep(CMD_SEQ_RECHECK_S)


def _install_push_pause_hook(poller: PlcPoller) -> None:
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGUSR1, poller.pause_pushes, True)
    loop.add_signal_handler(signal.SIGUSR2, poller.pause_pushes, False)
    log.warning("test hook armed: SIGUSR1 pauses the safety pushes, SIGUSR2 resumes them")


def opcua_endpoint(settings: Settings) -> str:
    """The PLC's OPC UA endpoint: `[plc] opcua_endpoint`, else the mock's on `plc_host`."""
    if settings.plc_opcua_endpoint:
        return settings.plc_opcua_endpoint
    return f"opc.tcp://{settings.plc_host}:{settings.mockplc_opcua_port}/"


def opcua_security(settings: Settings) -> OpcUaClientSecurity | None:
    """The link's security from `[plc] opcua_*`; None for NoSecurity (sim only).

    In `--sim` a missing client certificate is made here and the PLC's certificate is trusted
    on first use, as the MES server does with client certificates; outside `--sim` the config
    check has made sure both are in place.
    """
    if settings.plc_opcua_security != "sign_and_encrypt":
        return None
    store = PlcCertificateStore(settings.state_path)
    if settings.sim and not store.has_client_certificate():
        info = store.create_client_certificate(
            application_uri=f"urn:cell-supervisor:{settings.cell_name}:plc-client:sim"
        )
        log.warning("sim: created the PLC client certificate %s", info.thumbprint)
    user = None
    if settings.plc_opcua_user_file:
        user = read_user_file(Path(settings.plc_opcua_user_file))
    return OpcUaClientSecurity(
        store,
        policy=settings.plc_opcua_policy,
        trust_on_first_use=settings.sim,
        user=user,
    )
