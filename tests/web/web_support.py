"""Shared by the web console tests: sample snapshots, the feeds, the running server."""

from __future__ import annotations

import asyncio
import dataclasses
from dataclasses import dataclass

from cell._feed import Feed
from cell._types import (
    CellMode,
    CellStatus,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    StopCause,
)
from web._server import ConsoleServer

# 2023-11-14T22:13:20Z, a round wall time so expected ISO strings are easy to read.
LINK_SINCE_NS = 1_700_000_000_000_000_000
LINK_SINCE_ISO = "2023-11-14T22:13:20Z"


def safe_snapshot(revision: int = 1) -> SafetySnapshot:
    """A snapshot with every safety condition met, in automatic mode."""
    return SafetySnapshot(
        revision=revision,
        ok=True,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=CellMode.AUTO,
        age_ms=12,
        source="modbus://127.0.0.1:5020",
        taken_at_ns=LINK_SINCE_NS + 5_000_000_000,
        event_counter=3,
        link_up=True,
    )


def estop_snapshot(revision: int = 2) -> SafetySnapshot:
    """The snapshot after someone pressed the e-stop: not ok, reset needed, outputs off."""
    return dataclasses.replace(
        safe_snapshot(revision),
        ok=False,
        reasons=(
            SafetyReason.ESTOP,
            SafetyReason.SAFETY_RESET_REQUIRED,
            SafetyReason.SAFE_OUTPUTS_OFF,
        ),
        stop_cause=StopCause.ESTOP,
    )


def running_cell_status(cycle_count: int = 41, revision: int = 1) -> CellStatus:
    """A cell running program 7 with a link up since LINK_SINCE_NS."""
    return dataclasses.replace(
        CellStatus.unknown(),
        revision=revision,
        link_up=True,
        link_since_ns=LINK_SINCE_NS,
        plc_state=2,
        robot_mode=RobotMode.RUNNING,
        program_running=True,
        active_program=7,
        cycle_count=cycle_count,
        parts_good=cycle_count - 1,
        parts_bad=1,
        comm_watchdog_ok=True,
    )


@dataclass
class Feeds:
    """The two feeds the console reads, as the RPC layer would publish into them."""

    safety: Feed[SafetySnapshot]
    cell: Feed[CellStatus]


@dataclass
class RunningConsole:
    """The console served by a real uvicorn on a loopback port."""

    base_url: str
    server: ConsoleServer
    serving: asyncio.Task[None]

    async def stop(self, timeout_s: float = 3.0) -> None:
        """Ask uvicorn to exit and wait for it, failing when shutdown hangs."""
        self.server.should_exit = True
        async with asyncio.timeout(timeout_s):
            await self.serving
