"""Crash recovery: what a killed approval service left behind is restored or failed, never re-run.

A crash is what the database holds when the process dies, so these tests write that state with
the store (as the dead process had) and start a fresh service on the same file.
"""

from __future__ import annotations

import sqlite3

import pytest

from cell import ApprovalRecord, ApprovalState, CommandKind
from cell.approval import INTERRUPTED, ApprovalStore, IdentityService
from tests.cell.approval.conftest import (
    EXPIRY_S,
    Cell,
    approve,
    open_approvals,
    run_request,
    safe_snapshot,
)


def _left_behind(cell: Cell, name: str, state: ApprovalState, *, requested_ago_s: float = 1) -> str:
    """A request that a crashed service left in `state`."""
    now_ns = cell.clock.wall_ns()
    requested_ns = now_ns - round(requested_ago_s * 1e9)
    record = ApprovalRecord(
        approval_id=f"apr-{name}",
        request=run_request(),
        state=ApprovalState.PENDING,
        requested_at_ns=requested_ns,
        expires_at_ns=requested_ns + round(EXPIRY_S * 1e9),
        safety_then=safe_snapshot(),
    )
    store = ApprovalStore(cell.tmp_path / "approvals.sqlite3")
    try:
        store.insert(record)
        path = {
            ApprovalState.PENDING: [],
            ApprovalState.APPROVED: [ApprovalState.APPROVED],
            ApprovalState.EXECUTING: [ApprovalState.APPROVED, ApprovalState.EXECUTING],
        }[state]
        current = ApprovalState.PENDING
        for target in path:
            assert store.transition(record.approval_id, [current], target, decided_by="op2")
            current = target
    finally:
        store.close()
    return record.approval_id


async def test_a_restart_restores_pending_requests_and_they_can_still_be_signed(
    cell: Cell, identity: IdentityService
) -> None:
    approval_id = _left_behind(cell, "waiting", ApprovalState.PENDING)
    async with open_approvals(cell, identity) as approvals:
        assert [r.approval_id for r in (await approvals.pending()).records] == [approval_id]
        assert cell.ledger.last("approval.restored").approval_id == approval_id
        assert (await approvals.sign(approval_id, approve("op2"))).accepted
    assert cell.port.calls == []


async def test_a_restart_expires_what_timed_out_while_the_service_was_down(
    cell: Cell, identity: IdentityService
) -> None:
    approval_id = _left_behind(cell, "late", ApprovalState.PENDING, requested_ago_s=EXPIRY_S + 5)
    async with open_approvals(cell, identity) as approvals:
        record = await approvals.get(approval_id)
        assert record is not None and record.state is ApprovalState.EXPIRED
    assert cell.ledger.actions("approval.") == ["approval.expired"]


async def test_a_restart_fails_approved_and_executing_approvals_and_never_runs_them(
    cell: Cell, identity: IdentityService
) -> None:
    approved = _left_behind(cell, "approved", ApprovalState.APPROVED)
    executing = _left_behind(cell, "executing", ApprovalState.EXECUTING)
    async with open_approvals(cell, identity) as approvals:
        for approval_id, previous in ((approved, "approved"), (executing, "executing")):
            record = await approvals.get(approval_id)
            assert record is not None and record.state is ApprovalState.FAILED
            assert record.reason == INTERRUPTED
            assert "ask again" in record.reason
            entry = [
                e
                for e in cell.ledger.entries
                if e.action == "approval.abandoned" and e.approval_id == approval_id
            ]
            assert len(entry) == 1 and entry[0].parameters["previous_state"] == previous
            assert entry[0].person == "op2"
            ticket = await approvals.ticket(approval_id)
            assert ticket is not None
            offer = await ticket.lease()
            assert not offer.granted and INTERRUPTED in offer.reason
            assert await approvals.begin_execution(approval_id) == (
                "the approval is failed, not approved"
            )
            refused = await approvals.sign(approval_id, approve("sup1"))
            assert not refused.accepted and "not pending" in refused.reason
        assert await approvals.leases() == []
    # The cycle the interrupted lease may have started is stopped; nothing else is sent.
    assert cell.port.kinds == [CommandKind.STOP]
    assert cell.ledger.last("approval.restart_stop").result == "accepted"


async def test_a_restart_with_nothing_underway_sends_nothing(
    cell: Cell, identity: IdentityService
) -> None:
    _left_behind(cell, "approved", ApprovalState.APPROVED)
    async with open_approvals(cell, identity):
        pass
    assert cell.port.calls == []


async def test_a_second_restart_changes_nothing(cell: Cell, identity: IdentityService) -> None:
    _left_behind(cell, "executing", ApprovalState.EXECUTING)
    async with open_approvals(cell, identity):
        pass
    before = list(cell.ledger.entries)
    async with open_approvals(cell, identity):
        pass
    assert cell.ledger.entries == before


def test_the_database_refuses_any_step_back_in_the_state_machine(cell: Cell) -> None:
    executing = _left_behind(cell, "executing", ApprovalState.EXECUTING)
    store = ApprovalStore(cell.tmp_path / "approvals.sqlite3")
    try:
        for back in (ApprovalState.APPROVED, ApprovalState.PENDING):
            with pytest.raises(sqlite3.IntegrityError, match="transition not allowed"):
                store.transition(executing, [ApprovalState.EXECUTING], back)
        assert store.transition(executing, [ApprovalState.EXECUTING], ApprovalState.FAILED)
        with pytest.raises(sqlite3.IntegrityError):
            store.transition(executing, [ApprovalState.FAILED], ApprovalState.APPROVED)
        # And by hand, as someone with the file might try:
        conn = sqlite3.connect(cell.tmp_path / "approvals.sqlite3")
        with pytest.raises(sqlite3.IntegrityError):
            conn.execute(
                "UPDATE approvals SET state = 'approved' WHERE approval_id = ?", (executing,)
            )
        conn.close()
        record = store.get(executing)
        assert record is not None and record.state is ApprovalState.FAILED
    finally:
        store.close()


def test_frame_seq_reservations_are_durable_and_rising(cell: Cell) -> None:
    path = cell.tmp_path / "approvals.sqlite3"
    store = ApprovalStore(path)
    assert store.reserve_frame_seqs(64) == 1
    assert store.reserve_frame_seqs(64) == 65
    store.close()
    store = ApprovalStore(path)
    assert store.reserve_frame_seqs(1) == 129
    store.close()
