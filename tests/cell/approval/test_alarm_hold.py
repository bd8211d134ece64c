"""Latched alarms hold the cell: no request, signature or run while one is not reset."""

from __future__ import annotations

from cell import AlarmInfo, AlarmPriority, AlarmState, ApprovalState, CommandOutcome
from cell.approval import ApprovalService, CycleLease
from tests.cell.approval.conftest import Cell, approve, run_request, settle

ESTOP = AlarmInfo(
    key="safety.estop",
    text="Emergency stop pressed",
    priority=AlarmPriority.CRITICAL,
    state=AlarmState.UNACK_ACTIVE,
    latched=True,
    shelved=False,
    suppressed=False,
    out_of_service=False,
    first_out=True,
    chattering=False,
    silenced=False,
    since_ns=1,
    action="Inspect the cell, then reset this alarm.",
)


async def test_a_request_is_refused_while_a_latched_alarm_is_not_reset(
    approvals: ApprovalService, cell: Cell
) -> None:
    await cell.alarms.publish((ESTOP,))
    outcome = await approvals.ask(run_request())
    assert not outcome.accepted
    assert "latched alarm is not reset: Emergency stop pressed (safety.estop)" in outcome.reason
    refused = cell.ledger.last("approval.request")
    assert refused.result == "refused" and "safety.estop" in refused.parameters["reason"]


async def test_a_signature_is_refused_naming_the_alarm_and_accepted_after_its_reset(
    approvals: ApprovalService, cell: Cell
) -> None:
    outcome = await approvals.ask(run_request())
    assert outcome.accepted
    await cell.alarms.publish((ESTOP,))  # tripped, released and reset at the cell since
    refused = await approvals.sign(outcome.approval_id, approve("op2"))
    assert not refused.accepted and "Emergency stop pressed (safety.estop)" in refused.reason
    record = await approvals.get(outcome.approval_id)
    assert record is not None and record.state is ApprovalState.PENDING, "it stays pending"
    await cell.alarms.publish(())  # an operator reset the alarm in the console
    assert (await approvals.sign(outcome.approval_id, approve("op2"))).accepted


async def test_an_unknown_alarm_state_holds_the_cell_too(
    approvals: ApprovalService, cell: Cell
) -> None:
    await cell.alarms.publish(None)  # the alarms service is restarting
    outcome = await approvals.ask(run_request())
    assert not outcome.accepted and "alarm state is unknown" in outcome.reason


async def test_a_lease_does_not_run_while_a_latched_alarm_stands_and_stays_valid(
    approvals: ApprovalService, cell: Cell
) -> None:
    outcome = await approvals.ask(run_request())
    assert (await approvals.sign(outcome.approval_id, approve("op2"))).accepted
    offer = await approvals.wait_for_lease(outcome.approval_id)
    assert isinstance(offer.lease, CycleLease)
    await cell.alarms.publish((ESTOP,))
    refused = await offer.lease.run()
    assert refused.outcome is CommandOutcome.REJECTED_NOT_READY
    assert "safety.estop" in refused.detail and cell.port.calls == []
    await cell.alarms.publish(())
    await settle()
    assert (await offer.lease.run()).accepted
