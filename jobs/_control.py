"""JobOrderControl: what the JobOrders and JobResults capabilities do, as a plain class.

It checks who asks and what they ask for, then hands the change to the job book (store, update,
start, revoke, cancel, clear) or to the sequencer (pause, resume, stop, abort: the ones that
touch a running cycle). Every refusal is a value naming the field or the state, and every
request, done or refused, reaches the ledger.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterable

from cell import Actor, Clock, ProgramSpec
from cell._drivetypes import DriveAction
from cell._jobtypes import JobOrder, JobStatus, Refusal, Transition, TransitionResult
from jobs._book import JobBook
from jobs._driveasks import DriveActionAsker
from jobs._faultreset import FaultResetAsker
from jobs._model import known_programs, validate_actor, validate_order, validate_reason
from jobs._sequencer import Sequencer

_SUBMIT_ONLY = {Transition.STORE, Transition.STORE_AND_START}
_NO_FAULT_RESETS = TransitionResult(
    Refusal.UNABLE_TO_ACCEPT, "this jobs service was built without fault resets"
)

_NO_DRIVE_ACTIONS = TransitionResult(
    Refusal.UNABLE_TO_ACCEPT, "this jobs service was built without drive commands"
)


class JobOrderControl:
    """The job order receiver and job response provider of the cell (ISA-95 Job Control)."""

    def __init__(
        self,
        book: JobBook,
        sequencer: Sequencer,
        programs: Iterable[ProgramSpec],
        clock: Clock,
        fault_resets: FaultResetAsker | None = None,
        drive_actions: DriveActionAsker | None = None,
        submit_delay_s: float = 0.0,
    ) -> None:
        self._book = book
        # A test hook (`[sim] jobs_submit_delay_s`, the simulator only): a slow jobs service.
        self._submit_delay_s = submit_delay_s
        self._sequencer = sequencer
        self._fault_resets = fault_resets
        self._drive_actions = drive_actions
        # The cell's programs from its settings, number to name; a refusal names them.
        self._programs = {spec.number: spec.name for spec in programs}
        self._clock = clock

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store (start=False) or StoreAndStart (start=True) a job order."""
        transition = Transition.STORE_AND_START if start else Transition.STORE
        if self._submit_delay_s > 0:
            await self._clock.sleep(self._submit_delay_s)
        problem = self._request_problem(actor, order)
        if not problem.ok:
            return self._book.record_refusal(actor, transition, _id_of(order), problem)
        return self._book.store_new(order, actor, start)

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Replace a job order that has not started, found by its id."""
        problem = self._request_problem(actor, order)
        if not problem.ok:
            return self._book.record_refusal(actor, Transition.UPDATE, _id_of(order), problem)
        return self._book.update_order(order, actor)

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str = ""
    ) -> TransitionResult:
        """Start, RevokeStart, Pause, Resume, Stop, Abort, Cancel or Clear a job order."""
        problem = validate_actor(actor)
        if problem.ok:
            problem = validate_reason(reason)
        if problem.ok and transition in _SUBMIT_ONLY | {Transition.UPDATE}:
            method = "update" if transition is Transition.UPDATE else "submit"
            problem = TransitionResult(
                Refusal.INVALID_REQUEST,
                f"{transition.value} carries a job order: use {method}, not control",
                "transition",
            )
        if not problem.ok:
            return self._book.record_refusal(actor, transition, str(job_order_id), problem)
        if transition is Transition.START:
            record = self._book.live(job_order_id)
            if record is not None and record.order.program not in self._programs:
                # The cell's programs come from its settings, which may have changed since.
                problem = TransitionResult(
                    Refusal.INVALID_REQUEST,
                    f"program {record.order.program} is no longer one of the cell's programs "
                    f"({known_programs(self._programs)})",
                    "program",
                )
                return self._book.record_refusal(actor, transition, job_order_id, problem)
        if transition is Transition.PAUSE:
            return await self._sequencer.calls.pause(job_order_id, actor, reason)
        if transition is Transition.RESUME:
            return await self._sequencer.calls.resume(job_order_id, actor, reason)
        if transition is Transition.STOP:
            return await self._sequencer.calls.stop(job_order_id, actor, reason)
        if transition is Transition.ABORT:
            return await self._sequencer.calls.abort(job_order_id, actor, reason)
        return self._book.apply(job_order_id, transition, actor, reason)

    def jobs(self) -> list[JobStatus]:
        """The job order list, in the order the jobs were stored."""
        return [record.status() for record in self._book.live_records()]

    def job(self, job_order_id: str) -> JobStatus | None:
        """One job of the list, or None when the list has none by that id."""
        record = self._book.live(job_order_id)
        return record.status() if record is not None else None

    def follow(self) -> AsyncIterator[JobStatus]:
        """Every later change, in order."""
        return self._book.follow()

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Ask for a robot fault reset behind approval; the result and the approval id."""
        problem = validate_actor(actor)
        if not problem.ok or self._fault_resets is None:
            return problem if not problem.ok else _NO_FAULT_RESETS, ""
        return await self._fault_resets.ask(actor)

    async def request_drive_action(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """Ask for a drive command behind approval; the result and the approval id."""
        problem = validate_actor(actor)
        if not problem.ok or self._drive_actions is None:
            return problem if not problem.ok else _NO_DRIVE_ACTIONS, ""
        return await self._drive_actions.ask(actor, action, drive)

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """The cell was stopped from outside (the console's cell Stop): the job it ran says so."""
        problem = validate_actor(actor)
        if problem.ok:
            problem = validate_reason(reason)
        if not problem.ok:
            return problem
        return await self._sequencer.calls.cell_stopped(actor, reason)

    def results(self, job_order_id: str) -> JobStatus | None:
        """One job's results, cleared ones included; None for an id never stored."""
        record = self._book.find(job_order_id)
        return record.status() if record is not None else None

    def ended(self, since_ns: int) -> list[JobStatus]:
        """Jobs that went Ended or Aborted at or after `since_ns`, oldest first."""
        return [record.status() for record in self._book.ended_since(since_ns)]

    def _request_problem(self, actor: Actor, order: JobOrder) -> TransitionResult:
        problem = validate_actor(actor)
        if problem.ok:
            problem = validate_order(order, self._programs, self._clock.wall_ns())
        return problem


def _id_of(order: object) -> str:
    job_order_id = getattr(order, "job_order_id", "")
    return job_order_id if isinstance(job_order_id, str) else ""
