"""Asking for approval: a job's start or resume goes to a person, through the approval service.

Nobody is asked while the cell is not safe, or while the drives hold it (they could not
approve). A request asked before a
restart of either service is followed again rather than asked twice, so the desk does not show
it twice; a request the job no longer wants (it was updated, revoked, stopped) is withdrawn.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from cell import CapabilityError, Clock, DriveBoard, Feed, SafetySnapshot
from cell._approvaltypes import ApprovalAction, ApprovalRequest, ApprovalState
from cell._jobtypes import JobState, JobSubstate
from jobs._book import JobBook
from jobs._drivehold import drive_problems
from jobs._machine import CellMove
from jobs._model import JOBS_ACTOR, InterruptCause, JobRecord, via_for
from jobs._ports import ApprovalPort, LeasePort, TicketPort
from jobs._runs import Leases
from jobs._waiting import Abandoned, Waits

log = logging.getLogger(__name__)

ASK_TIMEOUT_S = 5.0  # an ask or a ticket look-up; the approval service answers in ms
RETRY_S = 2.0  # the approval service unreachable: ask again after this long


@dataclass(frozen=True, slots=True)
class Grant:
    """An approved request: the lease it minted."""

    lease: LeasePort
    approval_id: str


class ApprovalAsker:
    """Asks for, or follows again, the approval of a job's start or resume."""

    def __init__(
        self,
        book: JobBook,
        approvals: ApprovalPort,
        safety: Feed[SafetySnapshot],
        clock: Clock,
        waits: Waits,
        leases: Leases,
        set_phase: Callable[[str], None],
        drives: Feed[DriveBoard] | None = None,
    ) -> None:
        self._book = book
        self._approvals = approvals
        self._safety = safety
        self._clock = clock
        self._waits = waits
        self._leases = leases
        self._set_phase = set_phase
        self._drives = drives
        self._told_drives: dict[str, str] = {}  # job id -> the drive problems it was told of
        self._refollow: dict[str, str] = {}  # job id -> approval id asked before a restart
        self._ask_not_before_ns = 0
        self.asked = 0

    def follow_again(self, job_order_id: str, approval_id: str) -> None:
        """The job's request was asked before a restart: follow it rather than ask anew."""
        self._refollow[job_order_id] = approval_id

    async def approved(self, job_order_id: str, *, resume: bool) -> Grant | None:
        """The lease for the job's start (or resume) once a person approved it; None when not
        now (unsafe, the service unreachable, rejected, no longer wanted): the caller looks at
        the job again."""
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
            self._set_phase(f"job {job_order_id}: waiting for safety to be ok")
            await self._waits.until_change()
            return None
        # Nor while the drives hold the cell (the approval service would refuse it): the job is
        # told once why it waits, and asks as soon as the drives are back.
        problems = drive_problems(self._drives.latest) if self._drives is not None else ()
        if problems:
            said = "; ".join(problems)
            self._set_phase(f"job {job_order_id}: waiting for the drives ({said})")
            if self._told_drives.get(job_order_id) != said:
                self._told_drives[job_order_id] = said
                self._book.note(job_order_id, "waiting_for_drives", f"waits: {said}")
            await self._waits.until_change()
            return None
        self._told_drives.pop(job_order_id, None)
        wait_s = (self._ask_not_before_ns - self._clock.monotonic_ns()) / 1e9
        if wait_s > 0:
            await self._waits.until_change(wait_s)
            return None
        if not wanted():
            return None
        ticket, approval_id = await self._ticket_for(record, resume)
        if ticket is None:
            return None
        self._set_phase(f"job {job_order_id}: waiting for approval {approval_id}")
        try:
            outcome = await self._waits.while_wanted(wanted, ticket.lease())
        except CapabilityError as err:
            # The approval service restarted: follow the same request again if it still
            # stands, so the desk does not show it twice; ask anew only if it is gone.
            self._book.note(
                job_order_id,
                "approval_lost",
                f"approval {approval_id} could not be followed ({err}); following it again",
            )
            self._refollow[job_order_id] = approval_id
            self._retry_later()
            return None
        if isinstance(outcome, Abandoned):
            await self._leases.quietly(ticket.cancel())
            return None
        if not outcome.granted or outcome.lease is None:
            self.not_started(
                job_order_id, resume, f"not approved ({approval_id}): {outcome.reason or 'no'}"
            )
            return None
        if not wanted():  # changed (updated, revoked) as the decision arrived
            await self._leases.quietly(outcome.lease.finish())
            return None
        return Grant(outcome.lease, approval_id)

    def not_started(self, job_order_id: str, resume: bool, reason: str) -> None:
        """The start or resume did not happen: a resume waits again, a start goes back."""
        if resume:
            self._book.note(job_order_id, "resume_not_approved", reason, resume_by=None)
        else:
            # Not retried by itself: a person or the MES decides whether to start it again.
            self._book.move(job_order_id, CellMove.NOT_STARTED, reason)

    def _retry_later(self) -> None:
        self._ask_not_before_ns = self._clock.monotonic_ns() + int(RETRY_S * 1e9)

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
        self._set_phase(f"job {job_order_id}: asking for approval")
        try:
            asked = await self._waits.bounded(self._approvals.ask(request), ASK_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            self._set_phase(f"job {job_order_id}: the approval service is unavailable ({err})")
            log.warning("cannot ask for approval of job %s: %s", job_order_id, err)
            self._retry_later()
            return None, ""
        self.asked += 1
        if not asked.accepted or asked.ticket is None:
            self.not_started(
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
            ticket = await self._waits.bounded(self._approvals.ticket(approval_id), ASK_TIMEOUT_S)
            if ticket is None:
                return None
            record = await self._waits.bounded(ticket.status(), ASK_TIMEOUT_S)
        except (CapabilityError, TimeoutError) as err:
            log.info("approval %s cannot be followed again: %s", approval_id, err)
            return None
        if record.state in {ApprovalState.PENDING, ApprovalState.APPROVED}:
            return ticket
        return None
