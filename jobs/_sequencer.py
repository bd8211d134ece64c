"""The sequencer: runs one job at a time, each behind an operator's approval.

It takes the highest-priority job that is allowed to start, asks the approval service for a
cycle lease, runs the program through that lease, counts runs and parts from the cell status,
and ends the job when the planned runs are done. A safety trip suspends the job and voids the
lease; a lease that dies otherwise suspends it too; resuming either needs a fresh approval.
Stop and Abort go straight to the cell's Stop capability and never wait for the sequencer.

Every step reads the job again after each await: a caller may have stopped, aborted or revoked
it meanwhile, and the sequencer then undoes what it just did (stops the cycle, finishes the
lease) instead of carrying on.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, TypeVar

from cell import (
    Actor,
    CapabilityError,
    CellStatus,
    Clock,
    CommandOutcome,
    CommandResult,
    Feed,
    SafetySnapshot,
)
from cell._approvaltypes import ApprovalAction, ApprovalRequest, ApprovalState
from cell._jobtypes import JobState, JobSubstate, Refusal, Transition, TransitionResult
from jobs._book import JobBook
from jobs._machine import CellMove
from jobs._model import JOBS_ACTOR, InterruptCause, JobRecord, via_for
from jobs._ports import ApprovalPort, AuditRecorder, LeasePort, StopPort, TicketPort

log = logging.getLogger(__name__)

T = TypeVar("T")

KEEP_ALIVE_PERIOD_S = 0.5  # the approval service wants one at least every second
KEEP_ALIVE_SILENCE_S = 2.5  # unanswered this long, the lease is lost (it dies at 3 s)
ASK_TIMEOUT_S = 5.0  # an ask or a ticket look-up; the approval service answers in ms
RUN_TIMEOUT_S = 5.0  # select handshake plus start, each acked by the PLC
COMMAND_TIMEOUT_S = 2.0  # hold, resume, finish
STOP_WAIT_S = 1.0  # how long a Stop or Abort caller waits to hear the Stop's outcome
END_GRACE_S = 1.0  # a lease that dies as the last run ends: time for the count to arrive
RETRY_S = 2.0  # the approval service unreachable: ask again after this long
WINDOW_RECHECK_S = 60.0  # the wall clock can jump; look at start windows at least this often
_U16 = 0xFFFF
_RESET_DELTA = 0x8000  # a counter "advancing" this far between two readings was reset


class _Abandoned:
    """The job no longer wanted what was being waited for."""


_ABANDONED = _Abandoned()


def describe(result: CommandResult) -> str:
    """A command result in words, for the history and the log."""
    if result.accepted:
        return "accepted"
    return f"{result.outcome.value}: {result.detail}" if result.detail else result.outcome.value


def _relayed(actor: Actor) -> Actor:
    """The person behind a request, as the jobs service relays it to the cell."""
    return Actor(service="jobs", person=actor.person, terminal=actor.terminal)


@dataclass
class _Run:
    """One program run under one cycle lease, and how far its counting has got."""

    job_order_id: str
    program: int
    lease: LeasePort
    approval_id: str
    base: tuple[int, int, int]  # the job's runs, good and bad parts when this run began
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)  # one lease command at a time
    void: bool = False  # a safety trip voided it: nothing more goes through it
    dead_reason: str = ""
    dead_at_ns: int = 0
    released: bool = False
    keeper: asyncio.Task[None] | None = None
    sent_version: int | None = None  # the status feed's version when `run` was sent
    counting: bool = False
    raw: tuple[int, int, int] = (0, 0, 0)
    counted: list[int] = field(default_factory=lambda: [0, 0, 0])
    stopped_since_ns: int | None = None  # when the program was first seen stopped

    @property
    def usable(self) -> bool:
        """Whether commands may still go through the lease."""
        return not (self.void or self.dead_reason or self.released)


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
    ) -> None:
        self._book = book
        self._approvals = approvals
        self._stop = stop
        self._safety = safety
        self._status = status
        self._clock = clock
        self._audit = audit
        self._wake = asyncio.Event()
        self._active: _Run | None = None
        self._last_lease_end = ""
        self._refollow: dict[str, str] = {}  # job id -> approval id asked before a restart
        self._ask_not_before_ns = 0
        self._group: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._closed = False
        self._main_task: asyncio.Task[None] | None = None
        self._phase = "starting"
        self._counts: Counter[str] = Counter()
        self._audit_idle = asyncio.Event()
        self._audit_idle.set()

    # -- lifecycle ----------------------------------------------------------------------------

    async def __aenter__(self) -> Sequencer:
        group = asyncio.TaskGroup()
        await group.__aenter__()
        self._group = group
        self._book.add_listener(self._wake.set)
        self._spawn(self._follow(self._safety))
        self._spawn(self._follow(self._status, only_while_running=True))
        self._spawn(self._pump_audit())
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
            approvals_asked=self._counts["approvals_asked"],
            stops_sent=self._counts["stops_sent"],
            safety_trips=self._counts["safety_trips"],
            leases_lost=self._counts["leases_lost"],
            keep_alive_misses=self._counts["keep_alive_misses"],
        )

    def _spawn(self, coro: Coroutine[Any, Any, T]) -> asyncio.Task[T]:
        if self._group is None:
            raise RuntimeError("the sequencer is not running")
        task = self._group.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # -- what callers ask for while a job runs -------------------------------------------------

    async def pause(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Running -> Interrupted/Held, holding the cycle through the lease."""
        result = self._book.apply(job_order_id, Transition.PAUSE, actor, reason)
        if not result.ok:
            return result
        run = self._run_for(job_order_id)
        if run is None or not run.usable:
            outcome = await self._stop_cell(_relayed(actor), f"job {job_order_id} paused")
            self._book.move(
                job_order_id,
                CellMove.SUSPENDED,
                f"there was no live cycle lease to hold through, so the cycle was stopped "
                f"(stop {outcome}); resuming needs a fresh approval",
                cause=InterruptCause.PROGRAM_STOPPED,
            )
            return TransitionResult(
                Refusal.NONE, f"job {job_order_id} paused: no live lease, the cycle was stopped"
            )
        async with run.lock:
            held = await self._command(run.lease.hold, COMMAND_TIMEOUT_S)
        if held.accepted:
            return TransitionResult(Refusal.NONE, f"job {job_order_id} is held")
        # The person asked for motion to cease; when the hold is refused, a stop does that.
        outcome = await self._stop_cell(_relayed(actor), f"job {job_order_id}: hold refused")
        self._book.move(
            job_order_id,
            CellMove.SUSPENDED,
            f"the hold was refused ({describe(held)}), so the cycle was stopped (stop {outcome}); "
            "resuming needs a fresh approval",
            cause=InterruptCause.PROGRAM_STOPPED,
        )
        return TransitionResult(
            Refusal.NONE,
            f"job {job_order_id} is interrupted: the hold was refused, the cycle was stopped",
        )

    async def resume(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Interrupted -> Running: through the held lease, or after a fresh approval."""
        check = self._book.check(job_order_id, Transition.RESUME)
        if not check.ok:
            return self._book.record_refusal(actor, Transition.RESUME, job_order_id, check)
        record = self._book.live(job_order_id)
        assert record is not None
        run = self._run_for(job_order_id)
        if record.substate is JobSubstate.HELD and run is not None and run.usable:
            async with run.lock:
                resumed = await self._command(run.lease.resume, COMMAND_TIMEOUT_S)
            if resumed.accepted:
                result = self._book.apply(job_order_id, Transition.RESUME, actor, reason)
                if not result.ok:  # stopped or aborted while the resume was on its way
                    await self._stop_cell(_relayed(actor), f"job {job_order_id} was ending")
                return result
            if await self._lease_alive(run):
                refusal = TransitionResult(
                    Refusal.UNABLE_TO_ACCEPT,
                    f"the cell did not resume ({describe(resumed)}); job {job_order_id} stays "
                    "Interrupted/Held",
                )
                return self._book.record_refusal(actor, Transition.RESUME, job_order_id, refusal)
            self._lease_dead(run, "it had ended when the resume was sent")
        if record.resume_by is not None:
            return TransitionResult(
                Refusal.NONE,
                f"a resume of job {job_order_id} already waits for approval "
                f"{record.approval_id or '(being asked)'}",
            )
        self._book.note(
            job_order_id,
            "resume_requested",
            reason or "resume requested; it needs a fresh approval",
            actor,
            resume_by=actor,
        )
        return TransitionResult(
            Refusal.NONE, f"job {job_order_id}: resume requested; it waits for an approval"
        )

    async def stop(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Running or Interrupted -> Ended, stopping the cycle at once."""
        result = self._book.apply(job_order_id, Transition.STOP, actor, reason)
        if not result.ok:
            return result
        outcome = await self._stop_cell(_relayed(actor), reason or f"job {job_order_id} stopped")
        return TransitionResult(Refusal.NONE, f"job {job_order_id} is Ended; cell stop {outcome}")

    async def abort(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Any unfinished state -> Aborted, stopping the cycle at once if it could be moving."""
        before = self._book.live(job_order_id)
        result = self._book.apply(job_order_id, Transition.ABORT, actor, reason)
        if not result.ok or before is None:
            return result
        moving = (
            before.state in {JobState.RUNNING, JobState.INTERRUPTED}
            or before.substate is JobSubstate.READY
            or self._run_for(job_order_id) is not None
        )
        if not moving:
            return TransitionResult(
                Refusal.NONE, f"job {job_order_id} is Aborted; it had not started"
            )
        outcome = await self._stop_cell(_relayed(actor), reason or f"job {job_order_id} aborted")
        return TransitionResult(Refusal.NONE, f"job {job_order_id} is Aborted; cell stop {outcome}")

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """The cell was stopped from outside: the job that occupied it is Interrupted/Suspended.

        The stop itself has gone out already (through the caller's own Stop). The run's lease is
        finished by the main loop, so resuming the job needs a fresh approval.
        """
        record = next(
            (r for r in self._book.live_records() if r.state is JobState.RUNNING), None
        ) or next(
            (
                r
                for r in self._book.live_records()
                if r.state is JobState.INTERRUPTED and r.substate is JobSubstate.HELD
            ),
            None,
        )
        who = actor.person or actor.service
        if record is None:
            return TransitionResult(Refusal.NONE, "no job was running; nothing to record")
        job_order_id = record.job_order_id
        # The main loop sees the job Suspended and finishes the run's lease.
        self._book.move(
            job_order_id,
            CellMove.SUSPENDED,
            f"the cell was stopped by {who} via {actor.service}"
            + (f": {reason}" if reason else "")
            + "; resuming needs a fresh approval",
            cause=InterruptCause.PROGRAM_STOPPED,
        )
        self._wake.set()
        return TransitionResult(Refusal.NONE, f"job {job_order_id} is Interrupted (Suspended)")

    def _run_for(self, job_order_id: str) -> _Run | None:
        run = self._active
        return run if run is not None and run.job_order_id == job_order_id else None

    # -- the main loop ------------------------------------------------------------------------

    async def _follow(self, feed: Feed[Any], *, only_while_running: bool = False) -> None:
        async for _ in feed.follow():
            # The status changes every poll; it matters only while a run is being counted.
            if not only_while_running or self._active is not None:
                self._wake.set()

    async def _main(self) -> None:
        await self._recover()
        while True:
            self._wake.clear()
            try:
                job = self._next_job()
                run = self._active
                if run is not None and (job is None or job.job_order_id != run.job_order_id):
                    await self._release()  # its job was stopped, aborted, revoked or cancelled
                    continue
                if job is None:
                    self._phase = "idle"
                    await self._sleep_until_wake(self._window_wait_s())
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

    def _next_job(self) -> JobRecord | None:
        """The job that occupies the cell, else the best one allowed to start now."""
        records = self._book.live_records()
        for record in records:
            if record.state in {JobState.RUNNING, JobState.INTERRUPTED} or (
                record.substate is JobSubstate.READY
            ):
                return record
        now = self._clock.wall_ns()
        candidates = []
        for record in records:
            if record.state is not JobState.ALLOWED_TO_START:
                continue
            order = record.order
            if order.end_time_ns and order.end_time_ns <= now:
                self._book.move(
                    record.job_order_id,
                    CellMove.NOT_STARTED,
                    "its time window closed before it could start",
                )
                continue
            if order.start_time_ns and order.start_time_ns > now:
                continue
            candidates.append(record)
        return min(candidates, key=lambda r: (-r.order.priority, r.seq), default=None)

    def _window_wait_s(self) -> float | None:
        now = self._clock.wall_ns()
        starts = [
            (r.order.start_time_ns - now) / 1e9
            for r in self._book.live_records()
            if r.state is JobState.ALLOWED_TO_START and r.order.start_time_ns > now
        ]
        return min([*starts, WINDOW_RECHECK_S]) if starts else None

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
                f"its cycle lease ended while it was held ({self._last_lease_end or 'gone'}); "
                "resuming needs a fresh approval",
                cause=InterruptCause.LEASE_LOST,
            )
            return
        if job.resume_by is not None:
            await self._start(job_order_id, resume=True)
            return
        self._phase = f"job {job_order_id} interrupted; waiting for resume, stop or abort"
        await self._sleep_until_wake()

    # -- recovery -----------------------------------------------------------------------------

    async def _recover(self) -> None:
        """Jobs that were moving when the service last stopped are moving no longer."""
        moving = []
        for record in self._book.live_records():
            job_order_id = record.job_order_id
            if record.state is JobState.RUNNING or record.substate is JobSubstate.HELD:
                self._book.move(
                    job_order_id,
                    CellMove.SUSPENDED,
                    "the jobs service restarted; its cycle lease is gone and resuming needs a "
                    "fresh approval",
                    cause=InterruptCause.RESTART,
                )
                moving.append(job_order_id)
            elif record.substate is JobSubstate.READY:
                # AllowedToStart has no arrow to Interrupted: the job never went Running here,
                # so it waits again; its approval may have run already, so a new one is asked.
                self._book.move(
                    job_order_id,
                    CellMove.REQUEUED,
                    "the jobs service restarted before its approved run was confirmed; "
                    "approval is asked again",
                )
                moving.append(job_order_id)
            elif record.approval_id and (
                record.substate is JobSubstate.WAITING or record.resume_by is not None
            ):
                self._refollow[job_order_id] = record.approval_id
        if moving:
            outcome = await self._stop_cell(
                JOBS_ACTOR, f"the jobs service restarted while {', '.join(moving)} could move"
            )
            log.warning("jobs %s were moving at restart; cell stop %s", moving, outcome)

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

    # -- starting (and resuming after a fresh approval) ------------------------------------------

    async def _start(self, job_order_id: str, *, resume: bool) -> None:
        record = self._book.live(job_order_id)
        assert record is not None
        asked_for = (record.order.program, record.order.runs_planned)

        def wanted() -> bool:
            now = self._book.live(job_order_id)
            if now is None:
                return False
            if resume:
                return now.state is JobState.INTERRUPTED and now.resume_by is not None
            return (
                now.state is JobState.ALLOWED_TO_START
                and now.substate is JobSubstate.WAITING
                and (now.order.program, now.order.runs_planned) == asked_for
            )

        # Nobody is asked to approve a start while the cell is not safe: they could not. The
        # main loop picks again once it is, so a job allowed meanwhile can go first.
        if not self._safety.latest.ok:
            self._phase = f"job {job_order_id}: waiting for safety to be ok"
            await self._sleep_until_wake()
            return
        wait_s = (self._ask_not_before_ns - self._clock.monotonic_ns()) / 1e9
        if wait_s > 0:
            await self._sleep_until_wake(wait_s)
            return
        if not wanted():
            return
        ticket, approval_id = await self._ticket_for(record, resume)
        if ticket is None:
            return
        self._phase = f"job {job_order_id}: waiting for approval {approval_id}"
        try:
            outcome = await self._while(wanted, ticket.lease())
        except CapabilityError as err:
            # The approval service restarted: follow the same request again if it still
            # stands, so the desk does not show it twice; ask anew only if it is gone.
            self._book.note(
                job_order_id,
                "approval_lost",
                f"approval {approval_id} could not be followed ({err}); following it again",
            )
            self._refollow[job_order_id] = approval_id
            self._ask_not_before_ns = self._clock.monotonic_ns() + int(RETRY_S * 1e9)
            return
        if isinstance(outcome, _Abandoned):
            await self._quietly(ticket.cancel())
            return
        if not outcome.granted or outcome.lease is None:
            self._not_started(
                job_order_id, resume, f"not approved ({approval_id}): {outcome.reason or 'no'}"
            )
            return
        if not wanted():  # changed (updated, revoked) as the decision arrived
            await self._quietly(outcome.lease.finish())
            return
        await self._start_run(job_order_id, resume, outcome.lease, approval_id)

    async def _ticket_for(self, record: JobRecord, resume: bool) -> tuple[TicketPort | None, str]:
        """A ticket for the job's approval: followed again after a restart, or newly asked."""
        job_order_id = record.job_order_id
        earlier = self._refollow.pop(job_order_id, "")
        if earlier:
            ticket = await self._followed_again(earlier)
            if ticket is not None:
                self._book.note(
                    job_order_id,
                    "approval_followed",
                    f"following approval {earlier} again after the restart",
                )
                return ticket, earlier
        tripped = resume and record.cause is InterruptCause.SAFETY_TRIP
        action = ApprovalAction.RESUME_AFTER_TRIP if tripped else ApprovalAction.RUN_PROGRAM
        requester = (record.resume_by if resume else record.started_by) or JOBS_ACTOR
        request = ApprovalRequest(
            action=action,
            job_order_id=job_order_id,
            program=record.order.program,
            runs=max(1, record.runs_remaining),
            requester=requester,
            via=via_for(requester),
        )
        self._phase = f"job {job_order_id}: asking for approval"
        try:
            asked = await self._bounded(self._approvals.ask(request), ASK_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            self._phase = f"job {job_order_id}: the approval service is unavailable ({err})"
            log.warning("cannot ask for approval of job %s: %s", job_order_id, err)
            self._ask_not_before_ns = self._clock.monotonic_ns() + int(RETRY_S * 1e9)
            return None, ""
        self._counts["approvals_asked"] += 1
        if not asked.accepted or asked.ticket is None:
            self._not_started(
                job_order_id, resume, f"the approval request was refused: {asked.reason}"
            )
            return None, ""
        self._book.note(
            job_order_id,
            "approval_requested",
            f"approval {asked.approval_id} asked ({action.value}: program "
            f"{request.program}, {request.runs} runs) for {requester.person or requester.service}",
            approval_id=asked.approval_id,
        )
        return asked.ticket, asked.approval_id

    async def _followed_again(self, approval_id: str) -> TicketPort | None:
        try:
            ticket = await self._bounded(self._approvals.ticket(approval_id), ASK_TIMEOUT_S)
            if ticket is None:
                return None
            record = await self._bounded(ticket.status(), ASK_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            log.info("approval %s cannot be followed again: %s", approval_id, err)
            return None
        if record.state in {ApprovalState.PENDING, ApprovalState.APPROVED}:
            return ticket
        return None

    def _not_started(self, job_order_id: str, resume: bool, reason: str) -> None:
        if resume:
            self._book.note(job_order_id, "resume_not_approved", reason, resume_by=None)
        else:
            # Not retried by itself: a person or the MES decides whether to start it again.
            self._book.move(job_order_id, CellMove.NOT_STARTED, reason)

    async def _start_run(
        self, job_order_id: str, resume: bool, lease: LeasePort, approval_id: str
    ) -> None:
        record = self._book.live(job_order_id)
        if record is None:
            await self._quietly(lease.finish())
            return
        run = _Run(
            job_order_id=job_order_id,
            program=record.order.program,
            lease=lease,
            approval_id=approval_id,
            base=(record.runs_completed, record.parts_good, record.parts_bad),
        )
        self._active = run
        run.keeper = self._spawn(self._keep_alive(run))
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
        run.sent_version = self._status.version
        async with run.lock:
            result = await self._command(lease.run, RUN_TIMEOUT_S)
        if not still_wanted():
            if result.accepted:  # it started while a caller was ending it: end it again
                await self._stop_cell(JOBS_ACTOR, f"job {job_order_id} ended as its run started")
            return
        if not result.accepted:
            self._not_started(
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

    async def _watch(self, run: _Run) -> None:
        """One look at a running (or held) job: trip, count, done, lease, program; then wait."""
        job_order_id = run.job_order_id
        safety = self._safety.latest
        if not safety.ok:
            run.void = True  # the approval service kills the lease itself; send nothing more
            self._counts["safety_trips"] += 1
            reasons = ", ".join(reason.text for reason in safety.reasons) or "safety not ok"
            self._book.move(
                job_order_id,
                CellMove.SUSPENDED,
                f"safety trip: {reasons}; resuming needs a fresh approval",
                cause=InterruptCause.SAFETY_TRIP,
            )
            return
        self._count(run)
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
                await self._sleep_until_wake(END_GRACE_S - waited_s)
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
        if record.state is JobState.RUNNING and run.counting and status.link_up:
            if status.program_running or status.held or status.program_paused:
                run.stopped_since_ns = None
            else:
                if run.stopped_since_ns is None:
                    run.stopped_since_ns = now
                waited_s = (now - run.stopped_since_ns) / 1e9
                if waited_s < END_GRACE_S:
                    await self._sleep_until_wake(END_GRACE_S - waited_s)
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
        await self._sleep_until_wake()

    def _count(self, run: _Run) -> None:
        """Runs and parts of this program run, from the PLC counters that START resets."""
        if run.sent_version is None or self._status.version <= run.sent_version:
            return  # nothing read since the run was started can be trusted yet
        status = self._status.latest
        if not status.link_up:
            return  # an unknown reading (zeros) is not a counter reset
        raw = (status.cycle_count, status.parts_good, status.parts_bad)
        if not run.counting:
            # The first reading that shows the program under way belongs to this run; earlier
            # ones may still show the counters of the run before it.
            if not (status.program_running or status.held or status.program_paused):
                return
            run.counting = True
            run.counted = list(raw)
        else:
            for index in range(3):
                delta = (raw[index] - run.raw[index]) & _U16  # the counters are 16-bit
                if delta < _RESET_DELTA:
                    run.counted[index] += delta
        run.raw = raw
        totals = tuple(b + c for b, c in zip(run.base, run.counted, strict=True))
        record = self._book.live(run.job_order_id)
        if record is not None and totals != (
            record.runs_completed,
            record.parts_good,
            record.parts_bad,
        ):
            self._book.record_counts(run.job_order_id, *totals)

    async def _keep_alive(self, run: _Run) -> None:
        last_answer_ns = self._clock.monotonic_ns()
        while run.usable:
            await self._clock.sleep(KEEP_ALIVE_PERIOD_S)
            if not run.usable:
                return
            alive: bool | None
            try:
                alive = await self._bounded(run.lease.keep_alive(), 2 * KEEP_ALIVE_PERIOD_S)
            except TimeoutError:
                alive = None
                self._counts["keep_alive_misses"] += 1
            except CapabilityError as err:
                self._lease_dead(run, f"the lease could not be reached: {err}")
                return
            now = self._clock.monotonic_ns()
            if alive:
                last_answer_ns = now
            elif alive is False:
                self._lease_dead(run, await self._lease_end_reason(run))
                return
            elif (now - last_answer_ns) / 1e9 >= KEEP_ALIVE_SILENCE_S:
                self._lease_dead(run, f"no answer to keep-alive for {KEEP_ALIVE_SILENCE_S:g} s")
                return

    async def _lease_end_reason(self, run: _Run) -> str:
        try:
            state = await self._bounded(run.lease.state(), COMMAND_TIMEOUT_S)
        except (CapabilityError, TimeoutError):
            return "the approval service ended it"
        return state.reason or "the approval service ended it"

    async def _lease_alive(self, run: _Run) -> bool:
        try:
            state = await self._bounded(run.lease.state(), COMMAND_TIMEOUT_S)
        except (CapabilityError, TimeoutError):
            return False
        return state.alive

    def _lease_dead(self, run: _Run, reason: str) -> None:
        if not run.dead_reason:
            run.dead_reason = reason
            run.dead_at_ns = self._clock.monotonic_ns()
            self._last_lease_end = reason
            log.info("cycle lease of job %s ended: %s", run.job_order_id, reason)
        self._wake.set()

    async def _release(self) -> None:
        """End the current run: finish its lease unless it is void or dead."""
        run, self._active = self._active, None
        if run is None:
            return
        usable = run.usable
        run.released = True
        if run.keeper is not None:
            run.keeper.cancel()
        if run.dead_reason:
            self._last_lease_end = run.dead_reason
        if not usable:
            return
        async with run.lock:
            result = await self._command(run.lease.finish, COMMAND_TIMEOUT_S)
        if not result.accepted:
            log.warning("lease of job %s not finished: %s", run.job_order_id, describe(result))
            await self._stop_cell(JOBS_ACTOR, f"job {run.job_order_id}: lease not finished")

    # -- the cell's Stop, and small helpers ----------------------------------------------------

    async def _stop_cell(self, actor: Actor, reason: str) -> str:
        """Send the cell's Stop now; wait at most STOP_WAIT_S to hear how it went."""
        self._counts["stops_sent"] += 1
        sending = self._spawn(self._send_stop(actor, reason))
        timer = asyncio.ensure_future(self._clock.sleep(STOP_WAIT_S))
        try:
            await asyncio.wait({sending, timer}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if not sending.done():
            return f"sent, no answer within {STOP_WAIT_S:g} s"
        return sending.result()

    async def _send_stop(self, actor: Actor, reason: str) -> str:
        try:
            result = await self._stop.stop(actor, reason[:200])
        except CapabilityError as err:
            log.error("cell stop not delivered (%s): %s", reason, err)
            return f"not delivered: {err}"
        except Exception as err:  # a stop task must never take the sequencer down with it
            log.exception("cell stop failed (%s)", reason)
            return f"failed: {err}"
        if not result.accepted:
            log.error("cell stop refused (%s): %s", reason, describe(result))
        return describe(result)

    async def _command(
        self, call: Callable[[], Awaitable[CommandResult]], timeout_s: float
    ) -> CommandResult:
        """A lease command; a broken capability or no answer reads as a refusal."""
        try:
            return await self._bounded(call(), timeout_s)
        except TimeoutError:
            return CommandResult(CommandOutcome.ACK_TIMEOUT, f"no answer within {timeout_s:g} s")
        except CapabilityError as err:
            return CommandResult(CommandOutcome.LINK_DOWN, f"the lease could not be reached: {err}")

    async def _quietly(self, call: Awaitable[object]) -> None:
        try:
            await self._bounded(call, COMMAND_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            log.info("ignored: %s", err)

    async def _bounded(self, call: Awaitable[T], seconds: float) -> T:
        """Await `call`, giving up with TimeoutError after `seconds` on the injected clock."""
        task = asyncio.ensure_future(call)
        timer = asyncio.ensure_future(self._clock.sleep(seconds))
        try:
            await asyncio.wait({task, timer}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if not task.done():
            task.cancel()
            raise TimeoutError(f"no answer within {seconds:g} s")
        return task.result()

    async def _while(self, wanted: Callable[[], bool], call: Awaitable[T]) -> T | _Abandoned:
        """Await `call` for as long as `wanted()` holds; re-checked on every change."""
        task = asyncio.ensure_future(call)
        try:
            while True:
                self._wake.clear()
                if task.done():
                    return task.result()
                if not wanted():
                    return _ABANDONED
                waiter = asyncio.ensure_future(self._wake.wait())
                try:
                    await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
        finally:
            if not task.done():
                task.cancel()

    async def _sleep_until_wake(self, timeout_s: float | None = None) -> None:
        """Wait for any change (job, safety, status, lease), or for `timeout_s`."""
        if self._wake.is_set():
            return
        waits: list[asyncio.Future[Any]] = [asyncio.ensure_future(self._wake.wait())]
        if timeout_s is not None:
            waits.append(asyncio.ensure_future(self._clock.sleep(max(0.0, timeout_s))))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for waiting in waits:
                waiting.cancel()

    async def _pump_audit(self) -> None:
        """Send the book's ledger entries in order; a failing ledger is retried, not skipped."""
        failing = False
        async for draft in self._book.audit_drafts():
            self._audit_idle.clear()
            delay_s = 1.0
            while True:
                try:
                    await self._audit(draft)
                except asyncio.CancelledError:
                    self._book.requeue_audit(draft)
                    raise
                except Exception as err:
                    if not failing:
                        log.warning("the ledger does not take job entries (%s); retrying", err)
                        failing = True
                    await self._clock.sleep(delay_s)
                    delay_s = min(delay_s * 2, 30.0)
                    continue
                if failing:
                    log.info("the ledger takes job entries again")
                    failing = False
                break
            if not self._book.audit_backlog:
                self._audit_idle.set()
