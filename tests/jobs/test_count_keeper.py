"""A job's runs and parts follow the PLC's counters, exactly, through the sequencer: across
safety trips, lost leases, resumes (a new START resets the counters), restarts of the jobs
service and unknown status readings; and the next approval asks for exactly the runs left."""

from __future__ import annotations

import pytest

from cell._approvaltypes import ApprovalAction
from cell._jobtypes import JobResult, JobState, JobSubstate, Transition
from jobs._runs import KEEP_ALIVE_PERIOD_S
from tests.jobs.conftest import OPERATOR, FakeLease, Harness, order, safe, settle, tripped

pytestmark = pytest.mark.timeout(10)

S = JobState
SUB = JobSubstate


def counts(harness: Harness, job_order_id: str = "J-1") -> tuple[int, int, int]:
    """Runs completed, parts good and parts bad, as a client (the MES, the console) reads them."""
    job = harness.job(job_order_id)
    return job.runs_completed, job.parts_good, job.parts_bad


async def test_cycles_finished_after_a_trip_are_counted_and_the_resume_asks_for_the_rest(
    harness: Harness,
) -> None:
    await harness.running(order(runs_planned=12))
    for cycles in (1, 2, 3):
        await harness.publish(cycles=cycles, good=cycles)

    await harness.set_safety(tripped())
    assert harness.job().substate is SUB.SUSPENDED
    # The robot is not stopped yet: the PLC finishes two more cycles, then stops.
    await harness.publish(cycles=4, good=4)
    await harness.publish(cycles=5, good=4, bad=1)
    assert counts(harness) == (5, 4, 1)
    await harness.set_safety(safe(3))
    assert (await harness.do("J-1", Transition.RESUME)).ok
    assert len(harness.approvals.requests) == 1  # not asked while the last cycles may come
    assert "waiting for the PLC to report the robot stopped" in harness.sequencer.statistics().phase

    await harness.publish(cycles=6, good=5, bad=1, running=False)
    assert counts(harness) == (6, 5, 1)
    resume = harness.approvals.requests[-1]
    assert (resume.action, resume.runs) == (ApprovalAction.RESUME_AFTER_TRIP, 6)

    second = await harness.approve()
    await harness.publish(cycles=6, good=5, bad=1, running=False)  # still the last run's
    await harness.publish(cycles=0)  # the new START reset the counters
    assert counts(harness) == (6, 5, 1)
    for cycles in range(1, 7):
        await harness.publish(cycles=cycles, good=cycles)
    job = harness.job()
    assert (job.state, job.result) == (S.ENDED, JobResult.SUCCESSFUL)
    assert counts(harness) == (12, 11, 1)
    assert second.commands == ["run", "finish"]
    await harness.publish(cycles=6, good=6, running=False)
    assert counts(harness) == (12, 11, 1)
    assert len(harness.approvals.requests) == 2  # nothing more is asked for this job


async def test_cycles_finished_after_a_lost_lease_are_counted(harness: Harness) -> None:
    lease = await harness.running(order(runs_planned=5))
    await harness.publish(cycles=1, good=1)
    lease.kill("the approval service stopped")  # it restarts; the lease cannot outlive it
    await harness.clock.advance(KEEP_ALIVE_PERIOD_S)
    await settle()
    await harness.clock.advance(1.1)
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert len(harness.stop.calls) == 1
    await harness.publish(cycles=2, good=2)  # the stop arrives in the middle of a cycle's end
    await harness.publish(cycles=2, good=2, running=False)
    assert counts(harness) == (2, 2, 0)

    await harness.do("J-1", Transition.RESUME)
    request = harness.approvals.requests[-1]
    assert (request.action, request.runs) == (ApprovalAction.RUN_PROGRAM, 3)


async def test_a_restart_of_the_jobs_service_counts_the_cycles_done_meanwhile_once(
    harness: Harness,
) -> None:
    await harness.running(order(runs_planned=10))
    await harness.publish(cycles=2, good=2)
    await harness.crash()
    # While the jobs service is away the PLC status is unknown to it for a while, and the PLC
    # finishes two more cycles before the lease dies and the robot stops.
    await harness.publish(known=False)
    await harness.start()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert counts(harness) == (2, 2, 0)
    await harness.publish(cycles=3, good=3)
    await harness.publish(cycles=4, good=4, bad=0)
    assert counts(harness) == (4, 4, 0)

    await harness.crash()  # again, before the robot read stopped: the mark has the 4
    await harness.start()
    await harness.publish(cycles=5, good=4, bad=1, running=False)
    assert counts(harness) == (5, 4, 1)
    await harness.restart()
    await harness.publish(cycles=5, good=4, bad=1, running=False)
    assert counts(harness) == (5, 4, 1)  # the run was closed: nothing counted twice

    await harness.do("J-1", Transition.RESUME)
    assert harness.approvals.requests[-1].runs == 5


async def test_a_restart_while_the_run_was_starting_counts_it(harness: Harness) -> None:
    await harness.submit(order(runs_planned=3))
    lease = FakeLease()
    lease.block("run")  # the START is on its way when the jobs service dies
    await harness.approve(lease)
    assert harness.job().substate is SUB.READY
    await harness.crash()
    await harness.publish(cycles=2, good=2, running=False)  # it ran two cycles, then stopped
    await harness.start()
    job = harness.job()
    assert (job.state, job.substate) == (S.ALLOWED_TO_START, SUB.WAITING)
    assert counts(harness) == (2, 2, 0)
    assert harness.approvals.requests[-1].runs == 1


async def test_an_unknown_status_in_between_counts_nothing_and_resets_nothing(
    harness: Harness,
) -> None:
    await harness.running(order(runs_planned=10))
    await harness.publish(cycles=3, good=2, bad=1)
    await harness.publish(known=False)  # a corrupt image: the PLC answers, every field unknown
    assert counts(harness) == (3, 2, 1)
    await harness.publish(cycles=3, good=2, bad=1)
    assert counts(harness) == (3, 2, 1)
    await harness.publish(cycles=4, good=3, bad=1)
    assert counts(harness) == (4, 3, 1)
    assert harness.job().state is S.RUNNING


async def test_a_plc_gateway_restart_loses_no_cycle_and_adds_none(harness: Harness) -> None:
    await harness.running(order(runs_planned=10))
    await harness.publish(cycles=3, good=3)
    # The gateway goes away: safety and status read unknown; the PLC's heartbeat watchdog
    # stops the cycle, one more finished first.
    await harness.set_safety(tripped())
    await harness.publish(known=False)
    assert harness.job().substate is SUB.SUSPENDED
    await harness.publish(cycles=4, good=4, running=False)  # back, counters as the PLC has them
    assert counts(harness) == (4, 4, 0)
    await harness.publish(known=False)
    await harness.publish(cycles=4, good=4, running=False)
    assert counts(harness) == (4, 4, 0)


async def test_cycles_after_a_trip_that_complete_the_job_end_it(harness: Harness) -> None:
    await harness.running(order(runs_planned=5))
    await harness.publish(cycles=4, good=4)
    await harness.set_safety(tripped())
    await harness.publish(cycles=5, good=5, running=False)
    job = harness.job()
    assert (job.state, job.result, job.runs_completed) == (S.ENDED, JobResult.SUCCESSFUL, 5)
    assert "after it was interrupted" in job.history[-1].reason
    await harness.set_safety(safe(3))
    assert len(harness.approvals.requests) == 1


async def test_the_next_job_waits_for_the_last_runs_counters_before_it_is_asked(
    harness: Harness,
) -> None:
    await harness.running(order("A", runs_planned=10))
    await harness.submit(order("B", runs_planned=2))
    await harness.publish(cycles=2, good=2)
    assert (await harness.do("A", Transition.STOP, reason="end of shift")).ok
    assert harness.job("A").state is S.ENDED
    await harness.publish(cycles=3, good=3)  # the robot finishes its cycle as it stops
    assert [r.job_order_id for r in harness.approvals.requests] == ["A"]
    await harness.publish(cycles=3, good=3, running=False)
    assert counts(harness, "A") == (3, 3, 0)  # the MES reads what the PLC did
    assert [r.job_order_id for r in harness.approvals.requests] == ["A", "B"]
    await harness.approve()
    await harness.publish(cycles=0)
    await harness.publish(cycles=2, good=2)
    assert counts(harness, "B") == (2, 2, 0)
    assert counts(harness, "A") == (3, 3, 0)


async def test_a_count_the_store_refuses_is_counted_again_with_the_next_reading(
    harness: Harness,
) -> None:
    await harness.running(order(runs_planned=10))
    db = harness.store._conn()
    db.execute(
        "CREATE TRIGGER no_marks BEFORE INSERT ON job_counter_mark BEGIN "
        "SELECT RAISE(ABORT, 'disk says no'); END"
    )
    await harness.publish(cycles=1, good=1)
    assert counts(harness) == (0, 0, 0)  # neither the count nor the mark went in
    assert harness.sequencer.statistics().counting.write_failures >= 1
    db.execute("DROP TRIGGER no_marks")
    await harness.publish(cycles=2, good=2)
    assert counts(harness) == (2, 2, 0)


async def test_a_cell_stopped_from_outside_suspends_the_job_and_counts_its_last_cycles(
    harness: Harness,
) -> None:
    await harness.running(order(runs_planned=6))
    await harness.publish(cycles=2, good=2)
    result = await harness.control.cell_stopped(OPERATOR, "smoke at the feeder")
    assert result.ok, result.detail
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert "the cell was stopped by olga via web: smoke at the feeder" in job.history[-1].reason
    await harness.publish(cycles=3, good=3)  # the cycle under way ends as the robot stops
    await harness.publish(cycles=3, good=3, running=False)
    assert counts(harness) == (3, 3, 0)
    await harness.do("J-1", Transition.RESUME)
    assert harness.approvals.requests[-1].runs == 3
