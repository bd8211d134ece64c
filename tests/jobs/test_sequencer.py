"""The sequencer: one job at a time, each behind an approval, counted from the cell status,
stopped at once when asked, suspended by a trip, and recovered after a restart."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from cell import CapabilityRevoked, CommandOutcome, CommandResult, ServiceUnavailable
from cell._approvaltypes import ApprovalAction, ApprovalRequest
from cell._jobtypes import JobResult, JobState, JobSubstate, Refusal, Transition
from jobs import InterruptCause, JobRecord, JobStore
from jobs._runs import KEEP_ALIVE_PERIOD_S
from tests.jobs.conftest import (
    MES,
    OPERATOR,
    FakeLease,
    FakeTicket,
    Harness,
    order,
    safe,
    settle,
    tripped,
)

pytestmark = pytest.mark.timeout(10)

S = JobState
SUB = JobSubstate


async def test_a_started_job_waits_for_approval_and_nothing_moves(harness: Harness) -> None:
    assert (await harness.submit(order(), actor=MES)).ok

    job = harness.job()
    assert (job.state, job.substate) == (S.ALLOWED_TO_START, SUB.WAITING)
    [request] = harness.approvals.requests
    assert request.action is ApprovalAction.RUN_PROGRAM
    assert (request.job_order_id, request.program, request.runs) == ("J-1", 1, 3)
    assert request.requester == MES
    assert request.via == "mes"
    assert job.approval_id == "A-1"
    assert harness.stop.calls == []
    await harness.clock.advance(30)
    assert harness.job().state is S.ALLOWED_TO_START  # still waiting; nothing was started


async def test_the_highest_priority_job_is_asked_for_first_ties_by_store_order(
    harness: Harness,
) -> None:
    await harness.set_safety(dataclasses.replace(safe(2), ok=False))  # nobody is asked yet
    for job_order_id, priority in (("low", 1), ("high-a", 5), ("high-b", 5)):
        assert (await harness.submit(order(job_order_id, priority=priority))).ok
    assert harness.approvals.requests == []

    await harness.set_safety(safe(3))
    assert [r.job_order_id for r in harness.approvals.requests] == ["high-a"]

    lease = await harness.approve()
    for cycles in (1, 2, 3):
        await harness.publish(cycles=cycles, good=cycles)
    assert harness.job("high-a").state is S.ENDED
    assert lease.commands == ["run", "finish"]
    assert [r.job_order_id for r in harness.approvals.requests] == ["high-a"]
    await harness.publish(cycles=3, good=3, running=False)  # the finish stopped the robot
    # Only then the next one, by priority and then by the order it was stored.
    assert [r.job_order_id for r in harness.approvals.requests] == ["high-a", "high-b"]


async def test_a_job_whose_window_has_not_opened_is_not_asked_for(harness: Harness) -> None:
    start_ns = harness.clock.wall_ns() + 10 * 10**9
    assert (await harness.submit(order(start_time_ns=start_ns))).ok
    assert harness.approvals.requests == []
    await harness.clock.advance(9)
    await settle()
    assert harness.approvals.requests == []
    await harness.clock.advance(1.5)
    await settle()
    assert [r.job_order_id for r in harness.approvals.requests] == ["J-1"]


async def test_a_rejected_job_goes_back_to_not_allowed_to_start_with_the_reason(
    harness: Harness,
) -> None:
    await harness.submit(order())
    harness.approvals.last.reject("rejected by alice: fixture not mounted")
    await settle()

    job = harness.job()
    assert (job.state, job.substate) == (S.NOT_ALLOWED_TO_START, SUB.NONE)
    assert "fixture not mounted" in job.history[-1].reason
    await harness.clock.advance(60)
    await settle()
    assert len(harness.approvals.requests) == 1  # not retried by itself

    assert (await harness.do("J-1", Transition.START)).ok  # a person starts it again
    assert len(harness.approvals.requests) == 2


async def test_a_refused_ask_goes_back_to_not_allowed_to_start(harness: Harness) -> None:
    harness.approvals.refuse_with = "olga may not ask for program 1"
    await harness.submit(order())
    job = harness.job()
    assert job.state is S.NOT_ALLOWED_TO_START
    assert "olga may not ask for program 1" in job.history[-1].reason


async def test_runs_are_counted_from_the_status_and_the_job_ends_successful(
    harness: Harness,
) -> None:
    await harness.submit(order(runs_planned=3))
    # The status still shows the previous program run's counters when the lease is granted.
    await harness.publish(cycles=9, good=9, running=False)
    lease = await harness.approve()
    job = harness.job()
    assert (job.state, job.started_at_ns) == (S.RUNNING, harness.clock.wall_ns())
    assert lease.commands == ["run"]

    await harness.publish(cycles=0)
    assert harness.job().runs_completed == 0  # the old counters were not taken for this run
    await harness.publish(cycles=1, good=2)
    await harness.publish(cycles=2, good=3, bad=1)
    assert (harness.job().runs_completed, harness.job().parts_good) == (2, 3)
    await harness.publish(cycles=3, good=5, bad=1)

    job = harness.job()
    assert (job.state, job.result) == (S.ENDED, JobResult.SUCCESSFUL)
    assert (job.runs_completed, job.parts_good, job.parts_bad) == (3, 5, 1)
    assert job.ended_at_ns == harness.clock.wall_ns()
    assert lease.commands == ["run", "finish"]
    assert harness.stop.calls == []


async def test_counting_survives_a_16_bit_wrap_of_the_plc_counter(harness: Harness) -> None:
    await harness.submit(order(runs_planned=100_000))
    await harness.approve()
    await harness.publish(cycles=65_534)
    await harness.publish(cycles=3)  # 65534 -> 65535 -> 0 -> 1 -> 2 -> 3
    assert harness.job().runs_completed == 65_539


async def test_the_lease_is_kept_alive_every_half_second(harness: Harness) -> None:
    lease = await harness.running()
    for _ in range(6):
        await harness.clock.advance(KEEP_ALIVE_PERIOD_S)
        await settle()
    assert lease.calls.count("keep_alive") == 6


async def test_pause_and_resume_go_through_the_lease(harness: Harness) -> None:
    lease = await harness.running()
    await harness.publish(cycles=1, good=1)

    assert (await harness.do("J-1", Transition.PAUSE, reason="jam at the feeder")).ok
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.HELD)
    assert job.history[-1].reason == "jam at the feeder"
    assert job.history[-1].actor == OPERATOR
    await harness.publish(cycles=1, good=1, held=True)

    assert (await harness.do("J-1", Transition.RESUME)).ok
    assert harness.job().state is S.RUNNING
    assert lease.commands == ["run", "hold", "resume"]
    assert len(harness.approvals.requests) == 1  # a held cycle resumes on its own lease

    await harness.publish(cycles=3, good=3)
    assert harness.job().result is JobResult.SUCCESSFUL  # counted across the pause


async def test_a_refused_hold_stops_the_cycle_instead(harness: Harness) -> None:
    lease = await harness.running()
    lease.results["hold"] = CommandResult(CommandOutcome.REFUSED_BY_PLC, "not allowed")

    result = await harness.do("J-1", Transition.PAUSE)
    assert result.ok
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "hold was refused" in job.history[-1].reason
    assert len(harness.stop.calls) == 1


async def test_stop_is_immediate_and_ends_the_job_unsuccessful(harness: Harness) -> None:
    lease = await harness.running()
    await harness.publish(cycles=1, good=1)

    result = await harness.control.control(OPERATOR, "J-1", Transition.STOP, "end of shift")
    # The cell's Stop went out before the call returned; nothing else had to run first.
    assert result.ok
    assert harness.stop.calls[0][1] == "end of shift"
    assert harness.stop.calls[0][0].person == "olga"
    job = harness.job()
    assert (job.state, job.result, job.runs_completed) == (S.ENDED, JobResult.UNSUCCESSFUL, 1)
    await settle()
    assert lease.commands == ["run", "finish"]  # then the lease is ended


async def test_stop_does_not_wait_for_a_hung_lease_command(harness: Harness) -> None:
    lease = await harness.running()
    lease.block("hold")
    pausing = asyncio.ensure_future(harness.control.control(OPERATOR, "J-1", Transition.PAUSE))
    await settle()
    assert not pausing.done()  # the hold hangs in the approval service

    result = await harness.control.control(OPERATOR, "J-1", Transition.STOP)
    assert result.ok
    assert len(harness.stop.calls) == 1
    assert harness.job().state is S.ENDED
    await harness.clock.advance(3)  # the hung hold times out; the job stays Ended
    await settle()
    assert pausing.done()
    assert harness.job().state is S.ENDED


async def test_abort_while_the_approval_service_hangs_is_immediate(harness: Harness) -> None:
    harness.approvals.blocked = True
    await harness.submit(order())
    assert harness.job().substate is SUB.WAITING

    result = await harness.control.control(OPERATOR, "J-1", Transition.ABORT)
    assert result.ok
    job = harness.job()
    assert (job.state, job.result) == (S.ABORTED, JobResult.UNSUCCESSFUL)
    assert harness.stop.calls == []  # it had not started: nothing to stop


async def test_abort_while_the_run_is_starting_stops_the_cell(harness: Harness) -> None:
    await harness.submit(order())
    lease = FakeLease()
    lease.block("run")  # the select/start handshake is still under way
    await harness.approve(lease)
    assert harness.job().substate is SUB.READY

    result = await harness.control.control(OPERATOR, "J-1", Transition.ABORT)
    assert result.ok
    assert len(harness.stop.calls) == 1
    assert harness.job().state is S.ABORTED


async def test_a_run_accepted_after_a_revoke_is_stopped_again(harness: Harness) -> None:
    await harness.submit(order())
    lease = FakeLease()
    lease.block("run")
    await harness.approve(lease)
    assert (await harness.do("J-1", Transition.REVOKE_START)).ok
    assert harness.stop.calls == []
    # The run was already on its way; it comes back accepted, so the cell is stopped again.
    lease.unblock("run")
    await settle()
    assert harness.job().state is S.NOT_ALLOWED_TO_START
    assert len(harness.stop.calls) == 1
    assert lease.commands == ["run", "finish"]


async def test_a_hung_run_times_out_and_the_job_goes_back(harness: Harness) -> None:
    await harness.submit(order())
    lease = FakeLease()
    lease.block("run")
    await harness.approve(lease)
    await harness.clock.advance(5.1)
    await settle()
    job = harness.job()
    assert job.state is S.NOT_ALLOWED_TO_START
    assert "no answer within 5 s" in job.history[-1].reason
    assert "finish" in lease.commands


async def test_a_safety_trip_suspends_and_resume_needs_a_fresh_approval(
    harness: Harness,
) -> None:
    first = await harness.running(order(runs_planned=5))
    await harness.publish(cycles=2, good=2)

    await harness.set_safety(tripped())
    await harness.publish(cycles=2, good=2, running=False)  # the PLC aborted the program
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "Emergency stop pressed" in job.history[-1].reason
    calls_at_trip = list(first.calls)
    await harness.clock.advance(3)
    await settle()
    assert first.calls == calls_at_trip  # the void lease gets nothing, not even keep-alives

    await harness.set_safety(safe(3))
    result = await harness.do("J-1", Transition.RESUME, reason="door closed, reset done")
    assert result.ok
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)  # until approved
    request = harness.approvals.requests[-1]
    assert request.action is ApprovalAction.RESUME_AFTER_TRIP
    assert (request.runs, request.requester) == (3, OPERATOR)

    second = await harness.approve()
    assert harness.job().state is S.RUNNING
    assert second.commands == ["run"]
    await harness.publish(cycles=0)  # START reset the PLC counters
    await harness.publish(cycles=3, good=3)
    job = harness.job()
    assert (job.state, job.result, job.runs_completed, job.parts_good) == (
        S.ENDED,
        JobResult.SUCCESSFUL,
        5,
        5,
    )
    assert first.commands == ["run"]


async def test_a_rejected_resume_leaves_the_job_suspended(harness: Harness) -> None:
    await harness.running()
    await harness.set_safety(tripped())
    await harness.publish(running=False)  # the PLC aborted the program
    await harness.set_safety(safe(3))
    await harness.do("J-1", Transition.RESUME)
    harness.approvals.last.reject("rejected by alice: guard damaged")
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "guard damaged" in job.history[-1].reason
    assert (await harness.do("J-1", Transition.STOP)).ok
    assert harness.job().state is S.ENDED


async def test_a_lease_that_dies_suspends_the_job_and_stops_the_cycle(harness: Harness) -> None:
    lease = await harness.running()
    lease.kill("revoked by sam: tool change")
    await harness.clock.advance(KEEP_ALIVE_PERIOD_S)
    await settle()
    await harness.clock.advance(1.1)  # the grace for a count still on its way
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "revoked by sam: tool change" in job.history[-1].reason
    assert len(harness.stop.calls) == 1
    await harness.do("J-1", Transition.RESUME)
    assert harness.approvals.requests[-1].action is ApprovalAction.RUN_PROGRAM


async def test_a_lease_ended_at_the_cycle_limit_still_ends_the_job_successful(
    harness: Harness,
) -> None:
    lease = await harness.running(order(runs_planned=2))
    await harness.publish(cycles=1)
    lease.kill("cycle limit reached")  # the approval service saw the count first
    await harness.clock.advance(KEEP_ALIVE_PERIOD_S)
    await settle()
    await harness.publish(cycles=2, running=False)
    job = harness.job()
    assert (job.state, job.result) == (S.ENDED, JobResult.SUCCESSFUL)
    assert harness.stop.calls == []


async def test_a_program_that_stops_on_its_own_suspends_the_job(harness: Harness) -> None:
    await harness.running()
    await harness.publish(cycles=1, running=False, faulted=True)
    await harness.clock.advance(1.1)
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "stopped on its own" in job.history[-1].reason
    assert "fault code 7" in job.history[-1].reason


async def test_a_restart_suspends_a_running_job_and_stops_the_cell(
    harness: Harness,
) -> None:
    await harness.running(order("run-1"))
    await harness.publish(cycles=1, good=1)
    # Simulate a crash: the process dies with the job Running, so nothing is closed cleanly.
    harness.sequencer._active = None
    harness.sequencer._closed = True
    for task in list(harness.sequencer._tasks):
        task.cancel()
    await settle()
    harness.store.close()
    harness.stop.calls.clear()

    await harness.start()
    job = harness.job("run-1")
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "the jobs service restarted" in job.history[-1].reason
    assert job.runs_completed == 1
    assert len(harness.stop.calls) == 1  # the PLC may still be cycling


async def test_a_restart_asks_again_for_a_ready_job_and_follows_a_pending_approval(
    harness: Harness,
) -> None:
    await harness.close()
    request = ApprovalRequest(ApprovalAction.RUN_PROGRAM, "waiting", 1, 3, OPERATOR, "web")
    pending = FakeTicket("A-7", request)
    harness.approvals.known["A-7"] = pending
    now = harness.clock.wall_ns()
    with JobStore(harness.db) as store:
        ready = JobRecord(0, order("ready"), S.ALLOWED_TO_START, SUB.READY, now)
        store.insert(dataclasses.replace(ready, started_by=OPERATOR, approval_id="A-old"))
        waiting = dataclasses.replace(
            ready, order=order("waiting", priority=9), substate=SUB.WAITING, approval_id="A-7"
        )
        store.insert(waiting)

    await harness.start()
    job = harness.job("ready")
    assert (job.state, job.substate) == (S.ALLOWED_TO_START, SUB.WAITING)
    assert "before its approved run was confirmed" in job.history[-1].reason
    assert len(harness.stop.calls) == 1  # its run may have started just before the crash
    # The waiting job goes first (priority 9): its approval is still pending, so it is
    # followed again rather than asked for twice.
    assert harness.approvals.requests == []
    assert "following approval A-7 again" in harness.job("waiting").history[-1].reason
    pending.approve(FakeLease())
    await settle()
    assert harness.job("waiting").state is S.RUNNING


async def test_a_clean_stop_of_the_service_suspends_a_running_job(harness: Harness) -> None:
    await harness.running()
    await harness.close()
    assert len(harness.stop.calls) == 1
    await harness.start()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "the jobs service stopped" in job.history[-1].reason


async def test_every_transition_reaches_the_ledger(harness: Harness) -> None:
    await harness.running()
    await harness.do("J-1", Transition.PAUSE)
    await harness.do("J-1", Transition.STOP)
    await harness.do("J-1", Transition.CLEAR)
    await harness.do("J-1", Transition.START)  # refused: unknown now
    await settle()
    actions = harness.ledger.actions("J-1")
    assert actions == [
        "job.store_and_start",
        "job.approval_requested",
        "job.approved",
        "job.running",
        "job.pause",
        "job.stop",
        "job.clear",
        "job.start",
    ]
    last = harness.ledger.entries[-1]
    assert last.result == "refused: unknown_job_order_id"
    assert last.person == "olga"
    stop = next(e for e in harness.ledger.entries if e.action == "job.stop")
    assert stop.parameters["isa95_transition"] == 11
    assert stop.parameters["state"] == "Ended"


async def test_interrupt_cause_is_kept_for_the_next_resume(harness: Harness) -> None:
    await harness.running()
    await harness.set_safety(tripped())
    record = harness.book.live("J-1")
    assert record is not None and record.cause is InterruptCause.SAFETY_TRIP
    assert harness.job().approval_id == "A-1"
    refused = await harness.do("J-1", Transition.PAUSE)
    assert refused.refusal is Refusal.INVALID_STATE


async def test_a_ticket_lost_to_an_approval_service_restart_is_followed_again(
    harness: Harness,
) -> None:
    await harness.submit(order())
    ticket = harness.approvals.last
    ticket.lose(CapabilityRevoked("capability revoked: approvalRequests (restart)"))
    await settle()
    assert "following it again" in harness.job().history[-1].reason
    # The service restarted; a fresh ticket for the same request is followed after a pause.
    fresh = FakeTicket(ticket.approval_id, ticket.request)
    harness.approvals.known[ticket.approval_id] = fresh
    await harness.clock.advance(2.1)
    await settle()
    assert len(harness.approvals.requests) == 1  # not asked twice
    fresh.approve(FakeLease())
    await settle()
    assert harness.job().state is S.RUNNING


async def test_a_stop_that_cannot_be_delivered_still_ends_the_job(harness: Harness) -> None:
    await harness.running()

    async def unreachable(actor: object, reason: str) -> CommandResult:
        raise ServiceUnavailable("the PLC gateway is gone")

    harness.stop.stop = unreachable  # type: ignore[method-assign]
    result = await harness.do("J-1", Transition.STOP)
    assert result.ok
    assert "not delivered" in result.detail
    assert harness.job().state is S.ENDED


async def test_a_job_whose_window_closes_before_it_can_start_goes_back(harness: Harness) -> None:
    await harness.set_safety(dataclasses.replace(safe(2), ok=False))
    end_ns = harness.clock.wall_ns() + 5 * 10**9
    await harness.submit(order(end_time_ns=end_ns))
    await harness.clock.advance(6)
    await harness.set_safety(safe(3))
    job = harness.job()
    assert job.state is S.NOT_ALLOWED_TO_START
    assert "time window closed" in job.history[-1].reason
    assert harness.approvals.requests == []


async def test_a_job_waiting_behind_an_interrupted_one_is_told_why_once(harness: Harness) -> None:
    await harness.running(order(runs_planned=5))
    await harness.set_safety(tripped())
    await harness.publish(cycles=0, running=False)
    assert harness.job().state is S.INTERRUPTED
    second = await harness.submit(order("J-2"), start=True)
    assert second.ok
    await harness.clock.advance(2)
    await settle()
    waiting = harness.job("J-2")
    assert (waiting.state, waiting.substate) == (S.ALLOWED_TO_START, SUB.WAITING)
    notes = [c.reason for c in waiting.history if "holds the cell" in c.reason]
    assert notes == [
        "waits: job J-1 is Interrupted (Suspended) and holds the cell; resume, stop or abort "
        "it first"
    ]
