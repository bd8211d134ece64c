"""After a restart of the jobs service: the jobs that were moving when it last stopped are
moving no longer, and the approvals they waited for are followed again."""

from __future__ import annotations

from dataclasses import dataclass, field

from cell._jobtypes import JobState, JobSubstate
from jobs._book import JobBook
from jobs._machine import CellMove
from jobs._model import InterruptCause


@dataclass(frozen=True, slots=True)
class Recovered:
    """What the restart found."""

    moving: list[str] = field(default_factory=list)  # jobs that could move: the cell is stopped
    refollow: dict[str, str] = field(default_factory=dict)  # job id -> approval id to follow


def recover(book: JobBook) -> Recovered:
    """Suspend the jobs that ran, requeue the one whose run was starting; note pending asks."""
    found = Recovered()
    for record in book.live_records():
        job_order_id = record.job_order_id
        if record.state is JobState.RUNNING or record.substate is JobSubstate.HELD:
            book.move(
                job_order_id,
                CellMove.SUSPENDED,
                "the jobs service restarted; its cycle lease is gone and resuming needs a "
                "fresh approval",
                cause=InterruptCause.RESTART,
            )
            found.moving.append(job_order_id)
        elif record.substate is JobSubstate.READY:
            # AllowedToStart has no arrow to Interrupted: the job never went Running here,
            # so it waits again; its approval may have run already, so a new one is asked.
            book.move(
                job_order_id,
                CellMove.REQUEUED,
                "the jobs service restarted before its approved run was confirmed; "
                "approval is asked again",
            )
            found.moving.append(job_order_id)
        elif record.approval_id and (
            record.substate is JobSubstate.WAITING or record.resume_by is not None
        ):
            found.refollow[job_order_id] = record.approval_id
    return found
