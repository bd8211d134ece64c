"""No motion without a lease: the approval service stops a robot no lease covers."""

from __future__ import annotations

import dataclasses

from cell import (
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
    RobotMode,
)
from cell.approval import ApprovalService, CycleLease
from tests.cell.approval.conftest import Cell, approve, run_request, settle


async def _running_by_hand(cell: Cell) -> None:
    """Someone starts the robot at the cell's own panel."""
    latest = cell.status.latest
    await cell.status.publish(
        dataclasses.replace(
            latest,
            revision=latest.revision + 1,
            robot_mode=RobotMode.RUNNING,
            program_running=True,
            active_program=1,
            read_at_mono_ns=cell.clock.monotonic_ns(),
        )
    )
    await settle()


async def test_a_robot_started_by_hand_is_stopped_and_the_reason_ledgered(
    approvals: ApprovalService, cell: Cell
) -> None:
    # A PLC that acknowledges the stop while the robot keeps running (say a stuck contactor).
    async def stop_ignored(
        kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        cell.port.calls.append((kind, frame, program))
        return CommandResult(CommandOutcome.ACCEPTED, "The robot stopped.")

    cell.port.execute = stop_ignored  # type: ignore[method-assign]
    await _running_by_hand(cell)
    await cell.clock.advance(0.2)
    assert cell.port.kinds == [], "a moment for a lease's own stop first"
    await cell.clock.advance(0.15)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP]
    entry = cell.ledger.last("approval.unleased_motion_stop")
    assert "no cycle lease is alive" in entry.parameters["reason"]
    assert entry.parameters["robot_mode"] == "running" and entry.parameters["attempt"] == 1
    # Still running: stopped again after a pause that grows, not in a tight loop.
    await cell.clock.advance(0.9)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP]
    await cell.clock.advance(0.2)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP] * 2
    await cell.clock.advance(1.9)
    await settle()
    assert len(cell.port.kinds) == 2
    await cell.clock.advance(0.2)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP] * 3
    assert approvals.statistics()["unleased_motion_stops"] == 3


async def test_a_stopped_robot_is_left_alone_once_it_stops(
    approvals: ApprovalService, cell: Cell
) -> None:
    await _running_by_hand(cell)
    await cell.clock.advance(0.35)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP]  # the fake PLC stops the robot
    assert not cell.status.latest.moving
    await cell.clock.advance(5)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP]


async def test_a_running_lease_covers_its_motion(approvals: ApprovalService, cell: Cell) -> None:
    outcome = await approvals.ask(run_request(runs=3))
    assert (await approvals.sign(outcome.approval_id, approve("op2"))).accepted
    offer = await approvals.wait_for_lease(outcome.approval_id)
    assert isinstance(offer.lease, CycleLease)
    assert (await offer.lease.run()).accepted
    for _ in range(5):
        await offer.lease.keep_alive()
        await cell.clock.advance(1)
    await settle()
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START]
    assert "approval.unleased_motion_stop" not in cell.ledger.actions()


async def test_an_unreadable_status_with_the_link_up_gets_one_stop_per_episode(
    approvals: ApprovalService, cell: Cell
) -> None:
    corrupt = dataclasses.replace(
        CellStatus.unknown(), revision=cell.status.latest.revision + 1, link_up=True
    )
    await cell.status.publish(corrupt)
    await settle()
    await cell.clock.advance(0.35)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP]
    entry = cell.ledger.last("approval.unleased_motion_stop")
    assert "cannot be trusted" in entry.parameters["reason"]
    assert entry.parameters["status_known"] is False
    await cell.clock.advance(10)
    await settle()
    assert cell.port.kinds == [CommandKind.STOP], "no answer could show more were needed"


async def test_a_lost_link_is_not_a_reason_to_stop(approvals: ApprovalService, cell: Cell) -> None:
    await cell.status.publish(CellStatus.unknown())  # link down: nothing can be written anyway
    await cell.clock.advance(2)
    await settle()
    assert cell.port.kinds == []


async def test_a_status_flipping_between_moving_and_unreadable_is_still_stopped(
    approvals: ApprovalService, cell: Cell
) -> None:
    # A PLC refusing every other read (an exception storm): the robot reads running, then
    # unreadable, then running again, every 0.1 s. That is one episode, not a new one per flip.
    await _running_by_hand(cell)
    running = cell.status.latest
    unreadable = dataclasses.replace(CellStatus.unknown(), link_up=True)
    for flip in range(4):
        await cell.clock.advance(0.1)
        seen = unreadable if flip % 2 == 0 else running
        revision = cell.status.latest.revision + 1
        await cell.status.publish(dataclasses.replace(seen, revision=revision))
        await settle()
        if flip < 2:
            assert cell.port.kinds == [], "a moment for a lease's own stop first"
    assert cell.port.kinds == [CommandKind.STOP], "stopped once the settle time was up"
