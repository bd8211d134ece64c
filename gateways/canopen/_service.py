"""The `gateways.canopen` process: the CAN bus, adapted to DriveStatus and DriveCommand.

It holds the one connection to the CAN bus (python-can socketcand in `--sim`, socketcan in
production), supervises the configured CiA 402 drives (`_supervisor`), serves their board as
the read-only DriveStatus and carries out DriveCommand (held by the approval service alone),
checking each command against the safety state and the cell status it mirrors from
`gateways.plc`. Every accept and reject goes to the ledger before anything is sent.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator

from cell import (
    CellStatus,
    DriveBoard,
    DriveCommandServer,
    DriveStatusServer,
    Exports,
    Feed,
    SafetySnapshot,
    ServiceContext,
    Settings,
    drive_nodes,
    mirror_safety,
    mirror_status,
    push_period_s,
    unknown_safety,
)
from gateways.canopen._bus import BusConfig
from gateways.canopen._checks import CellView
from gateways.canopen._commands import DriveCommandExecutor
from gateways.canopen._supervisor import DriveSupervisor

log = logging.getLogger(__name__)


def bus_config(settings: Settings) -> BusConfig:
    """Where the bus is: in `--sim` the mock's socketcand port, else `[canopen]`."""
    port = settings.mockplc_can_port if settings.sim else settings.canopen_port
    return BusConfig(
        interface=settings.canopen_interface,
        channel=settings.canopen_channel,
        host=settings.canopen_host,
        port=port,
    )


class SafetyWatch:
    """The mirrored safety state, with the revision of its last degradation (ok to not ok),
    which a frame decided on an older revision must not outlive."""

    def __init__(self, safety: Feed[SafetySnapshot], status: Feed[CellStatus]) -> None:
        self._safety = safety
        self._status = status
        self.degraded_at_revision = 0

    async def follow(self) -> None:
        """Note every degradation, until cancelled."""
        was_ok = False
        async for snapshot in self._safety.follow():
            if was_ok and not snapshot.ok:
                self.degraded_at_revision = snapshot.revision
            was_ok = snapshot.ok

    def view(self) -> CellView:
        """The cell now, for the command checks."""
        return CellView(self._safety.latest, self.degraded_at_revision, self._status.latest)


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Connect to the CAN bus, supervise the drives, and serve their board and commands."""
    settings = context.settings
    # canopen and python-can log every SDO timeout and every reconnect attempt; the bus and the
    # supervisor log an outage and a missing drive once.
    logging.getLogger("canopen").setLevel(logging.CRITICAL)
    logging.getLogger("can").setLevel(logging.CRITICAL)
    nodes = drive_nodes(settings)
    config = bus_config(settings)
    board: Feed[DriveBoard] = Feed(
        DriveBoard.unknown(nodes, config.address, "the CAN bus is not connected yet")
    )
    safety: Feed[SafetySnapshot] = Feed(unknown_safety())
    status: Feed[CellStatus] = Feed(CellStatus.unknown())
    context.tasks.create_task(
        mirror_safety(context.grants, safety, context.clock, settings.plc_data_age_limit_ms)
    )
    context.tasks.create_task(mirror_status(context.grants, status, context.clock))
    watch = SafetyWatch(safety, status)
    context.tasks.create_task(watch.follow())
    async with DriveSupervisor(
        config,
        context.clock,
        nodes,
        heartbeat_timeout_ms=settings.canopen_heartbeat_timeout_ms,
        sdo_timeout_s=settings.canopen_sdo_timeout_s,
        on_board=board.publish,
        push_period_s=push_period_s(settings.canopen_data_age_limit_ms),
    ) as supervisor:
        executor = DriveCommandExecutor(
            supervisor,
            context.clock,
            watch.view,
            context.recorder(),
            data_age_limit_ms=settings.plc_data_age_limit_ms,
        )
        log.info(
            "supervising drives on the CAN bus",
            extra={
                "can_bus": config.address,
                "drives": ",".join(f"{name}={node}" for name, node in nodes),
                "heartbeat_timeout_ms": settings.canopen_heartbeat_timeout_ms,
            },
        )
        yield Exports(
            servers={
                "driveStatus": DriveStatusServer(board, context.tasks),
                "driveCommand": DriveCommandServer(executor),
            }
        )
