"""Drive commands against the real mock's drives: the 402 walks, what is refused, the ledger.

What reached the bus is read from the mock's CAN journal, the drives' own state from `drives`.
"""

from __future__ import annotations

import asyncio

import pytest

from cell import Cia402State, CommandOutcome, DriveAction, RobotMode
from tests.gateways.canopen.conftest import CanMock, Gateway, eventually

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("quiet_can_logs")]


async def _controlwords(mock: CanMock, since: int, node: int) -> list[int]:
    return [
        int(e["value"])
        for e in await mock.journal(since)
        if e["kind"] == "sdo" and e.get("write") and e["node"] == node and e["od_index"] == 0x6040
    ]


async def _sent_to(mock: CanMock, since: int, node: int) -> list[dict[str, object]]:
    return [e for e in await mock.journal(since) if e["node"] == node and e["kind"] != "nmt"]


async def test_enable_walks_to_operation_enabled_and_disable_switches_off(
    can_mock: CanMock, gateway: Gateway
) -> None:
    mark = await can_mock.journal_next()
    result = await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    assert result.outcome is CommandOutcome.ACCEPTED, result.detail
    assert gateway.drive("conveyor").state is Cia402State.OPERATION_ENABLED
    assert gateway.drive("conveyor").enabled
    assert (await can_mock.drives())["conveyor"]["state"] == "OPERATION ENABLED"
    assert await _controlwords(can_mock, mark, 2) == [0x06, 0x07, 0x0F]
    # Recorded before anything was sent, and again with the outcome.
    actions = [(e.action, e.result) for e in gateway.ledger.entries]
    assert actions == [("drive.enable", "dispatched"), ("drive.enable", "accepted")]
    assert gateway.ledger.entries[0].parameters["drive"] == "conveyor"
    assert gateway.ledger.entries[0].parameters["node"] == 2
    assert gateway.ledger.entries[1].approval_id == "ap-1"
    assert result.ledger_seq == 2

    mark = await can_mock.journal_next()
    off = await gateway.executor.execute(DriveAction.DISABLE, gateway.frame(), "conveyor")
    assert off.accepted, off.detail
    assert await _controlwords(can_mock, mark, 2) == [0x06]
    assert (await can_mock.drives())["conveyor"]["state"] == "READY TO SWITCH ON"
    assert not gateway.drive("conveyor").enabled
    assert (await can_mock.drives())["gripper"]["state"] == "SWITCH ON DISABLED"


@pytest.mark.parametrize(
    ("unsafe", "robot", "outcome"),
    [
        (True, RobotMode.IDLE, CommandOutcome.REJECTED_UNSAFE),
        (False, RobotMode.RUNNING, CommandOutcome.REJECTED_NOT_READY),
    ],
)
async def test_refused_commands_send_nothing_and_are_recorded(
    can_mock: CanMock, gateway: Gateway, unsafe: bool, robot: RobotMode, outcome: CommandOutcome
) -> None:
    gateway.safety_ok = not unsafe
    gateway.robot_mode = robot
    mark = await can_mock.journal_next()
    for action in (DriveAction.ENABLE, DriveAction.FAULT_RESET):
        result = await gateway.executor.execute(action, gateway.frame(), "gripper")
        assert result.outcome is outcome, result.detail
        assert "nothing was sent" in result.detail
    await asyncio.sleep(0.1)
    sent = await _sent_to(can_mock, mark, 3)
    assert sent == [], [(e["kind"], e.get("od_index"), e.get("write")) for e in sent]
    assert [(e.action, e.result) for e in gateway.ledger.entries] == [
        ("drive.enable", outcome.value),
        ("drive.fault_reset", outcome.value),
    ]


async def test_a_late_or_replayed_frame_and_an_unknown_drive(
    can_mock: CanMock, gateway: Gateway
) -> None:
    mark = await can_mock.journal_next()
    now = gateway.clock.monotonic_ns()
    late = gateway.frame(deadline_ns=now - 1)
    assert (await gateway.executor.execute(DriveAction.ENABLE, late, "gripper")).outcome is (
        CommandOutcome.REJECTED_LATE
    )
    frame = gateway.frame()
    assert (await gateway.executor.execute(DriveAction.ENABLE, frame, "gripper")).accepted
    replay = await gateway.executor.execute(DriveAction.ENABLE, frame, "gripper")
    assert replay.outcome is CommandOutcome.REJECTED_REPLAYED
    unknown = await gateway.executor.execute(DriveAction.DISABLE, gateway.frame(), "robot")
    assert unknown.outcome is CommandOutcome.INVALID
    # Disable is never refused for its frame: late, and the gripper is switched off anyway.
    stale = gateway.frame(deadline_ns=now - 1)
    gateway.safety_ok = False
    off = await gateway.executor.execute(DriveAction.DISABLE, stale, "gripper")
    assert off.accepted, off.detail
    assert await _controlwords(can_mock, mark, 3) == [0x06, 0x07, 0x0F, 0x06]
    disable_entries = [e for e in gateway.ledger.entries if e.action == "drive.disable"]
    assert disable_entries[-2].parameters["frame_late_ms"] > 0
    assert disable_entries[-2].parameters["safety_ok"] is False


async def test_no_ledger_no_enable_but_disable_is_sent_anyway(
    can_mock: CanMock, gateway: Gateway
) -> None:
    assert (await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "gripper")).accepted
    gateway.ledger.broken = True
    mark = await can_mock.journal_next()
    refused = await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    assert refused.outcome is CommandOutcome.REJECTED_AUDIT_UNAVAILABLE
    off = await gateway.executor.execute(DriveAction.DISABLE, gateway.frame(), "gripper")
    assert off.accepted and "audit record" in off.detail
    assert await _controlwords(can_mock, mark, 2) == []
    assert await _controlwords(can_mock, mark, 3) == [0x06]
    assert gateway.executor.statistics().audit_failures >= 3


async def test_a_fault_is_reset_only_once_its_cause_is_gone(
    can_mock: CanMock, gateway: Gateway
) -> None:
    await can_mock.inject("drive-emcy", drive="gripper", code=0x2310)
    await eventually(lambda: gateway.drive("gripper").faulted, timeout_s=2, what="gripper fault")
    enable = await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "gripper")
    assert enable.outcome is CommandOutcome.REJECTED_NOT_READY
    # The mock refuses a reset while the fault stays injected: the state is not reached.
    held = await gateway.executor.execute(DriveAction.FAULT_RESET, gateway.frame(), "gripper")
    assert held.outcome is CommandOutcome.ACK_TIMEOUT, held.detail
    assert gateway.drive("gripper").faulted
    await can_mock.clear("drive-emcy")
    mark = await can_mock.journal_next()
    reset = await gateway.executor.execute(DriveAction.FAULT_RESET, gateway.frame(), "gripper")
    assert reset.accepted, reset.detail
    assert await _controlwords(can_mock, mark, 3) == [0x00, 0x80]
    drive = gateway.drive("gripper")
    assert drive.state is Cia402State.SWITCH_ON_DISABLED and drive.healthy
    await eventually(
        lambda: not gateway.drive("gripper").last_emcy.active,
        timeout_s=1,
        what="the error reset EMCY",
    )
    assert (await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "gripper")).accepted
    assert (await can_mock.drives())["gripper"]["state"] == "OPERATION ENABLED"


async def test_a_silent_drive_refuses_enable_and_a_disable_still_goes_out(
    can_mock: CanMock, gateway: Gateway
) -> None:
    assert (
        await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    ).accepted
    await can_mock.inject("drive-missing", drive="conveyor")
    await eventually(
        lambda: gateway.drive("conveyor").heartbeat_lost, timeout_s=2, what="heartbeat lost"
    )
    refused = await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    assert refused.outcome is CommandOutcome.REJECTED_NOT_READY
    mark = await can_mock.journal_next()
    off = await gateway.executor.execute(DriveAction.DISABLE, gateway.frame(), "conveyor")
    # Sent (the drive does not hear it), and said as what it is: no answer in time.
    assert off.outcome is CommandOutcome.ACK_TIMEOUT, off.detail
    writes = [
        e
        for e in await can_mock.journal(mark)
        if e["kind"] == "sdo" and e["node"] == 2 and e.get("write")
    ]
    shutdowns = [e for e in writes if e["value"] == 0x06]  # (the switch-off after the loss is 0)
    assert shutdowns and all(e["dropped"] == "missing" for e in shutdowns), writes
