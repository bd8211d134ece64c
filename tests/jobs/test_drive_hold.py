"""Drives hold the cell, as the jobs service sees it: a job does not ask for its start while a
drive has a problem (and says why, once), and a drive that goes bad while the job runs stops the
cycle and suspends the job, whose resume then needs a fresh approval, as after a safety trip."""

from __future__ import annotations

from cell._approvaltypes import ApprovalAction
from cell._drivetypes import Cia402State, DriveEmcy
from cell._jobtypes import JobState as S
from cell._jobtypes import JobSubstate as SUB
from cell._jobtypes import Transition
from jobs import InterruptCause
from jobs._runs import KEEP_ALIVE_PERIOD_S
from tests.jobs.conftest import Harness, drive, drive_board, order, settle

LOST = drive("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True)
FAULTED = drive(
    "gripper",
    3,
    state=Cia402State.FAULT,
    statusword=0x0008,
    last_emcy=DriveEmcy(0x2310, 0x03, "Continuous over-current", 5, True),
)


async def test_a_drive_that_loses_its_heartbeat_mid_cycle_stops_it_and_suspends_the_job(
    harness: Harness,
) -> None:
    first = await harness.running(order(runs_planned=5))
    await harness.publish(cycles=2, good=2)
    await harness.drives.publish(drive_board(2, conveyor=LOST))
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.INTERRUPTED, SUB.SUSPENDED)
    assert job.history[-1].reason == (
        "drive problem: drive conveyor heartbeat lost (cell stop accepted); "
        "resuming needs a fresh approval"
    )
    (actor, reason), *_ = harness.stop.calls
    assert actor.service == "jobs" and reason == "job J-1: drive conveyor heartbeat lost"
    assert harness.book.live("J-1").cause is InterruptCause.DRIVE_PROBLEM  # type: ignore[union-attr]
    await harness.publish(cycles=2, good=2, running=False)  # the stop took effect
    calls = list(first.calls)
    await harness.clock.advance(3 * KEEP_ALIVE_PERIOD_S)
    await settle()
    assert first.calls == calls, "the void lease gets nothing more, not even keep-alives"
    assert first.commands == ["run"]

    # The drive is back (fault reset approved elsewhere): resuming asks a fresh approval.
    await harness.drives.publish(drive_board(3))
    assert (await harness.do("J-1", Transition.RESUME, reason="conveyor back")).ok
    request = harness.approvals.requests[-1]
    assert request.action is ApprovalAction.RUN_PROGRAM and request.runs == 3
    second = await harness.approve()
    assert harness.job().state is S.RUNNING and second.commands == ["run"]


async def test_a_job_waits_without_asking_while_a_drive_is_faulted(harness: Harness) -> None:
    await harness.drives.publish(drive_board(2, gripper=FAULTED))
    assert (await harness.submit(order())).ok
    await harness.clock.advance(5)
    await settle()
    job = harness.job()
    assert (job.state, job.substate) == (S.ALLOWED_TO_START, SUB.WAITING)
    assert harness.approvals.requests == [], "nobody is asked while the drives hold the cell"
    said = [c.reason for c in job.history if c.reason.startswith("waits:")]
    assert said == ["waits: drive gripper in fault (Continuous over-current, EMCY 0x2310)"]
    assert "waiting for the drives" in harness.sequencer.statistics().phase
    await harness.drives.publish(drive_board(3))
    await settle()
    assert [r.action for r in harness.approvals.requests] == [ApprovalAction.RUN_PROGRAM]


async def test_an_unknown_drive_state_holds_a_start_and_a_disabled_drive_does_not(
    harness: Harness,
) -> None:
    await harness.drives.publish(harness.drives.latest.lost("nothing from gateways.canopen"))
    assert (await harness.submit(order())).ok
    said = harness.job().history[-1].reason
    assert said == "waits: the drive state is unknown (nothing from gateways.canopen)"
    assert harness.approvals.requests == []
    off = drive("conveyor", 2, state=Cia402State.SWITCH_ON_DISABLED)
    await harness.drives.publish(drive_board(2, conveyor=off))
    await settle()
    assert len(harness.approvals.requests) == 1
    await harness.approve()
    await harness.publish(cycles=0)
    assert harness.job().state is S.RUNNING
