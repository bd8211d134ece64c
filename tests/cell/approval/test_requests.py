"""Requests and signatures: what may be asked, who may sign, and every refusal in the ledger."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from cell import (
    Actor,
    ApprovalAction,
    ApprovalRequest,
    ApprovalState,
    CellMode,
    RobotMode,
    Role,
    Signature,
)
from cell.approval import (
    POLICIES,
    WRONG_CREDENTIALS,
    ActionPolicy,
    ApprovalService,
    IdentityService,
    IdentityStore,
    LoginLimits,
)
from tests.cell.approval.conftest import (
    EXPIRY_S,
    Cell,
    approve,
    estop_snapshot,
    open_approvals,
    ready_status,
    reject,
    run_request,
    safe_snapshot,
    settle,
)


async def _asked(approvals: ApprovalService, request: ApprovalRequest | None = None) -> str:
    outcome = await approvals.ask(request or run_request())
    assert outcome.accepted, outcome.reason
    return outcome.approval_id


async def test_a_request_is_stored_and_recorded_with_the_safety_seen_then(
    approvals: ApprovalService, cell: Cell
) -> None:
    outcome = await approvals.ask(run_request(person="OP1"))
    assert outcome.accepted and outcome.reason == "waiting for approval"
    assert outcome.approval_id.startswith("apr-") and outcome.ticket is not None
    record = await approvals.get(outcome.approval_id)
    assert record is not None
    assert record.state is ApprovalState.PENDING
    assert record.request.requester == Actor("jobs", "op1", "console-1")
    assert record.request.program == 2 and record.request.runs == 3
    assert record.safety_then == cell.safety.latest
    assert record.robot_mode_then is RobotMode.IDLE
    assert record.expires_at_ns - record.requested_at_ns == EXPIRY_S * 10**9
    entry = cell.ledger.last("approval.request")
    assert (entry.person, entry.result, entry.approval_id) == (
        "op1",
        "accepted",
        record.approval_id,
    )
    assert entry.safety_revision == cell.safety.latest.revision and entry.cell_mode == "auto"
    assert entry.parameters["program"] == 2 and entry.parameters["via"] == "web"
    assert [r.approval_id for r in (await approvals.pending()).records] == [record.approval_id]


async def test_an_operator_may_ask_while_the_door_is_open(
    approvals: ApprovalService, cell: Cell
) -> None:
    await cell.safety.publish(estop_snapshot(2))
    approval_id = await _asked(approvals)
    record = await approvals.get(approval_id)
    assert record is not None and not record.safety_then.ok
    queue = await approvals.pending()
    assert not queue.safety_now.ok and not queue.records[0].safety_then.ok


@pytest.mark.parametrize(
    ("request_", "reason"),
    [
        (run_request(program=9), "program 9 is not one of this cell's programs (1, 2, 3, 4, 5)"),
        (run_request(runs=0), "runs must be 1..100000, got 0"),
        (run_request(person="nobody"), "'nobody' is not a known, enabled user"),
        (run_request(person=""), "the request names no person"),
        (run_request(person="viewer"), "viewer (viewer) may not ask for approval"),
        (run_request(via="email"), "via must be one of cli, mes, web"),
        (
            run_request(action=ApprovalAction.FAULT_RESET),
            "a fault reset names no program and runs once (program 0, runs 1)",
        ),
        (
            run_request(action=ApprovalAction.DRIVE_ENABLE, program=0, runs=1),
            "drive_enable names its drive and nothing else (parameter drive)",
        ),
        (run_request(parameters={"drive": "conveyor"}), "run_program takes no parameters"),
        (run_request(job_order_id="x" * 500), "at most 128 characters"),
    ],
)
async def test_requests_that_may_not_be_asked_are_refused_and_recorded(
    approvals: ApprovalService, cell: Cell, request_: ApprovalRequest, reason: str
) -> None:
    outcome = await approvals.ask(request_)
    assert not outcome.accepted and outcome.ticket is None
    assert reason in outcome.reason
    entry = cell.ledger.last("approval.request")
    assert entry.result == "refused" and reason in str(entry.parameters["reason"])
    assert (await approvals.pending()).records == ()


async def test_mes_may_ask_and_a_disabled_operator_may_not(
    approvals: ApprovalService, identity_store: IdentityStore
) -> None:
    assert (await approvals.ask(run_request(person="mes", via="mes"))).accepted
    identity_store.set_disabled("op1", True)
    refused = await approvals.ask(run_request(person="op1"))
    assert not refused.accepted and "not a known, enabled user" in refused.reason


async def test_four_eyes_the_requester_cannot_approve_a_second_operator_can(
    approvals: ApprovalService, cell: Cell
) -> None:
    approval_id = await _asked(approvals)
    own = await approvals.sign(approval_id, approve("op1"))
    assert not own.accepted
    assert own.reason == "four-eyes: op1 asked for this, so another person must approve it"
    assert own.record is not None and own.record.state is ApprovalState.PENDING
    refused = cell.ledger.last("approval.sign_refused")
    assert (refused.person, refused.result, refused.approval_id) == (
        "op1",
        "four_eyes",
        approval_id,
    )

    decision = await approvals.sign(approval_id, approve("op2", comment="checked the fixture"))
    assert decision.accepted and decision.reason == "approved"
    record = decision.record
    assert record is not None and record.state is ApprovalState.APPROVED
    assert (record.decided_by, record.meaning, record.comment) == (
        "op2",
        "approve",
        "checked the fixture",
    )
    assert record.decided_terminal == "console-2"
    entry = cell.ledger.last("approval.approve")
    assert entry.person == "op2" and entry.parameters["comment"] == "checked the fixture"
    assert entry.safety_revision == cell.safety.latest.revision
    assert [lease.approval_id for lease in await approvals.leases()] == [approval_id]


async def test_a_supervisor_approves_their_own_request_only_where_the_policy_says(
    cell: Cell, identity: IdentityService
) -> None:
    async with open_approvals(cell, identity) as approvals:
        approval_id = await _asked(approvals, run_request(person="sup1"))
        refused = await approvals.sign(approval_id, approve("sup1"))
        assert not refused.accepted and refused.reason.startswith("four-eyes")
    policies = dict(POLICIES)
    policies[ApprovalAction.RUN_PROGRAM] = ActionPolicy(
        ApprovalAction.RUN_PROGRAM,
        executable=True,
        self_approval_roles=frozenset({Role.SUPERVISOR}),
    )
    async with open_approvals(cell, identity, policies=policies) as approvals:
        approval_id = await _asked(approvals, run_request(person="sup1"))
        assert (await approvals.sign(approval_id, approve("sup1"))).accepted
        approval_id = await _asked(approvals, run_request(person="op1"))
        assert not (await approvals.sign(approval_id, approve("op1"))).accepted


@pytest.mark.parametrize("signer", ["viewer", "mes"])
async def test_viewers_and_the_mes_cannot_sign(
    approvals: ApprovalService, cell: Cell, signer: str
) -> None:
    approval_id = await _asked(approvals)
    for signature in (approve(signer), reject(signer)):
        decision = await approvals.sign(approval_id, signature)
        assert not decision.accepted
        assert decision.reason == (
            f"{signer} ({signer}) may not sign approvals: that needs the operator, supervisor "
            "or admin role"
        )
        assert cell.ledger.last("approval.sign_refused").result == "role"
    assert (await approvals.get(approval_id)).state is ApprovalState.PENDING  # type: ignore[union-attr]


async def test_a_wrong_password_is_refused_and_recorded(
    approvals: ApprovalService, cell: Cell
) -> None:
    approval_id = await _asked(approvals)
    for signature in (approve("op2", password="op1-sim"), approve("intruder")):
        decision = await approvals.sign(approval_id, signature)
        assert not decision.accepted and decision.reason == WRONG_CREDENTIALS
    refusals = [e for e in cell.ledger.entries if e.action == "approval.sign_refused"]
    assert [(e.person, e.result) for e in refusals] == [
        ("op2", "wrong_password"),
        ("intruder", "unknown_user"),
    ]
    assert all(e.approval_id == approval_id for e in refusals)


async def test_wrong_passwords_at_signing_lock_signing_for_that_person_only(
    approvals: ApprovalService, identity: IdentityService, cell: Cell
) -> None:
    approval_id = await _asked(approvals)
    for _ in range(5):
        await approvals.sign(approval_id, approve("op2", password="guess"))
    locked = await approvals.sign(approval_id, approve("op2"))
    assert not locked.accepted
    assert locked.reason == (
        "too many wrong passwords at signing, so signing is locked for op2; try again in 30 s"
    )
    entry = cell.ledger.last("approval.sign_refused")
    assert (entry.person, entry.result, entry.parameters["detail"]) == (
        "op2",
        "locked",
        locked.reason,
    )
    assert (await identity.login("op2", "op2-sim", "t")).ok, "logging in is not locked"
    by_sup1 = await approvals.sign(approval_id, approve("sup1"))
    assert by_sup1.accepted, "another person signs as ever"


async def test_failed_logins_never_lock_a_signer(identity_store: IdentityStore, cell: Cell) -> None:
    # Five failures lock the source they came from (no delay between them, so no time passes).
    limits = LoginLimits(first_delay_s=0.0)
    identity = IdentityService(identity_store, cell.clock, cell.ledger, limits=limits)
    identity.ensure_sim_users()
    async with open_approvals(cell, identity) as approvals:
        approval_id = await _asked(approvals)
        for n in range(5):
            await identity.login("op2", f"guess{n}", "login page")
        for n in range(50):
            await identity.login(f"stranger{n}", "guess", "login page")
        refused = await identity.login("op2", "op2-sim", "login page")
        assert not refused.ok and "too many failed logins from this client" in refused.reason
        decision = await approvals.sign(approval_id, approve("op2"))
        assert decision.accepted, decision.reason


async def test_a_reject_needs_a_comment_and_tells_the_requester(
    approvals: ApprovalService, cell: Cell
) -> None:
    outcome = await approvals.ask(run_request())
    assert outcome.ticket is not None
    waiting = asyncio.ensure_future(outcome.ticket.lease())
    no_comment = await approvals.sign(outcome.approval_id, reject("op2", comment="  "))
    assert not no_comment.accepted and no_comment.reason == "a comment is required to reject"
    assert not waiting.done()
    decision = await approvals.sign(outcome.approval_id, reject("op1", comment="wrong fixture"))
    assert decision.accepted, (
        "rejecting one's own request only withholds; four-eyes is for approval"
    )
    offer = await asyncio.wait_for(waiting, 1)
    assert not offer.granted and offer.lease is None
    assert offer.reason == "rejected by op1: wrong fixture"
    assert cell.ledger.last("approval.reject").parameters["comment"] == "wrong fixture"
    again = await approvals.sign(outcome.approval_id, approve("op2"))
    assert not again.accepted and again.reason == "the request is rejected, not pending"


async def test_a_meaning_other_than_approve_or_reject_is_refused(
    approvals: ApprovalService,
) -> None:
    approval_id = await _asked(approvals)
    decision = await approvals.sign(approval_id, Signature("op2", "op2-sim", "sure"))
    assert not decision.accepted and "approve or reject" in decision.reason
    unknown = await approvals.sign("apr-nope", approve("op2"))
    assert not unknown.accepted and unknown.record is None


async def test_an_unsigned_request_expires_and_cannot_be_signed_then(
    approvals: ApprovalService, cell: Cell
) -> None:
    outcome = await approvals.ask(run_request())
    assert outcome.ticket is not None
    waiting = asyncio.ensure_future(outcome.ticket.lease())
    await cell.clock.advance(EXPIRY_S - 1)
    assert (await approvals.get(outcome.approval_id)).state is ApprovalState.PENDING  # type: ignore[union-attr]
    await cell.clock.advance(1)
    await settle()
    record = await approvals.get(outcome.approval_id)
    assert record is not None and record.state is ApprovalState.EXPIRED
    assert cell.ledger.last("approval.expired").approval_id == outcome.approval_id
    offer = await asyncio.wait_for(waiting, 1)
    assert not offer.granted and "expired" in offer.reason
    late = await approvals.sign(outcome.approval_id, approve("op2"))
    assert not late.accepted and late.reason == "the request is expired, not pending"
    assert (await approvals.pending()).records == ()


@pytest.mark.parametrize(
    ("safety", "status", "reason"),
    [
        (estop_snapshot(5), ready_status(), "safety is not ok (Emergency stop pressed"),
        (safe_snapshot(5, mode=CellMode.T1), ready_status(), "the cell is in t1, not auto"),
        (safe_snapshot(5), ready_status(cmd_enabled=False), "remote commands are not enabled"),
        (safe_snapshot(5), ready_status(faulted=True, robot_fault_code=17), "faulted (code 17)"),
        (safe_snapshot(5), ready_status(link_up=False), "no cell status from the PLC"),
    ],
)
async def test_approval_is_refused_when_the_cell_is_not_ready_and_the_request_waits(
    approvals: ApprovalService,
    cell: Cell,
    safety: object,
    status: object,
    reason: str,
) -> None:
    approval_id = await _asked(approvals)
    await cell.safety.publish(safety)  # type: ignore[arg-type]
    await cell.status.publish(status)  # type: ignore[arg-type]
    decision = await approvals.sign(approval_id, approve("op2"))
    assert not decision.accepted
    assert decision.reason.startswith("not approved: ") and reason in decision.reason
    assert decision.reason.endswith("; the request stays pending")
    assert cell.ledger.last("approval.sign_refused").result == "precondition"
    # Once the cell is ready again the same request can be approved.
    await cell.safety.publish(safe_snapshot(6))
    await cell.status.publish(ready_status())
    assert (await approvals.sign(approval_id, approve("op2"))).accepted


async def test_a_signature_the_ledger_cannot_record_approves_nothing(
    approvals: ApprovalService, cell: Cell
) -> None:
    approval_id = await _asked(approvals)
    cell.ledger.down = True
    decision = await approvals.sign(approval_id, approve("op2"))
    assert not decision.accepted and "audit ledger" in decision.reason
    assert (await approvals.get(approval_id)).state is ApprovalState.PENDING  # type: ignore[union-attr]
    assert await approvals.leases() == []
    refused = await approvals.ask(run_request())
    assert not refused.accepted and "audit ledger" in refused.reason


async def test_two_signers_at_once_decide_once(approvals: ApprovalService, cell: Cell) -> None:
    approval_id = await _asked(approvals)
    decisions = await asyncio.gather(
        approvals.sign(approval_id, approve("op2")),
        approvals.sign(approval_id, approve("sup1")),
        approvals.sign(approval_id, reject("admin")),
    )
    assert sum(d.accepted for d in decisions) == 1
    assert (
        len(cell.ledger.actions("approval.approve") + cell.ledger.actions("approval.reject")) == 1
    )
    assert len(await approvals.leases()) <= 1


async def test_the_ticket_waits_for_the_decision_and_hands_out_the_lease(
    approvals: ApprovalService,
) -> None:
    outcome = await approvals.ask(run_request())
    assert outcome.ticket is not None
    waiting = asyncio.ensure_future(outcome.ticket.lease())
    await settle()
    assert not waiting.done()
    assert (await outcome.ticket.status()).state is ApprovalState.PENDING
    await approvals.sign(outcome.approval_id, approve("op2"))
    offer = await asyncio.wait_for(waiting, 1)
    assert offer.granted and offer.reason == "approved by op2" and offer.lease is not None
    state = await offer.lease.state()
    assert state.alive and state.cycles_allowed == 3 and state.approval_id == outcome.approval_id
    again = await approvals.ticket(outcome.approval_id)
    assert again is not None
    assert (await again.lease()).lease is offer.lease
    assert await approvals.ticket("apr-unknown") is None


async def test_the_requester_can_withdraw_a_request(approvals: ApprovalService, cell: Cell) -> None:
    outcome = await approvals.ask(run_request())
    assert outcome.ticket is not None
    await outcome.ticket.cancel()
    record = await approvals.get(outcome.approval_id)
    assert record is not None and record.state is ApprovalState.CANCELLED
    assert cell.ledger.last("approval.cancel").person == "op1"
    offer = await outcome.ticket.lease()
    assert not offer.granted and "cancelled" in offer.reason
    # Approved but not yet run: withdrawing also kills the lease, and nothing was sent.
    outcome = await approvals.ask(run_request())
    assert outcome.ticket is not None
    await approvals.sign(outcome.approval_id, approve("op2"))
    lease = (await outcome.ticket.lease()).lease
    assert lease is not None
    await outcome.ticket.cancel()
    assert not (await lease.state()).alive
    assert not (await lease.run()).accepted
    assert cell.port.calls == []
    assert (await approvals.get(outcome.approval_id)).state is ApprovalState.CANCELLED  # type: ignore[union-attr]


async def test_history_lists_every_state_newest_first(
    approvals: ApprovalService, cell: Cell
) -> None:
    first = await _asked(approvals)
    await cell.clock.advance(1)
    second = await _asked(approvals, dataclasses.replace(run_request(), job_order_id="job-2"))
    await approvals.sign(first, reject("op2"))
    assert [r.approval_id for r in await approvals.history(10)] == [second, first]
    assert [r.approval_id for r in await approvals.history(1)] == [second]
