"""The job book's ledger entries: one for every change and refusal, queued until they are sent.

The audit pump (`jobs._audit_pump`) takes them from here in order; one the ledger did not take
goes back to the front. While the ledger is away at most AUDIT_BACKLOG of them wait; beyond that
the oldest are dropped, counted and logged, so that job control never waits for the ledger.
"""

from __future__ import annotations

import asyncio
import collections
import logging
from collections.abc import AsyncIterator

from cell import Actor, AuditEntryDraft, Feed, SafetySnapshot
from cell._jobtypes import JobOrder, Transition, TransitionResult
from jobs._machine import CellMove, Move
from jobs._model import JobRecord

log = logging.getLogger(__name__)

AUDIT_BACKLOG = 10_000  # ledger entries held while the ledger is slow or away


def _snake(name: str) -> str:
    return "".join(f"_{c.lower()}" if c.isupper() else c for c in name).lstrip("_")


def audit_action(transition: Transition | CellMove | str) -> str:
    """The ledger action of a transition: `job.store_and_start`, `job.suspended`, ..."""
    if isinstance(transition, Transition):
        return f"job.{_snake(transition.value)}"
    if isinstance(transition, CellMove):
        return f"job.{transition.value}"
    return f"job.{transition}"


class LedgerDrafts:
    """The ledger entries of one job book, in order, each with the cell's safety state then."""

    def __init__(self, safety: Feed[SafetySnapshot] | None) -> None:
        self._safety = safety
        self._audit: collections.deque[AuditEntryDraft] = collections.deque()
        self._audit_ready = asyncio.Event()
        self._audit_dropped = 0

    async def drafts(self) -> AsyncIterator[AuditEntryDraft]:
        """The ledger entries of every change and refusal, in order, forever."""
        while True:
            while not self._audit:
                self._audit_ready.clear()
                await self._audit_ready.wait()
            yield self._audit.popleft()

    def requeue(self, draft: AuditEntryDraft) -> None:
        """Put back an entry the ledger did not take, to be sent first."""
        self._audit.appendleft(draft)
        self._audit_ready.set()

    @property
    def backlog(self) -> int:
        """Ledger entries not yet handed to the ledger."""
        return len(self._audit)

    @property
    def dropped(self) -> int:
        """Ledger entries dropped because the backlog was full."""
        return self._audit_dropped

    def changed(
        self, record: JobRecord, action: str, actor: Actor, reason: str, move: Move
    ) -> None:
        """The entry of a change the book made (`record` as it is after it)."""
        parameters: dict[str, object] = {
            "job_order_id": record.job_order_id,
            "program": record.order.program,
            "runs_planned": record.order.runs_planned,
            "state": record.state.value,
            "substate": record.substate.value,
            "reason": reason,
            "via": actor.service,
            "terminal": actor.terminal,
            "runs_completed": record.runs_completed,
        }
        if move.number is not None:
            parameters["isa95_transition"] = move.number
        if record.removed:
            parameters["removed"] = True
        self._queue_audit(action, "ok", actor, parameters, record.approval_id)

    def refused(
        self,
        actor: Actor,
        transition: Transition,
        order: JobOrder,
        result: TransitionResult,
        record: JobRecord | None = None,
    ) -> TransitionResult:
        """The entry of a refused transition of an order; returns the refusal."""
        parameters: dict[str, object] = {
            "job_order_id": order.job_order_id,
            "program": order.program,
            "refusal": result.refusal.value,
            "detail": result.detail,
            "field": result.field_name,
            "via": actor.service,
        }
        if record is not None:
            parameters["state"] = record.state.value
            parameters["substate"] = record.substate.value
        self._queue_audit(
            audit_action(transition), f"refused: {result.refusal.value}", actor, parameters, ""
        )
        return result

    def refused_id(
        self, actor: Actor, transition: Transition, job_order_id: str, result: TransitionResult
    ) -> TransitionResult:
        """The entry of a refused transition known only by its job order id; returns it."""
        parameters: dict[str, object] = {
            "job_order_id": job_order_id[:200],
            "refusal": result.refusal.value,
            "detail": result.detail,
            "field": result.field_name,
            "via": actor.service,
        }
        self._queue_audit(
            audit_action(transition), f"refused: {result.refusal.value}", actor, parameters, ""
        )
        return result

    def _queue_audit(
        self,
        action: str,
        result: str,
        actor: Actor,
        parameters: dict[str, object],
        approval_id: str,
    ) -> None:
        safety = self._safety.latest if self._safety is not None else None
        draft = AuditEntryDraft(
            action=action,
            result=result,
            person=actor.person,
            parameters=parameters,
            cell_mode=safety.mode.value if safety is not None else "",
            safety_revision=safety.revision if safety is not None else 0,
            approval_id=approval_id,
        )
        if len(self._audit) >= AUDIT_BACKLOG:
            # Job control must not stop because the ledger is away; the loss is counted and
            # logged, and the gateway still records every command that reached the PLC.
            self._audit.popleft()
            self._audit_dropped += 1
            if self._audit_dropped == 1 or self._audit_dropped % 1000 == 0:
                log.error("ledger backlog full: %d job entries dropped", self._audit_dropped)
        self._audit.append(draft)
        self._audit_ready.set()
