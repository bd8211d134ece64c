"""The `gateways.canopen` process: the CAN bus, adapted to DriveStatus and DriveCommand.

SKELETON (issue 14, being built): it serves a board on which every configured drive is unknown,
re-sent every push period, and refuses every command. The bus side replaces it.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import AsyncIterator

from cell import (
    DRIVE_PUSH_PERIOD_S,
    CommandFrame,
    CommandOutcome,
    CommandResult,
    DriveAction,
    DriveBoard,
    DriveCommandServer,
    DriveStatusServer,
    Exports,
    Feed,
    ServiceContext,
    drive_nodes,
)


class _RefuseAll:
    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        return CommandResult(CommandOutcome.LINK_DOWN, "the CAN bus is not connected")


@contextlib.asynccontextmanager
async def build(context: ServiceContext) -> AsyncIterator[Exports]:
    """Serve the drive board and the drive commands."""
    settings = context.settings
    source = f"socketcand://{settings.canopen_host}:{settings.mockplc_can_port}/can0"
    board = DriveBoard.unknown(drive_nodes(settings), source, "the CAN bus is not connected")
    feed: Feed[DriveBoard] = Feed(board)

    async def confirm() -> None:
        while True:
            await feed.publish(
                dataclasses.replace(feed.latest, checked_at_mono_ns=context.clock.monotonic_ns())
            )
            await context.clock.sleep(DRIVE_PUSH_PERIOD_S)

    context.tasks.create_task(confirm())
    yield Exports(
        servers={
            "driveStatus": DriveStatusServer(feed, context.tasks),
            "driveCommand": DriveCommandServer(_RefuseAll()),
        }
    )
