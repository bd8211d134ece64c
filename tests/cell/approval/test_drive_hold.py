"""Drives hold the cell: no run is asked, signed, started or resumed while a drive has a problem
(missing, silent, faulted, not operational, or the drive state unknown), and a drive problem
during a cycle voids its lease, which stops the cycle. A disabled, healthy drive holds nothing."""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest

from cell import ApprovalState, CommandKind, CommandOutcome, NmtState, RobotMode
from cell._drivetypes import Cia402State
from cell.approval import ApprovalService, CycleLease, IdentityService, LeaseEnd
from tests.cell.approval.conftest import (
    Cell,
    approve,
    drive_board,
    healthy_drive,
    open_approvals,
    run_request,
    settle,
)

LOST_CONVEYOR = healthy_drive("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True)
HOLDING = "the drives hold the cell: drive conveyor heartbeat lost"


@pytest.fixture
async def service(cell: Cell, identity: IdentityService) -> AsyncIterator[ApprovalService]:
    async with open_approvals(cell, identity, drives=True) as approvals:
        yield approvals


async def _approved_lease(service: ApprovalService) -> CycleLease:
    asked = await service.ask(run_request())
    assert asked.accepted, asked.reason
    assert (await service.sign(asked.approval_id, approve("op2"))).accepted
    offer = await service.wait_for_lease(asked.approval_id)
    assert isinstance(offer.lease, CycleLease)
    return offer.lease


@pytest.mark.parametrize(
    ("conveyor", "reason"),
    [
        (LOST_CONVEYOR, HOLDING),
        (
            healthy_drive("conveyor", 2, present=False),
            "the drives hold the cell: drive conveyor (node 2) is missing",
        ),
        (
            healthy_drive("conveyor", 2, state=Cia402State.FAULT, statusword=0x08),
            "the drives hold the cell: drive conveyor in fault",
        ),
        (
            healthy_drive("conveyor", 2, nmt=NmtState.PRE_OPERATIONAL),
            "the drives hold the cell: drive conveyor is pre-operational, not operational",
        ),
    ],
)
async def test_a_run_is_not_asked_for_while_a_drive_has_a_problem(
    service: ApprovalService, cell: Cell, conveyor: object, reason: str
) -> None:
    await cell.drives.publish(drive_board(2, conveyor=conveyor))  # type: ignore[arg-type]
    outcome = await service.ask(run_request())
    assert not outcome.accepted and outcome.reason == reason
    assert cell.ledger.last("approval.request").parameters["reason"] == reason


async def test_an_unknown_drive_state_holds_the_cell(service: ApprovalService, cell: Cell) -> None:
    await cell.drives.publish(cell.drives.latest.lost("nothing from gateways.canopen for 612 ms"))
    outcome = await service.ask(run_request())
    assert not outcome.accepted
    assert outcome.reason == (
        "the drives hold the cell: the drive state is unknown "
        "(nothing from gateways.canopen for 612 ms)"
    )


async def test_a_disabled_but_healthy_drive_does_not_hold_a_start(
    service: ApprovalService, cell: Cell
) -> None:
    switched_off = healthy_drive("conveyor", 2, state=Cia402State.SWITCH_ON_DISABLED)
    await cell.drives.publish(drive_board(2, conveyor=switched_off))
    lease = await _approved_lease(service)
    assert (await lease.run()).accepted


async def test_a_signature_and_a_run_are_refused_while_a_drive_has_a_problem(
    service: ApprovalService, cell: Cell
) -> None:
    asked = await service.ask(run_request())
    await cell.drives.publish(drive_board(2, conveyor=LOST_CONVEYOR))
    refused = await service.sign(asked.approval_id, approve("op2"))
    assert not refused.accepted
    assert refused.reason == f"not approved: {HOLDING}; the request stays pending"
    await cell.drives.publish(drive_board(3))
    lease = await _approved_lease(service)
    await cell.drives.publish(drive_board(4, conveyor=LOST_CONVEYOR))
    not_run = await lease.run()
    assert not_run.outcome is CommandOutcome.REJECTED_NOT_READY
    assert not_run.detail == f"Not run: {HOLDING}. The lease stays valid; nothing was sent."
    assert cell.port.calls == []


async def test_a_drive_problem_mid_cycle_voids_the_lease_and_stops_the_cycle(
    service: ApprovalService, cell: Cell
) -> None:
    lease = await _approved_lease(service)
    assert (await lease.run()).accepted
    assert cell.status.latest.robot_mode is RobotMode.RUNNING
    await cell.drives.publish(drive_board(2, conveyor=LOST_CONVEYOR))
    await settle()
    state = await lease.state()
    assert not state.alive and lease.ended is LeaseEnd.DRIVE_PROBLEM
    assert state.reason == "drive problem: drive conveyor heartbeat lost"
    assert cell.port.kinds == [CommandKind.SELECT_PROGRAM, CommandKind.START, CommandKind.STOP]
    died = cell.ledger.last("approval.lease_died")
    assert died.result == "drive_problem" and died.parameters["stop_outcome"] == "accepted"
    record = await service.get(lease.approval_id)
    assert record is not None and record.state is ApprovalState.EXECUTED
    # Resuming needs a fresh approval: this lease grants nothing any more.
    assert not (await lease.resume()).accepted and not await lease.keep_alive()
    await cell.drives.publish(drive_board(3))
    await settle()
    assert not lease.alive and len(cell.port.calls) == 3


async def test_a_service_without_drives_is_not_held(approvals: ApprovalService, cell: Cell) -> None:
    await cell.drives.publish(drive_board(2, conveyor=LOST_CONVEYOR))  # not the service's board
    lease = await _approved_lease(approvals)
    assert (await lease.run()).accepted
    await settle()
    assert lease.alive and cell.status.latest.program_running
