"""The sequencer: runs one job at a time, each behind an operator's approval.

It takes the job that has the cell's attention (`_choosing`), asks the approval service for a
cycle lease (`_asking`), runs the program through that lease (`_runs`), has its runs and parts
counted from the PLC's counters (`_count_keeper`, by the rule of `_counting`), and ends the job
when the planned runs are done. A safety trip suspends the job and voids the lease; so does a
drive problem (a drive missing, silent, faulted, or the drive state unknown), which also stops
the cycle; a lease that dies otherwise suspends it too; resuming needs a fresh approval. Stop
and Abort go straight to the cell's Stop capability (`_stopping`) and never wait for the sequencer.

Counting outlives running: a program run stays counted after its job is suspended or ended,
until the PLC reports the robot stopped, and no approval is asked while it is, so the next
request asks for exactly the runs that are left.

Every step reads the job again after each await: a caller may have stopped, aborted or revoked
it meanwhile, and the sequencer then undoes what it just did (stops the cycle, finishes the
lease) instead of carrying on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar

from cell import CellStatus, Clock, DriveBoard, Feed, SafetySnapshot
from cell._jobtypes import JobState, JobSubstate
from jobs._asking import RETRY_S, ApprovalAsker
from jobs._audit_pump import pump_audit
from jobs._book import JobBook
from jobs._choosing import next_job, waiting_behind, window_wait_s
from jobs._count_keeper import CountKeeper, CountStatistics
from jobs._drivehold import trip_of
from jobs._jobcalls import JobCalls
from jobs._machine import CellMove
from jobs._model import JOBS_ACTOR, InterruptCause, JobRecord
from jobs._ports import ApprovalPort, AuditRecorder, LeasePort, StopPort
from jobs._recovery import recover
from jobs._runs import RUN_TIMEOUT_S, Leases, Run
from jobs._stopping import CellStop, describe
from jobs._store import JobStoreError
from jobs._waiting import Waits

log = logging.getLogger(__name__)

T = TypeVar("T")

END_GRACE_S = 1.0  # a lease that dies as the last run ends: time for the count to arrive


@dataclass(frozen=True, slots=True)
class SequencerStatistics:
    """What the sequencer is doing, for the console and /metrics."""

    phase: str
    job_order_id: str
    approval_id: str
    lease_usable: bool
    approvals_asked: int
    stops_sent: int
    safety_trips: int
    leases_lost: int
    keep_alive_misses: int
    counting: CountStatistics


class Sequencer:
    """Runs the job orders of a JobBook, one at a time, through approved cycle leases."""

    def __init__(
        self,
        book: JobBook,
        approvals: ApprovalPort,
        stop: StopPort,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        clock: Clock,
        audit: AuditRecorder,
        drives: Feed[DriveBoard] | None = None,
    ) -> None:
        self._book = book
        self._safety = safety
        # The drive board as gateways.canopen shows it; None: the cell has no drives.
        self._drives = drives
        self._status = status
        self._clock = clock
        self._audit = audit
        self._wake = asyncio.Event()
        self._waits = Waits(clock, self._wake)
        self._stop_cell = CellStop(stop, clock, self._spawn)
        self._leases = Leases(clock, self._waits, self._wake)
        self._asker = ApprovalAsker(
            book, approvals, safety, clock, self._waits, self._leases, self._set_phase, drives
        )
        self._counter = CountKeeper(book, status, clock, on_close=self._wake.set)
        self._calls = JobCalls(
            book, self._leases, self._stop_cell, self._run_for, self._wake, clock
        )
        self._active: Run | None = None
        self._group: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._closed = False
        self._main_task: asyncio.Task[None] | None = None
        self._phase = "starting"
        # Which occupant each waiting job was last told it waits behind (told once each).
        self._told_waiting: dict[str, str] = {}
        self._counts: Counter[str] = Counter()
        self._audit_idle = asyncio.Event()
        self._audit_idle.set()

    # -- lifecycle ----------------------------------------------------------------------------

    async def __aenter__(self) -> Sequencer:
        group = asyncio.TaskGroup()
        await group.__aenter__()
        self._group = group
        self._book.add_listener(self._wake.set)
        # Before anything reads the status: a run open at the last stop is counted on first.
        self._counter.recover()
        self._spawn(self._counter.follow())
        self._spawn(self._follow(self._safety))
        if self._drives is not None:
            self._spawn(self._follow(self._drives))
        self._spawn(self._follow(self._status, only_while_counting=True))
        self._spawn(pump_audit(self._book, self._audit, self._clock, self._audit_idle))
        self._main_task = self._spawn(self._main())
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Stop a running job's cycle, flush the ledger queue, end every task; safe twice."""
        if self._closed:
            return
        self._closed = True
        try:
            # The main loop goes first: it may hold the lease lock in a command that hangs.
            if self._main_task is not None:
                self._main_task.cancel()
                await asyncio.wait({self._main_task})
            await self._shut_down_run()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._audit_idle.wait(), timeout=1.0)
        except Exception:
            log.exception("the sequencer did not close cleanly")
        finally:
            for task in list(self._tasks):
                task.cancel()
            group, self._group = self._group, None
            if group is not None:
                try:
                    await group.__aexit__(None, None, None)
                except Exception:
                    log.exception("a sequencer task had failed")

    def statistics(self) -> SequencerStatistics:
        """What the sequencer is doing now."""
        run = self._active
        return SequencerStatistics(
            phase=self._phase,
            job_order_id=run.job_order_id if run else "",
            approval_id=run.approval_id if run else "",
            lease_usable=bool(run and run.usable),
            approvals_asked=self._asker.asked,
            stops_sent=self._stop_cell.sent,
            safety_trips=self._counts["safety_trips"],
            leases_lost=self._counts["leases_lost"],
            keep_alive_misses=self._leases.keep_alive_misses,
            counting=self._counter.statistics(),
        )

    def _spawn(self, coro: Coroutine[Any, Any, T]) -> asyncio.Task[T]:
        if self._group is None:
            raise RuntimeError("the sequencer is not running")
        task = self._group.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _set_phase(self, phase: str) -> None:
        self._phase = phase

    @property
    def calls(self) -> JobCalls:
        """Pause, resume, stop, abort of the running job, and a cell stopped from outside."""
        return self._calls

    def _run_for(self, job_order_id: str) -> Run | None:
        run = self._active
        return run if run is not None and run.job_order_id == job_order_id else None

    # -- the main loop ------------------------------------------------------------------------

    async def _follow(self, feed: Feed[Any], *, only_while_counting: bool = False) -> None:
        async for _ in feed.follow():
            # The status changes every poll; it matters only while a run is on or counted.
            if not only_while_counting or self._active is not None or self._counter.open_job:
                self._wake.set()

    def _tell_the_waiting(self, occupant: JobRecord) -> None:
        """Say once in each waiting job's history why it waits: an Interrupted job holds the
        cell until someone resumes, stops or aborts it (the cell runs one job at a time)."""
        for record in waiting_behind(self._book, occupant):
            if self._told_waiting.get(record.job_order_id) == occupant.job_order_id:
                continue
            self._told_waiting[record.job_order_id] = occupant.job_order_id
            substate = occupant.substate.value if occupant.substate else ""
            self._book.note(
                record.job_order_id,
                "waiting_behind",
                f"waits: job {occupant.job_order_id} is Interrupted"
                + (f" ({substate})" if substate else "")
                + " and holds the cell; resume, stop or abort it first",
            )

    async def _main(self) -> None:
        found = recover(self._book)
        for job_order_id, approval_id in found.refollow.items():
            self._asker.follow_again(job_order_id, approval_id)
        if found.moving:
            outcome = await self._stop_cell(
                JOBS_ACTOR, f"the jobs service restarted while {', '.join(found.moving)} could move"
            )
            log.warning("jobs %s were moving at restart; cell stop %s", found.moving, outcome)
        while True:
            self._wake.clear()
            try:
                self._count()
                job = next_job(self._book, self._clock)
                if job is not None:
                    self._tell_the_waiting(job)
                run = self._active
                if run is not None and (job is None or job.job_order_id != run.job_order_id):
                    await self._release()  # its job was stopped, aborted, revoked or cancelled
                    continue
                if job is None:
                    self._phase = "idle"
                    await self._waits.until_change(window_wait_s(self._book, self._clock))
                    continue
                await self._step(job)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("the sequencer failed; stopping the cycle and retrying")
                self._phase = "failed; retrying"
                await self._stop_cell(JOBS_ACTOR, "the jobs sequencer failed")
                with contextlib.suppress(Exception):
                    await self._release()
                await self._clock.sleep(RETRY_S)

    def _count(self) -> None:
        """Count the newest reading, and let the counted run close once its job is done with it.

        A run is still wanted while its job runs it (Running, or Held on a live lease); after
        that it closes as soon as the PLC reports the robot stopped.
        """
        self._counter.observe()
        counted = self._counter.open_job
        if not counted:
            return
        run = self._run_for(counted)
        record = self._book.live(counted)
        wanted = (
            run is not None
            and not run.released
            and record is not None
            and (
                record.state is JobState.RUNNING
                or (record.substate is JobSubstate.HELD and run.usable)
            )
        )
        if not wanted:
            self._counter.release()

    async def _step(self, job: JobRecord) -> None:
        """One step for the job that has the cell's attention."""
        job_order_id = job.job_order_id
        run = self._run_for(job_order_id)
        if job.state is JobState.ALLOWED_TO_START:
            if job.substate is JobSubstate.READY:
                # Only `_start_run` leaves a job Ready, and it moves it on before returning;
                # finding one here means that move failed, so the run's fate is unknown.
                await self._stop_cell(JOBS_ACTOR, f"job {job_order_id} was left Ready")
                await self._release()
                self._book.move(job_order_id, CellMove.REQUEUED, "its start was interrupted")
                return
            if await self._counting_goes_on(job_order_id):
                return
            await self._start(job_order_id, resume=False)
            return
        if job.state is JobState.RUNNING:
            if run is None:
                outcome = await self._stop_cell(JOBS_ACTOR, f"job {job_order_id} has no lease")
                self._book.move(
                    job_order_id,
                    CellMove.SUSPENDED,
                    f"no cycle lease is held for it (stop {outcome})",
                    cause=InterruptCause.LEASE_LOST,
                )
                return
            await self._watch(run)
            return
        # Interrupted
        if job.substate is JobSubstate.HELD and run is not None and run.usable:
            await self._watch(run)
            return
        if run is not None:
            await self._release()
            return
        if job.substate is JobSubstate.HELD:
            self._book.move(
                job_order_id,
                CellMove.SUSPENDED,
                f"its cycle lease ended while it was held ({self._leases.last_end or 'gone'}); "
                "resuming needs a fresh approval",
                cause=InterruptCause.LEASE_LOST,
            )
            return
        if await self._counting_goes_on(job_order_id):
            return
        planned = job.order.runs_planned
        if job.runs_completed >= planned:
            # The PLC finished the last planned runs after the job was interrupted.
            self._book.move(
                job_order_id,
                CellMove.COMPLETED,
                f"all {planned} runs completed ({job.parts_good} good, {job.parts_bad} bad "
                "parts), the last of them after it was interrupted",
            )
            return
        if job.resume_by is not None:
            await self._start(job_order_id, resume=True)
            return
        self._phase = f"job {job_order_id} interrupted; waiting for resume, stop or abort"
        await self._waits.until_change()

    async def _counting_goes_on(self, job_order_id: str) -> bool:
        """Wait (one change) while a program run is still counted: True when it was.

        No approval is asked meanwhile: the runs it asks for must be the ones left once the PLC
        has finished, and a START for another job would reset the counters before they are read.
        """
        counted = self._counter.open_job
        if not counted:
            return False
        self._phase = (
            f"job {job_order_id}: waiting for the PLC to report the robot stopped, to count the "
            f"last cycles of job {counted}"
        )
        await self._waits.until_change(self._counter.settle_left_s())
        return True

    # -- starting (and resuming after a fresh approval) ------------------------------------------

    async def _start(self, job_order_id: str, *, resume: bool) -> None:
        grant = await self._asker.approved(job_order_id, resume=resume)
        if grant is not None:
            await self._start_run(job_order_id, resume, grant.lease, grant.approval_id)

    async def _start_run(
        self, job_order_id: str, resume: bool, lease: LeasePort, approval_id: str
    ) -> None:
        record = self._book.live(job_order_id)
        if record is None:
            await self._leases.quietly(lease.finish())
            return
        run = Run(
            job_order_id=job_order_id,
            job_seq=record.seq,
            program=record.order.program,
            lease=lease,
            approval_id=approval_id,
        )
        self._active = run
        run.keeper = self._spawn(self._leases.keep_alive(run))
        if not resume:
            moved = self._book.move(
                job_order_id,
                CellMove.APPROVED,
                f"approved ({approval_id}); starting program {run.program}",
            )
            if not moved.ok:
                return

        def still_wanted() -> bool:
            now = self._book.live(job_order_id)
            if now is None:
                return False
            if resume:
                return now.state is JobState.INTERRUPTED and now.resume_by is not None
            return now.state is JobState.ALLOWED_TO_START and now.substate is JobSubstate.READY

        self._phase = f"job {job_order_id}: starting program {run.program}"
        # The mark goes into the store before the START can reach the PLC: a restart after
        # this point counts the run on from it.
        if not self._counter.open(run.job_seq, job_order_id, approval_id):
            raise JobStoreError(f"job {job_order_id}: the run's counter mark was not stored")
        async with run.lock:
            result = await self._leases.command(lease.run, RUN_TIMEOUT_S)
        if result.accepted:
            self._counter.confirmed(approval_id)
        if not still_wanted():
            if result.accepted:  # it started while a caller was ending it: end it again
                await self._stop_cell(JOBS_ACTOR, f"job {job_order_id} ended as its run started")
            return
        if not result.accepted:
            self._asker.not_started(
                job_order_id, resume, f"the approved run was refused: {describe(result)}"
            )
            return
        if resume:
            self._book.move(
                job_order_id,
                CellMove.RESUMED,
                f"resumed: program {run.program} running again under approval {approval_id}",
                resume_by=None,
                cause=InterruptCause.NONE,
            )
        else:
            self._book.move(
                job_order_id,
                CellMove.RUNNING,
                f"running program {run.program} under approval {approval_id}",
            )

    # -- running --------------------------------------------------------------------------------

    async def _watch(self, run: Run) -> None:
        """One look at a running (or held) job: trip, done, lease, program; then wait."""
        job_order_id = run.job_order_id
        drives = self._drives.latest if self._drives is not None else None
        tripped = trip_of(self._safety.latest, drives)
        if tripped is not None:
            # The approval service voids the lease itself: nothing more goes through it.
            run.void = True
            said = tripped.said
            if tripped.cause is InterruptCause.SAFETY_TRIP:
                self._counts["safety_trips"] += 1
            if tripped.stop_cell:
                outcome = await self._stop_cell(JOBS_ACTOR, f"job {job_order_id}: {said}"[:200])
                said = f"drive problem: {said} (cell stop {outcome})"
            self._book.move(
                job_order_id,
                CellMove.SUSPENDED,
                f"{said}; resuming needs a fresh approval",
                cause=tripped.cause,
            )
            return
        record = self._book.live(job_order_id)
        assert record is not None
        planned = record.order.runs_planned
        if record.runs_completed >= planned:
            self._book.move(
                job_order_id,
                CellMove.COMPLETED,
                f"all {planned} runs completed ({record.parts_good} good, "
                f"{record.parts_bad} bad parts)",
            )
            return
        now = self._clock.monotonic_ns()
        if run.dead_reason:
            waited_s = (now - run.dead_at_ns) / 1e9
            if waited_s < END_GRACE_S:
                # The approval service ends the lease when the count is reached; give the
                # status that shows the last run a moment to arrive.
                await self._waits.until_change(END_GRACE_S - waited_s)
                return
            self._counts["leases_lost"] += 1
            self._book.move(
                job_order_id,
                CellMove.SUSPENDED,
                f"its cycle lease ended ({run.dead_reason}); resuming needs a fresh approval",
                cause=InterruptCause.LEASE_LOST,
            )
            await self._stop_cell(JOBS_ACTOR, f"job {job_order_id}: its cycle lease ended")
            return
        status = self._status.latest
        started = self._counter.started(run.approval_id)
        if record.state is JobState.RUNNING and started and status.known:
            if status.moving:
                run.stopped_since_ns = None
            else:
                if run.stopped_since_ns is None:
                    run.stopped_since_ns = now
                waited_s = (now - run.stopped_since_ns) / 1e9
                if waited_s < END_GRACE_S:
                    await self._waits.until_change(END_GRACE_S - waited_s)
                    return
                fault = f", fault code {status.robot_fault_code}" if status.faulted else ""
                self._book.move(
                    job_order_id,
                    CellMove.SUSPENDED,
                    f"the program stopped on its own (robot {status.robot_mode.value}{fault}); "
                    "resuming needs a fresh approval",
                    cause=InterruptCause.PROGRAM_STOPPED,
                )
                return
        self._phase = f"job {job_order_id}: {record.state.value}, {record.runs_completed}/{planned}"
        await self._waits.until_change()

    async def _release(self) -> None:
        """End the current run: finish its lease unless it is void or dead."""
        run, self._active = self._active, None
        if run is None:
            return
        result = await self._leases.finish(run)
        if result is not None and not result.accepted:
            log.warning("lease of job %s not finished: %s", run.job_order_id, describe(result))
            await self._stop_cell(JOBS_ACTOR, f"job {run.job_order_id}: lease not finished")

    async def _shut_down_run(self) -> None:
        run = self._active
        if run is None:
            return
        record = self._book.live(run.job_order_id)
        if record is not None and record.state in {JobState.RUNNING, JobState.INTERRUPTED}:
            outcome = await self._stop_cell(JOBS_ACTOR, "the jobs service is stopping")
            self._book.move(
                run.job_order_id,
                CellMove.SUSPENDED,
                f"the jobs service stopped (cell stop {outcome}); resuming needs a fresh approval",
                cause=InterruptCause.RESTART,
            )
        elif record is not None and record.substate is JobSubstate.READY:
            outcome = await self._stop_cell(JOBS_ACTOR, "the jobs service is stopping")
            self._book.move(
                run.job_order_id,
                CellMove.REQUEUED,
                f"the jobs service stopped as its run started (cell stop {outcome})",
            )
        await self._release()
