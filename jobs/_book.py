"""The job book: the job orders the cell holds, and the one place their state changes.

Every change goes through the state table (`_machine`), is written to the store in one
transaction before anything else sees it, then reaches the followers (JobOrders subscribers, the
sequencer; `_book_followers`) and the ledger queue (`_book_ledger`). Changes are synchronous, so
within the event loop each one is atomic: a caller that awaits nothing between reading a job and
changing it cannot interleave with another change.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace

from cell import Actor, AuditEntryDraft, Clock, Feed, SafetySnapshot
from cell._jobtypes import (
    JOB_ORDER_LIMITS,
    JobOrder,
    JobOrderLimits,
    JobResult,
    JobStatus,
    JobSubstate,
    Refusal,
    StateChange,
    Transition,
    TransitionResult,
)
from jobs._book_followers import Followers
from jobs._book_ledger import LedgerDrafts, audit_action
from jobs._counting import CounterMark, RunCounters
from jobs._machine import ENTRY, CellMove, Move, plan, plan_cell_move
from jobs._model import DONE, JOBS_ACTOR, InterruptCause, JobRecord
from jobs._store import JobStore
from jobs._store_schema import JobStoreError

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class BookStatistics:
    """Diagnostics of the job book."""

    live_jobs: dict[str, int]
    followers: int
    audit_backlog: int
    audit_dropped: int


class JobBook:
    """The job orders the cell holds; every change is validated, durable, followed and audited."""

    def __init__(
        self,
        store: JobStore,
        clock: Clock,
        *,
        safety: Feed[SafetySnapshot] | None = None,
        limits: JobOrderLimits = JOB_ORDER_LIMITS,
    ) -> None:
        self._store = store
        self._clock = clock
        self._limits = limits
        self._live: dict[str, JobRecord] = {r.job_order_id: r for r in store.load_live()}
        self._listeners: list[Callable[[], None]] = []
        self._followers = Followers()
        self._ledger = LedgerDrafts(safety)

    # -- reading ------------------------------------------------------------------------------

    def live(self, job_order_id: str) -> JobRecord | None:
        """The job on the list with this id, or None when there is none."""
        return self._live.get(job_order_id)

    def live_records(self) -> list[JobRecord]:
        """Every job on the list, in store order."""
        return sorted(self._live.values(), key=lambda r: r.seq)

    def find(self, job_order_id: str) -> JobRecord | None:
        """The job with this id on the list, else the last one removed, else None."""
        return self._live.get(job_order_id) or self._store.removed(job_order_id)

    def ended_since(self, since_ns: int) -> list[JobRecord]:
        """Jobs that ended or were aborted at or after `since_ns`, removed ones included."""
        return self._store.ended_since(since_ns)

    def add_listener(self, listener: Callable[[], None]) -> None:
        """Call `listener` (synchronously, without arguments) after every change."""
        self._listeners.append(listener)

    def follow(self) -> AsyncIterator[JobStatus]:
        """Every later change in order; raises FollowerTooSlow when the follower lags too far."""
        return self._followers.follow()

    def audit_drafts(self) -> AsyncIterator[AuditEntryDraft]:
        """The ledger entries of every change and refusal, in order, forever."""
        return self._ledger.drafts()

    def requeue_audit(self, draft: AuditEntryDraft) -> None:
        """Put back an entry the ledger did not take, to be sent first."""
        self._ledger.requeue(draft)

    @property
    def audit_backlog(self) -> int:
        """Ledger entries not yet handed to the ledger."""
        return self._ledger.backlog

    def statistics(self) -> BookStatistics:
        """Counts for the console and /metrics."""
        by_state: dict[str, int] = {}
        for record in self._live.values():
            by_state[record.state.value] = by_state.get(record.state.value, 0) + 1
        return BookStatistics(
            live_jobs=by_state,
            followers=len(self._followers),
            audit_backlog=self._ledger.backlog,
            audit_dropped=self._ledger.dropped,
        )

    # -- the changes callers ask for ------------------------------------------------------------

    def store_new(
        self, order: JobOrder, actor: Actor, start: bool, reason: str = ""
    ) -> TransitionResult:
        """Store (start=False) or StoreAndStart (start=True) a validated job order."""
        transition = Transition.STORE_AND_START if start else Transition.STORE
        job_order_id = order.job_order_id
        # ISA-95 ReturnStatus has no "duplicate" bit; "Unable to accept Job Order" is the one
        # that says this order cannot be taken, while "Invalid request" is for malformed ones.
        if job_order_id in self._live:
            existing = self._live[job_order_id]
            return self._ledger.refused(
                actor,
                transition,
                order,
                TransitionResult(
                    Refusal.UNABLE_TO_ACCEPT,
                    f"a job order {job_order_id!r} already exists (it is {existing.state.value})",
                    "job_order_id",
                ),
            )
        if self._store.has_results(job_order_id):
            return self._ledger.refused(
                actor,
                transition,
                order,
                TransitionResult(
                    Refusal.UNABLE_TO_ACCEPT,
                    f"job order id {job_order_id!r} was used by a job that has results; "
                    "ids of jobs that ran are not reused",
                    "job_order_id",
                ),
            )
        if len(self._live) >= self._limits.job_orders_max:
            return self._ledger.refused(
                actor,
                transition,
                order,
                TransitionResult(
                    Refusal.UNABLE_TO_ACCEPT,
                    f"the job order list is full ({self._limits.job_orders_max} job orders); "
                    "clear ended ones first",
                ),
            )
        move = ENTRY[transition]
        now = self._clock.wall_ns()
        text = reason or ("stored and allowed to start" if start else "stored")
        state = move.state
        substate = move.substate_after(JobSubstate.NONE)
        change = StateChange(now, state, substate, text, actor)
        record = JobRecord(
            seq=0,
            order=order,
            state=state,
            substate=substate,
            stored_at_ns=now,
            started_by=actor if start else None,
            history=(change,),
        )
        try:
            record = self._store.insert(record)
        except JobStoreError as err:
            return self._ledger.refused(
                actor, transition, order, TransitionResult(Refusal.UNABLE_TO_ACCEPT, str(err))
            )
        self._live[job_order_id] = record
        self._announce(record, audit_action(transition), actor, text, move)
        return TransitionResult(Refusal.NONE, f"job order {job_order_id!r} {text}")

    def update_order(self, order: JobOrder, actor: Actor, reason: str = "") -> TransitionResult:
        """Replace a job order that has not started (ISA-95 transitions 1 and 4)."""
        job_order_id = order.job_order_id
        record = self._live.get(job_order_id)
        if record is None:
            return self._ledger.refused(
                actor, Transition.UPDATE, order, _unknown(job_order_id), record=None
            )
        planned = plan(job_order_id, record.state, Transition.UPDATE)
        if isinstance(planned, TransitionResult):
            return self._ledger.refused(actor, Transition.UPDATE, order, planned, record)
        if record.substate is JobSubstate.READY:
            # Approved and starting right now: the approval covered the order as it was.
            return self._ledger.refused(
                actor,
                Transition.UPDATE,
                order,
                TransitionResult(
                    Refusal.INVALID_STATE,
                    f"job order {job_order_id!r} is AllowedToStart/Ready: its approved run is "
                    "starting; RevokeStart or Abort it first",
                ),
                record,
            )
        return self._change(
            record,
            planned,
            Transition.UPDATE,
            actor,
            reason or "updated",
            order=order,
        )

    def apply(
        self, job_order_id: str, transition: Transition, actor: Actor, reason: str = ""
    ) -> TransitionResult:
        """Carry out Start, RevokeStart, Pause, Resume, Stop, Abort, Cancel or Clear."""
        record = self._live.get(job_order_id)
        if record is None:
            return self._ledger.refused_id(actor, transition, job_order_id, _unknown(job_order_id))
        planned = plan(job_order_id, record.state, transition)
        if isinstance(planned, TransitionResult):
            return self._ledger.refused(actor, transition, record.order, planned, record)
        now = self._clock.wall_ns()
        fields: dict[str, object] = {}
        if transition is Transition.START:
            fields["started_by"] = actor
        elif transition is Transition.STOP:
            done = record.runs_completed >= record.order.runs_planned
            fields["result"] = JobResult.SUCCESSFUL if done else JobResult.UNSUCCESSFUL
            fields["ended_at_ns"] = now
            fields["resume_by"] = None
        elif transition is Transition.ABORT:
            fields["result"] = JobResult.UNSUCCESSFUL
            fields["ended_at_ns"] = now
            fields["resume_by"] = None
        elif transition is Transition.PAUSE:
            fields["cause"] = InterruptCause.HELD
        elif transition is Transition.RESUME:
            fields["resume_by"] = None
            fields["cause"] = InterruptCause.NONE
        if planned.removes:
            fields["removed_at_ns"] = now
        return self._change(
            record, planned, transition, actor, reason or _default_reason(transition), **fields
        )

    def check(self, job_order_id: str, transition: Transition) -> TransitionResult:
        """Whether `transition` is allowed for the job now, without changing anything."""
        record = self._live.get(job_order_id)
        if record is None:
            return _unknown(job_order_id)
        planned = plan(job_order_id, record.state, transition)
        return planned if isinstance(planned, TransitionResult) else DONE

    def record_refusal(
        self, actor: Actor, transition: Transition, job_order_id: str, result: TransitionResult
    ) -> TransitionResult:
        """Put a refusal decided elsewhere (validation) into the ledger; returns it."""
        record = self._live.get(job_order_id)
        if record is not None:
            return self._ledger.refused(actor, transition, record.order, result, record)
        return self._ledger.refused_id(actor, transition, job_order_id, result)

    # -- the cell's own moves -------------------------------------------------------------------

    def move(
        self,
        job_order_id: str,
        cell_move: CellMove,
        reason: str,
        actor: Actor = JOBS_ACTOR,
        **fields: object,
    ) -> TransitionResult:
        """Make one of the cell's own moves; refused when the job is not where it can make it."""
        record = self._live.get(job_order_id)
        if record is None:
            return _unknown(job_order_id)
        planned = plan_cell_move(record.state, cell_move)
        if planned is None:
            return TransitionResult(
                Refusal.INVALID_STATE,
                f"job order {job_order_id!r} is {record.state.value}; the cell cannot make the "
                f"move {cell_move.value!r} from there",
            )
        now = self._clock.wall_ns()
        if cell_move in {CellMove.RUNNING, CellMove.RESUMED} and not record.started_at_ns:
            fields.setdefault("started_at_ns", now)
        if cell_move is CellMove.COMPLETED:
            fields.setdefault("result", JobResult.SUCCESSFUL)
            fields.setdefault("ended_at_ns", now)
        return self._change(record, planned, cell_move, actor, reason, **fields)

    def note(
        self,
        job_order_id: str,
        action: str,
        reason: str,
        actor: Actor = JOBS_ACTOR,
        **fields: object,
    ) -> TransitionResult:
        """A history entry without a state change (an approval asked, a resume requested)."""
        record = self._live.get(job_order_id)
        if record is None:
            return _unknown(job_order_id)
        same = Move(record.state, None, None)
        return self._change(record, same, action, actor, reason, **fields)

    def counter_marks(self) -> list[tuple[int, str, CounterMark]]:
        """The counter marks of open program runs (job row, job order id, mark), oldest first."""
        return self._store.counter_marks()

    def record_counts(
        self, job_seq: int, job_order_id: str, added: RunCounters, mark: CounterMark | None
    ) -> None:
        """Add what the PLC counted to the job's runs and parts and keep its counter mark, in
        one transaction; no history entry (counts are not a change of state). A job that was
        cleared meanwhile is counted too: its results are still read."""
        live = self._live.get(job_order_id)
        record = live if live is not None and live.seq == job_seq else None
        if record is None:
            record = self._store.by_seq(job_seq)
            if record is None:
                raise JobStoreError(f"job row {job_seq} ({job_order_id!r}) is missing")
        after = replace(
            record,
            runs_completed=record.runs_completed + added.cycles,
            parts_good=record.parts_good + added.good,
            parts_bad=record.parts_bad + added.bad,
        )
        self._store.save_counts(after, mark)
        if after.removed:
            return
        self._live[job_order_id] = after
        if added:
            self._publish(after)

    # -- internals ----------------------------------------------------------------------------

    def _change(
        self,
        record: JobRecord,
        move: Move,
        what: Transition | CellMove | str,
        actor: Actor,
        reason: str,
        **fields: object,
    ) -> TransitionResult:
        now = self._clock.wall_ns()
        state = move.state
        substate = move.substate_after(record.substate)
        change = StateChange(now, state, substate, reason, actor)
        after = replace(
            record,
            state=state,
            substate=substate,
            history=(*record.history, change),
            **fields,  # type: ignore[arg-type]
        )
        try:
            self._store.save(after, change)
        except JobStoreError as err:
            log.error("job %s: %s", record.job_order_id, err)
            if isinstance(what, Transition):
                return self._ledger.refused(
                    actor, what, record.order, TransitionResult(Refusal.UNABLE_TO_ACCEPT, str(err))
                )
            raise
        if after.removed:
            del self._live[record.job_order_id]
        else:
            self._live[record.job_order_id] = after
        self._announce(after, audit_action(what), actor, reason, move)
        return TransitionResult(Refusal.NONE, f"job order {record.job_order_id!r}: {reason}")

    def _announce(
        self, record: JobRecord, action: str, actor: Actor, reason: str, move: Move
    ) -> None:
        self._ledger.changed(record, action, actor, reason, move)
        self._publish(record)

    def _publish(self, record: JobRecord) -> None:
        status = record.status()
        self._followers.offer(status)
        for listener in list(self._listeners):
            listener()


def _unknown(job_order_id: str) -> TransitionResult:
    return TransitionResult(
        Refusal.UNKNOWN_JOB_ORDER_ID,
        f"there is no job order {job_order_id[:80]!r} in the job order list",
        "job_order_id",
    )


_DEFAULT_REASONS = {
    Transition.START: "allowed to start",
    Transition.REVOKE_START: "start revoked",
    Transition.PAUSE: "paused",
    Transition.RESUME: "resumed",
    Transition.STOP: "stopped",
    Transition.ABORT: "aborted",
    Transition.CANCEL: "cancelled",
    Transition.CLEAR: "cleared",
}


def _default_reason(transition: Transition) -> str:
    return _DEFAULT_REASONS.get(transition, transition.value)
