"""Which job has the cell's attention: the one that occupies it, else the best one allowed to
start now (highest priority, then the earliest stored), within its start window."""

from __future__ import annotations

from cell import Clock
from cell._jobtypes import JobState, JobSubstate
from jobs._book import JobBook
from jobs._machine import CellMove
from jobs._model import JobRecord

WINDOW_RECHECK_S = 60.0  # the wall clock can jump; look at start windows at least this often


def next_job(book: JobBook, clock: Clock) -> JobRecord | None:
    """The job that occupies the cell, else the best one allowed to start now.

    A job whose end time passed before it could start goes back to NotAllowedToStart here.
    """
    records = book.live_records()
    for record in records:
        if record.state in {JobState.RUNNING, JobState.INTERRUPTED} or (
            record.substate is JobSubstate.READY
        ):
            return record
    now = clock.wall_ns()
    candidates = []
    for record in records:
        if record.state is not JobState.ALLOWED_TO_START:
            continue
        order = record.order
        if order.end_time_ns and order.end_time_ns <= now:
            book.move(
                record.job_order_id,
                CellMove.NOT_STARTED,
                "its time window closed before it could start",
            )
            continue
        if order.start_time_ns and order.start_time_ns > now:
            continue
        candidates.append(record)
    return min(candidates, key=lambda r: (-r.order.priority, r.seq), default=None)


def window_wait_s(book: JobBook, clock: Clock) -> float | None:
    """How long until a waiting job's start window opens; None when no job waits for one."""
    now = clock.wall_ns()
    starts = [
        (r.order.start_time_ns - now) / 1e9
        for r in book.live_records()
        if r.state is JobState.ALLOWED_TO_START and r.order.start_time_ns > now
    ]
    return min([*starts, WINDOW_RECHECK_S]) if starts else None


def waiting_behind(book: JobBook, occupant: JobRecord) -> list[JobRecord]:
    """The jobs allowed to start that wait while `occupant`, Interrupted, holds the cell."""
    if occupant.state is not JobState.INTERRUPTED:
        return []
    return [
        record
        for record in book.live_records()
        if record.state is JobState.ALLOWED_TO_START and record.substate is JobSubstate.WAITING
    ]
