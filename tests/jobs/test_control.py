"""JobOrderControl: every ISA-95 method as the MES and the console call it, done or refused."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from cell import Actor, ProgramSpec
from cell._jobtypes import (
    JobOrderLimits,
    JobResult,
    JobState,
    JobStatus,
    JobSubstate,
    Refusal,
    Transition,
)
from jobs import FollowerTooSlow, JobBook, JobOrderControl, JobStore
from jobs._book_followers import FOLLOWER_BACKLOG
from tests.jobs.conftest import MES, OPERATOR, Harness, order, safe, settle

pytestmark = pytest.mark.timeout(10)

S = JobState
SUB = JobSubstate


async def _into(harness: Harness, state: JobState, job_order_id: str = "J-1") -> None:
    """Bring a fresh job into `state` the way a user would."""
    job = order(job_order_id)
    if state is S.NOT_ALLOWED_TO_START:
        await harness.submit(job, start=False)
    elif state is S.ALLOWED_TO_START:
        await harness.submit(job)
    elif state is S.RUNNING:
        await harness.running(job)
    elif state is S.INTERRUPTED:
        await harness.running(job)
        await harness.do(job_order_id, Transition.PAUSE)
    elif state is S.ENDED:
        await harness.running(job)
        await harness.do(job_order_id, Transition.STOP)
    else:
        await harness.submit(job, start=False)
        await harness.do(job_order_id, Transition.ABORT)
    assert harness.job(job_order_id).state is state


CONTROL_MOVES = [
    (S.NOT_ALLOWED_TO_START, Transition.START, S.ALLOWED_TO_START, SUB.WAITING),
    (S.NOT_ALLOWED_TO_START, Transition.ABORT, S.ABORTED, SUB.NONE),
    (S.ALLOWED_TO_START, Transition.REVOKE_START, S.NOT_ALLOWED_TO_START, SUB.NONE),
    (S.ALLOWED_TO_START, Transition.ABORT, S.ABORTED, SUB.NONE),
    (S.RUNNING, Transition.PAUSE, S.INTERRUPTED, SUB.HELD),
    (S.RUNNING, Transition.STOP, S.ENDED, SUB.NONE),
    (S.RUNNING, Transition.ABORT, S.ABORTED, SUB.NONE),
    (S.INTERRUPTED, Transition.RESUME, S.RUNNING, SUB.NONE),
    (S.INTERRUPTED, Transition.STOP, S.ENDED, SUB.NONE),
    (S.INTERRUPTED, Transition.ABORT, S.ABORTED, SUB.NONE),
]


@pytest.mark.parametrize(("before", "transition", "state", "substate"), CONTROL_MOVES)
async def test_every_allowed_transition_through_job_order_control(
    harness: Harness,
    before: JobState,
    transition: Transition,
    state: JobState,
    substate: JobSubstate,
) -> None:
    await _into(harness, before)
    result = await harness.do("J-1", transition, actor=MES, reason="from the MES")
    assert result.ok, result
    job = harness.job()
    assert (job.state, job.substate) == (state, substate)
    by_mes = [h for h in job.history if h.actor == MES]
    assert [(h.state, h.reason) for h in by_mes] == [(state, "from the MES")]
    if state in {S.ENDED, S.ABORTED}:
        assert job.result is JobResult.UNSUCCESSFUL
        assert job.ended_at_ns == harness.clock.wall_ns()


@pytest.mark.parametrize(
    ("before", "transition"),
    [
        (S.NOT_ALLOWED_TO_START, Transition.CANCEL),
        (S.ALLOWED_TO_START, Transition.CANCEL),
        (S.ENDED, Transition.CLEAR),
        (S.ABORTED, Transition.CLEAR),
    ],
)
async def test_cancel_and_clear_take_the_job_off_the_list_but_keep_its_record(
    harness: Harness, before: JobState, transition: Transition
) -> None:
    await _into(harness, before)
    assert (await harness.do("J-1", transition)).ok
    assert harness.control.jobs() == []
    assert harness.control.job("J-1") is None
    kept = harness.control.results("J-1")
    assert kept is not None and kept.removed and kept.state is before
    again = await harness.do("J-1", Transition.START)
    assert again.refusal is Refusal.UNKNOWN_JOB_ORDER_ID


async def test_cancel_withdraws_the_pending_approval(harness: Harness) -> None:
    await harness.submit(order())
    ticket = harness.approvals.last
    await harness.do("J-1", Transition.CANCEL)
    assert ticket.cancelled


REFUSED_SAMPLES = [
    (S.NOT_ALLOWED_TO_START, Transition.PAUSE),
    (S.NOT_ALLOWED_TO_START, Transition.RESUME),
    (S.NOT_ALLOWED_TO_START, Transition.CLEAR),
    (S.ALLOWED_TO_START, Transition.START),
    (S.ALLOWED_TO_START, Transition.STOP),
    (S.RUNNING, Transition.START),
    (S.RUNNING, Transition.CANCEL),
    (S.RUNNING, Transition.RESUME),
    (S.INTERRUPTED, Transition.PAUSE),
    (S.INTERRUPTED, Transition.CLEAR),
    (S.ENDED, Transition.START),
    (S.ENDED, Transition.ABORT),
    (S.ABORTED, Transition.RESUME),
]


@pytest.mark.parametrize(("before", "transition"), REFUSED_SAMPLES)
async def test_a_transition_in_the_wrong_state_is_refused_naming_the_state(
    harness: Harness, before: JobState, transition: Transition
) -> None:
    await _into(harness, before)
    history = harness.job().history
    result = await harness.do("J-1", transition)
    assert result.refusal is Refusal.INVALID_STATE
    assert result.refusal.return_status == 1 << 3  # Invalid Job Order Status
    assert f"is {before.value}" in result.detail
    assert harness.job().history == history  # nothing changed


async def test_an_unknown_id_is_refused(harness: Harness) -> None:
    result = await harness.do("nope", Transition.STOP)
    assert (result.refusal, result.field_name) == (Refusal.UNKNOWN_JOB_ORDER_ID, "job_order_id")
    assert result.refusal.return_status == 1 << 1


async def test_a_duplicate_id_is_unable_to_accept(harness: Harness) -> None:
    await harness.submit(order(), start=False)
    again = await harness.submit(order(runs_planned=7))
    assert (again.refusal, again.field_name) == (Refusal.UNABLE_TO_ACCEPT, "job_order_id")
    assert again.refusal.return_status == 1 << 4  # Unable to accept Job Order
    assert "already exists" in again.detail
    assert harness.job().order.runs_planned == 3


async def test_a_full_list_is_unable_to_accept(store_path: object, clock: object) -> None:
    from pathlib import Path

    from cell import FakeClock

    assert isinstance(store_path, Path) and isinstance(clock, FakeClock)
    with JobStore(store_path) as store:
        book = JobBook(store, clock, limits=JobOrderLimits(job_orders_max=2))
        assert book.store_new(order("a"), OPERATOR, False).ok
        assert book.store_new(order("b"), OPERATOR, False).ok
        full = book.store_new(order("c"), OPERATOR, False)
        assert full.refusal is Refusal.UNABLE_TO_ACCEPT
        assert "full" in full.detail


async def test_a_bad_order_is_refused_by_field_and_recorded(harness: Harness) -> None:
    result = await harness.submit(order(program=42))
    assert (result.refusal, result.field_name) == (Refusal.INVALID_REQUEST, "program")
    assert result.refusal.return_status == 1 << 32  # Invalid request
    assert harness.control.jobs() == []
    await settle()
    [entry] = harness.ledger.entries
    assert (entry.action, entry.result) == ("job.store_and_start", "refused: invalid_request")
    assert entry.parameters["field"] == "program"


async def test_a_request_from_an_unknown_relay_or_without_a_person_is_refused(
    harness: Harness,
) -> None:
    result = await harness.submit(order(), actor=Actor(service="alarms", person="x"))
    assert result.field_name == "actor.service"
    result = await harness.submit(order(), actor=Actor(service="web", person=""))
    assert result.field_name == "actor.person"


async def test_control_does_not_take_the_methods_that_carry_an_order(harness: Harness) -> None:
    await harness.submit(order(), start=False)
    result = await harness.do("J-1", Transition.UPDATE)
    assert (result.refusal, result.field_name) == (Refusal.INVALID_REQUEST, "transition")


async def test_update_replaces_a_stored_order(harness: Harness) -> None:
    await harness.submit(order(), start=False)
    result = await harness.control.update(MES, order(runs_planned=9, name="new name"))
    assert result.ok
    job = harness.job()
    assert (job.order.runs_planned, job.order.name, job.state) == (
        9,
        "new name",
        S.NOT_ALLOWED_TO_START,
    )


async def test_update_while_waiting_asks_again_only_when_the_approval_is_affected(
    harness: Harness,
) -> None:
    await harness.submit(order())
    first = harness.approvals.last
    await harness.control.update(OPERATOR, order(name="renamed", priority=4))
    await settle()
    assert not first.cancelled  # the approval covers program and runs, which did not change

    await harness.control.update(OPERATOR, order(runs_planned=8))
    await settle()
    assert first.cancelled
    assert harness.approvals.requests[-1].runs == 8
    assert harness.job().approval_id == harness.approvals.last.approval_id


async def test_update_of_a_running_job_is_refused(harness: Harness) -> None:
    await harness.running()
    result = await harness.control.update(OPERATOR, order(runs_planned=9))
    assert result.refusal is Refusal.INVALID_STATE
    assert "is Running" in result.detail


async def test_update_of_an_unknown_job_is_refused(harness: Harness) -> None:
    result = await harness.control.update(OPERATOR, order("ghost"))
    assert result.refusal is Refusal.UNKNOWN_JOB_ORDER_ID


async def test_an_unknown_program_is_refused_naming_the_cells_programs(harness: Harness) -> None:
    result = await harness.submit(order(program=42))
    assert (result.refusal, result.field_name) == (Refusal.INVALID_REQUEST, "program")
    assert result.detail == (
        "program 42 is not one of the cell's programs (1 pick-and-place, 2 palletize, "
        "3 machine-tend, 4 inspect, 5 deburr, 6 long-weld)"
    )


async def test_start_of_a_program_the_cell_no_longer_knows_is_refused(harness: Harness) -> None:
    await harness.submit(order(), start=False)
    assert harness.book.live("J-1") is not None
    # The settings changed since it was stored: the service came back with program 2 only.
    control = JobOrderControl(
        harness.book, harness.sequencer, (ProgramSpec(2, "palletize", 2.0),), harness.clock
    )
    result = await control.control(OPERATOR, "J-1", Transition.START)
    assert (result.refusal, result.field_name) == (Refusal.INVALID_REQUEST, "program")
    assert result.detail == "program 1 is no longer one of the cell's programs (2 palletize)"
    assert harness.job().state is JobState.NOT_ALLOWED_TO_START


async def test_followers_see_every_change_in_order_including_removal(harness: Harness) -> None:
    seen: list[JobStatus] = []

    async def follow() -> None:
        async for job in harness.control.follow():
            seen.append(job)

    follower = asyncio.ensure_future(follow())
    await settle()
    await harness.set_safety(dataclasses.replace(safe(2), ok=False))
    await harness.submit(order(), start=False)
    await harness.do("J-1", Transition.START)
    await harness.do("J-1", Transition.REVOKE_START)
    await harness.do("J-1", Transition.CANCEL)
    follower.cancel()
    assert [(j.state, j.removed) for j in seen] == [
        (S.NOT_ALLOWED_TO_START, False),
        (S.ALLOWED_TO_START, False),
        (S.NOT_ALLOWED_TO_START, False),
        (S.NOT_ALLOWED_TO_START, True),
    ]


async def test_a_follower_that_falls_far_behind_is_cut_off(harness: Harness) -> None:
    follow = harness.control.follow()
    first = asyncio.ensure_future(follow.__anext__())
    await settle()
    await harness.set_safety(dataclasses.replace(safe(2), ok=False))
    harness.book.store_new(order(), OPERATOR, False)
    for index in range(FOLLOWER_BACKLOG):
        step = Transition.START if index % 2 == 0 else Transition.REVOKE_START
        assert harness.book.apply("J-1", step, OPERATOR).ok
    with pytest.raises(FollowerTooSlow):
        await first
