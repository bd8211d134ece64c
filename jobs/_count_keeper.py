"""The count keeper: applies the counting rule (`jobs._counting`) to the cell's open program run.

The cell has one PLC, so at most one program run is open at a time: the sequencer opens it just
before it sends the run's START, says when the START came back accepted and when nothing more
is wanted of the run, and asks for no approval while a run is open. The keeper follows every
cell status reading and records what it counted with the run's mark in one store transaction;
a write that fails leaves the mark where it was, so the next reading counts the same cycles
again instead of losing them.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from cell import CellStatus, Clock, Feed
from jobs._book import JobBook
from jobs._counting import NOTHING, CounterMark, RunCounters, Tally, count, settle_left_s
from jobs._store import JobStoreError

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CountStatistics:
    """What the count keeper is doing, for the console and /metrics."""

    open_job_order_id: str  # the job whose program run is being counted, "" when none
    open_run_id: str
    started: bool  # the open run's START has shown
    released: bool  # nothing more is wanted of it; it closes when the robot reads stopped
    readings_counted: int
    runs_closed: int
    went_back: int  # counters that went back without a START of the run
    write_failures: int


class CountKeeper:
    """Counts the open program run from the cell status into its job, mark and all."""

    def __init__(
        self,
        book: JobBook,
        status: Feed[CellStatus],
        clock: Clock,
        on_close: Callable[[], None],
    ) -> None:
        self._book = book
        self._status = status
        self._clock = clock
        self._on_close = on_close
        self._tally: Tally | None = None
        self._counts: Counter[str] = Counter()

    # -- what the sequencer tells it ------------------------------------------------------------

    def recover(self) -> None:
        """After a start of the service: count on the run whose mark the store kept, to its end.

        The job that ran it is no longer running (recovery suspends it), so it closes once the
        robot reads stopped.
        """
        marks = self._book.counter_marks()
        if not marks:
            return
        *older, (job_seq, job_order_id, mark) = marks
        for seq, other_id, _ in older:
            # Only one run can be open (each START waits for the last run to close); keeping
            # two would count one PLC run twice. The newest is the one the PLC may still run.
            log.error("job %s had a counter mark next to a newer one; it is dropped", other_id)
            self._write(seq, other_id, NOTHING, None)
        self._tally = Tally(job_order_id, job_seq, mark, released_at_ns=self._clock.monotonic_ns())
        log.info(
            "counting on the program run %s of job %s after a restart", mark.run_id, job_order_id
        )
        self.observe()

    def open(self, job_seq: int, job_order_id: str, run_id: str) -> bool:
        """A program run is about to be STARTed: keep its mark before the START goes out.

        False when the mark could not be stored: the START must then not be sent.
        """
        if self._tally is not None:
            old = self._tally
            log.error(
                "job %s starts a run while run %s of job %s is still counted; that one is closed",
                job_order_id,
                old.mark.run_id,
                old.job_order_id,
            )
            self._write(old.job_seq, old.job_order_id, NOTHING, None)
            self._tally = None
            self._counts["runs_closed"] += 1
        latest = self._status.latest
        before = RunCounters.of(latest) if latest.known else None
        mark = CounterMark(run_id, started=False, counters=before)
        if not self._write(job_seq, job_order_id, NOTHING, mark):
            return False
        self._tally = Tally(job_order_id, job_seq, mark, sent_at_ns=self._clock.monotonic_ns())
        return True

    def confirmed(self, run_id: str) -> None:
        """The run's START came back accepted: any status read from now on is the run's."""
        tally = self._tally
        if tally is not None and tally.mark.run_id == run_id:
            self._tally = dataclasses.replace(tally, confirmed_at_ns=self._clock.monotonic_ns())
            self.observe()

    def release(self) -> None:
        """Nothing more is wanted of the open run: it closes once the robot reads stopped."""
        tally = self._tally
        if tally is not None and tally.released_at_ns is None:
            self._tally = dataclasses.replace(tally, released_at_ns=self._clock.monotonic_ns())
            self.observe()

    # -- what the sequencer asks ------------------------------------------------------------

    @property
    def open_job(self) -> str:
        """The job whose program run is being counted; "" when no run is open."""
        return self._tally.job_order_id if self._tally is not None else ""

    def started(self, run_id: str) -> bool:
        """Whether run `run_id` is open and its START has shown in the status."""
        tally = self._tally
        return tally is not None and tally.mark.run_id == run_id and tally.mark.started

    def settle_left_s(self) -> float | None:
        """How long until the open run may close by time alone; None when waiting for time
        alone does not close it."""
        tally = self._tally
        return None if tally is None else settle_left_s(tally, self._clock.monotonic_ns())

    def statistics(self) -> CountStatistics:
        """What it is counting now, and how it went."""
        tally = self._tally
        return CountStatistics(
            open_job_order_id=tally.job_order_id if tally else "",
            open_run_id=tally.mark.run_id if tally else "",
            started=bool(tally and tally.mark.started),
            released=bool(tally and tally.released_at_ns is not None),
            readings_counted=self._counts["readings_counted"],
            runs_closed=self._counts["runs_closed"],
            went_back=self._counts["went_back"],
            write_failures=self._counts["write_failures"],
        )

    # -- counting --------------------------------------------------------------------------

    async def follow(self) -> None:
        """Count every cell status reading, for ever."""
        async for _ in self._status.follow():
            self.observe()

    def observe(self) -> None:
        """Apply the newest cell status reading to the open run (the same one twice adds 0)."""
        tally = self._tally
        if tally is None:
            return
        counted = count(tally, self._status.latest, self._clock.monotonic_ns())
        mark = None if counted.closed else counted.tally.mark
        changed = bool(counted.added) or mark != tally.mark
        if changed and not self._write(tally.job_seq, tally.job_order_id, counted.added, mark):
            return  # the mark stays: the next reading counts these cycles again
        if counted.added:
            self._counts["readings_counted"] += 1
        if counted.went_back:
            self._counts["went_back"] += 1
            log.warning(
                "job %s: the PLC counters went back without a START of run %s; counting on from %s",
                tally.job_order_id,
                tally.mark.run_id,
                counted.tally.mark.counters,
            )
        if counted.closed:
            self._tally = None
            self._counts["runs_closed"] += 1
            log.info(
                "job %s: program run %s counted to its end", tally.job_order_id, tally.mark.run_id
            )
            self._on_close()
        else:
            self._tally = counted.tally

    def _write(
        self, job_seq: int, job_order_id: str, added: RunCounters, mark: CounterMark | None
    ) -> bool:
        try:
            self._book.record_counts(job_seq, job_order_id, added, mark)
        except JobStoreError as err:
            self._counts["write_failures"] += 1
            log.error("job %s: counts not stored (%s); they are counted again", job_order_id, err)
            return False
        return True
