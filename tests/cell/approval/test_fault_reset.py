"""A robot fault reset behind approval: asked, signed by a second person, sent once."""

from __future__ import annotations

import dataclasses

from cell import Actor, ApprovalAction, ApprovalRequest, ApprovalState, CommandKind, RobotMode
from cell.approval import ApprovalService
from tests.cell.approval.conftest import Cell, approve, estop_snapshot, settle


def _reset_request(person: str = "op1") -> ApprovalRequest:
    return ApprovalRequest(
        action=ApprovalAction.FAULT_RESET,
        job_order_id="",
        program=0,
        runs=1,
        requester=Actor(service="jobs", person=person, terminal="console-1"),
        via="web",
    )


async def _fault(cell: Cell, code: int = 17) -> None:
    latest = cell.status.latest
    await cell.status.publish(
        dataclasses.replace(
            latest,
            revision=latest.revision + 1,
            robot_mode=RobotMode.FAULT,
            faulted=True,
            robot_fault_code=code,
            read_at_mono_ns=cell.clock.monotonic_ns(),
        )
    )
    await settle()


async def test_a_signed_fault_reset_sends_fault_reset_once(
    approvals: ApprovalService, cell: Cell
) -> None:
    await _fault(cell)
    asked = await approvals.ask(_reset_request())
    assert asked.accepted, asked.reason
    own = await approvals.sign(asked.approval_id, approve("op1"))
    assert not own.accepted and "four-eyes" in own.reason
    decision = await approvals.sign(asked.approval_id, approve("op2"))
    assert decision.accepted and "fault reset accepted" in decision.reason
    assert cell.port.kinds == [CommandKind.FAULT_RESET]
    frame = cell.port.calls[0][1]
    assert frame.approval_id == asked.approval_id and frame.source.person == "op2"
    record = await approvals.get(asked.approval_id)
    assert record is not None and record.state is ApprovalState.EXECUTED
    entry = cell.ledger.last("approval.fault_reset")
    assert (entry.person, entry.result) == ("op2", "accepted")
    again = await approvals.sign(asked.approval_id, approve("sup1"))
    assert not again.accepted and cell.port.kinds == [CommandKind.FAULT_RESET]


async def test_a_fault_reset_is_refused_without_a_fault_or_on_an_unsafe_cell(
    approvals: ApprovalService, cell: Cell
) -> None:
    nothing = await approvals.ask(_reset_request())
    assert not nothing.accepted and "no fault to reset" in nothing.reason
    await _fault(cell)
    asked = await approvals.ask(_reset_request())
    assert asked.accepted
    await cell.safety.publish(estop_snapshot(cell.safety.latest.revision + 1))
    refused = await approvals.sign(asked.approval_id, approve("op2"))
    assert not refused.accepted and "Emergency stop pressed" in refused.reason
    assert cell.port.calls == [], "a fault reset is never a safety reset"


async def test_a_fault_reset_names_no_program(approvals: ApprovalService, cell: Cell) -> None:
    await _fault(cell)
    bad = dataclasses.replace(_reset_request(), program=2)
    asked = await approvals.ask(bad)
    assert not asked.accepted and "names no program" in asked.reason
