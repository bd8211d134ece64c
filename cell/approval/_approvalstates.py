"""The approvals' durable state machine as the service drives it, one decision at a time.

A request waits pending until it is signed or it expires unsigned; an approval then moves approved
-> executing (durably, before any command) -> executed or failed, and never back. Every
transition is recorded in the ledger, and whoever waits on a request is told when it changes.
"""

from __future__ import annotations

import asyncio
import time

from cell._approvaltypes import ApprovalRecord, ApprovalState
from cell._clock import Clock
from cell.approval._approvalaudit import ApprovalAudit
from cell.approval._store import ApprovalStore

_EXPIRY_RECHECK_S = 60.0  # a wall-clock jump cannot keep a request alive longer than this


def clock_text(wall_ns: int) -> str:
    """A wall-clock time as the desk shows it (local time, to the second)."""
    return time.strftime("%H:%M:%S", time.localtime(wall_ns / 1e9))


class ApprovalStates:
    """The approvals' states: moved under one lock, recorded, and announced to their waiters."""

    def __init__(self, store: ApprovalStore, clock: Clock, audit: ApprovalAudit) -> None:
        self._store = store
        self._clock = clock
        self._audit = audit
        # Decisions are check, ledger, store: one at a time, so two signers cannot both win.
        self.lock = asyncio.Lock()
        self._changed = asyncio.Condition()
        self._new_request = asyncio.Event()
        self.counts = {"asked": 0, "refused": 0, "approved": 0, "rejected": 0, "expired": 0}

    async def notify(self) -> None:
        """Wake whoever waits on a request: one has changed."""
        async with self._changed:
            self._changed.notify_all()

    def new_request(self) -> None:
        """A request was stored: the expiry loop looks at the next expiry again."""
        self._new_request.set()

    async def wait_decided(self, approval_id: str) -> None:
        """Wait until a request is decided (or there is none by that id)."""
        async with self._changed:
            await self._changed.wait_for(lambda: self._decided(approval_id))

    def _decided(self, approval_id: str) -> bool:
        record = self._store.get(approval_id)
        return record is None or record.state.decided

    # -- the state machine, as leases drive it -----------------------------------------------

    async def begin_execution(self, approval_id: str) -> str:
        """Approved -> executing, durably, before the first command; "" or why not."""
        async with self.lock:
            moved = self._store.transition(
                approval_id, [ApprovalState.APPROVED], ApprovalState.EXECUTING
            )
            if moved is None:
                current = self._store.get(approval_id)
                state = current.state.value if current else "unknown"
                return f"the approval is {state}, not approved"
        await self.notify()
        return ""

    async def end_execution(
        self, approval_id: str, *, started: bool, succeeded: bool, cancelled: bool, reason: str
    ) -> None:
        """Settle an approval when its lease ends: executed, failed or cancelled."""
        if started:
            source, target = (
                ApprovalState.EXECUTING,
                (ApprovalState.EXECUTED if succeeded else ApprovalState.FAILED),
            )
        else:
            source = ApprovalState.APPROVED
            target = ApprovalState.CANCELLED if cancelled else ApprovalState.FAILED
        async with self.lock:
            settled = self._store.transition(approval_id, [source], target, reason=reason)
            if settled is not None:
                await self._audit.entry_quietly(
                    f"approval.{target.value}",
                    target.value,
                    settled,
                    settled.request,
                    person=settled.decided_by,
                    extra={"reason": reason},
                )
        await self.notify()

    # -- expiry ----------------------------------------------------------------------------

    async def expire(self, record: ApprovalRecord) -> ApprovalRecord | None:
        """Expire a request that is still pending; the expired record, or None when it was not."""
        expired = self._store.transition(
            record.approval_id,
            [ApprovalState.PENDING],
            ApprovalState.EXPIRED,
            reason=f"not signed before {clock_text(record.expires_at_ns)}",
        )
        if expired is not None:
            self.counts["expired"] += 1
            await self._audit.entry_quietly("approval.expired", "expired", expired, expired.request)
            await self.notify()
        return expired

    async def expire_due(self) -> int:
        """Expire every pending request whose time is up; how many."""
        now_ns = self._clock.wall_ns()
        count = 0
        async with self.lock:
            for record in self._store.in_states([ApprovalState.PENDING]):
                if now_ns >= record.expires_at_ns and await self.expire(record) is not None:
                    count += 1
        return count

    async def expire_forever(self) -> None:
        """Expire requests as their time comes, until cancelled; a new request wakes it early."""
        while True:
            await self.expire_due()
            next_ns = self._store.next_expiry_ns()
            delay_s = _EXPIRY_RECHECK_S
            if next_ns is not None:
                delay_s = min(delay_s, max(0.0, (next_ns - self._clock.wall_ns()) / 1e9))
            self._new_request.clear()
            sleeper = asyncio.ensure_future(self._clock.sleep(delay_s))
            poked = asyncio.ensure_future(self._new_request.wait())
            try:
                await asyncio.wait([sleeper, poked], return_when="FIRST_COMPLETED")
            finally:
                sleeper.cancel()
                poked.cancel()
