"""The alarm service fed by a drive feed on a fake clock: a board the gateway stops standing
behind (the mirror's own aging) becomes one status-lost alarm, and a fresh one clears it; an EMCY
on a live board is raised at once."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import pytest

from alarms._drivedefs import definitions_for
from alarms._journal import journal_path, open_journal
from alarms._service import AlarmService
from cell import DriveBoard, FakeClock, Feed
from cell._drivemirror import DriveMirror
from tests.alarms.alarm_support import running_status, snapshot
from tests.alarms.drive_support import NODES, board, emcy, healthy
from tests.alarms.test_service import listed, until

pytestmark = pytest.mark.timeout(20)
LIMIT_MS = 500


async def test_a_silent_gateway_is_one_status_lost_alarm_and_a_live_board_clears_it(
    tmp_path: Path,
) -> None:
    clock = FakeClock(monotonic_ns=1_000_000_000)
    safety, status = Feed(snapshot()), Feed(running_status())
    drives: Feed[DriveBoard] = Feed(DriveBoard.unknown(NODES, "", "nothing heard yet"))
    mirror = DriveMirror(drives, clock, LIMIT_MS)

    def fresh(revision: int = 1) -> DriveBoard:
        return dataclasses.replace(
            board(revision=revision), checked_at_mono_ns=clock.monotonic_ns()
        )

    async with open_journal(journal_path(tmp_path)) as journal:
        service = AlarmService(
            definitions_for(NODES), journal, clock, None, drive_age_limit_ms=LIMIT_MS
        )
        await service.restore()
        watch = asyncio.create_task(mirror.watch())
        runner = asyncio.create_task(service.run(safety, status, drives))
        try:
            await mirror.accept(fresh())
            await until(lambda: service.engine.statistics()["active"] == 0, "a quiet start")
            # The gateway falls silent: the mirror ages the board out, the alarm rides its
            # on-delay, then stands alone (no heartbeat alarm per drive).
            for _ in range(16):
                await clock.advance(0.1)
                await asyncio.sleep(0.01)
            await until(lambda: "drive.status_lost" in listed(service), "the status-lost alarm")
            assert set(listed(service)) == {"drive.status_lost"}
            await mirror.accept(fresh(revision=2))
            await until(
                lambda: listed(service)["drive.status_lost"].state.value == "returned_unack",
                "the status-lost alarm cleared",
            )
            gripper = healthy("gripper", 3, last_emcy=emcy(0x2310, 0x03, "Continuous over-current"))
            await mirror.accept(
                dataclasses.replace(
                    board(gripper, revision=3), checked_at_mono_ns=clock.monotonic_ns()
                )
            )
            await until(lambda: "drive.gripper.emcy" in listed(service), "the EMCY alarm")
        finally:
            for task in (watch, runner):
                task.cancel()
            await asyncio.gather(watch, runner, return_exceptions=True)
