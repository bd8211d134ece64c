"""The `gateways.canopen` process in a simulated cell: its board and its commands through the
capabilities the launcher grants (DriveStatus as the console holds it, DriveCommand as the
approval service does), the mock's drives and the ledger as the evidence on the other side."""

from __future__ import annotations

import asyncio
import time
from typing import Any

import pytest

from cell import (
    Actor,
    Cia402State,
    CommandFrame,
    CommandOutcome,
    DriveAction,
    DriveBoard,
    DriveCommandClient,
    DriveStatusClient,
    Feed,
    NmtState,
    schema,
)
from cell._caps import SafetyStateClient
from cell.audit import ledger_paths, search
from tests.gateways.canopen.conftest import eventually

pytestmark = pytest.mark.timeout(180)


async def _clients(
    launcher: Any,
) -> tuple[DriveStatusClient, DriveCommandClient, SafetyStateClient]:
    status = await launcher._wrap_grant("web", "driveStatus", True)
    command = await launcher._wrap_grant("cell.approval", "driveCommand", True)
    safety = await launcher._wrap_grant("jobs", "safetyState", True)
    return (
        DriveStatusClient(schema.drives.DriveStatus._new_client(status)),
        DriveCommandClient(schema.drives.DriveCommand._new_client(command)),
        SafetyStateClient(schema.safety.SafetyState._new_client(safety)),
    )


async def test_drives_in_a_sim_cell_boot_enable_and_lose_their_heartbeat(
    launcher: Any, mock_plc: Any
) -> None:
    drive_status, drive_command, safety = await _clients(launcher)

    async def operational() -> DriveBoard | None:
        board = await drive_status.current()
        ok = all(d.nmt is NmtState.OPERATIONAL and d.healthy for d in board.drives)
        return board if ok and board.bus_up else None

    board = await eventually(operational, timeout_s=20, what="both drives operational")
    assert [d.name for d in board.drives] == ["conveyor", "gripper"]
    assert board.source.startswith("socketcand://127.0.0.1:")
    await eventually(lambda: _safe(safety), timeout_s=10, what="safety ok")
    snapshot = await safety.current()
    now = time.monotonic_ns()
    frame = CommandFrame(
        1, now, now + 3_000_000_000, snapshot.mode, Actor("cell.approval", "op1"), "ap-7",
        snapshot.revision,
    )  # fmt: skip
    result = await drive_command.execute(DriveAction.ENABLE, frame, "conveyor")
    assert result.outcome is CommandOutcome.ACCEPTED, result.detail
    board = await drive_status.current()
    assert board.drive("conveyor").state is Cia402State.OPERATION_ENABLED
    mock_drives = {d["name"]: d for d in mock_plc.request({"op": "drives"})["drives"]}
    assert mock_drives["conveyor"]["state"] == "OPERATION ENABLED"
    assert mock_drives["gripper"]["state"] == "SWITCH ON DISABLED"
    records = search(ledger_paths(launcher._settings.state_dir).db, action_prefix="drive.")
    assert [(r.action, r.result) for r in records] == [
        ("drive.enable", "dispatched"),
        ("drive.enable", "accepted"),
    ]
    assert records[0].approval_id == "ap-7"

    # A heartbeat loss reaches a subscriber within the timeout + 100 ms.
    feed: Feed[DriveBoard] = Feed(board)
    subscription = await drive_status.mirror_into(feed)
    try:
        injected = time.monotonic()
        mock_plc.inject("drive-heartbeat-loss", drive="conveyor")
        deadline = injected + 3
        while not feed.latest.drive("conveyor").heartbeat_lost:
            assert time.monotonic() < deadline, feed.latest
            await asyncio.sleep(0.002)
        latency_ms = (time.monotonic() - injected) * 1000
        assert latency_ms <= launcher._settings.canopen_heartbeat_timeout_ms + 100, latency_ms
    finally:
        await subscription.cancel()
        mock_plc.clear("drive-heartbeat-loss")


async def _safe(safety: SafetyStateClient) -> bool:
    return (await safety.current()).ok
