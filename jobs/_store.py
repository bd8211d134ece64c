"""The job store: one SQLite database, owned by the jobs process, one transaction a transition.

WAL with `synchronous=FULL`, so a transition the service has answered survives a power cut; the
schema is migrated step by step by `PRAGMA user_version` (`jobs._store_schema`), and jobs are
written and read as the rows of `jobs._store_rows`. A job's counts are written together
with the counter mark of its open program run (`jobs._counting`), in one transaction. A lock
file makes a second process that opens the same store fail at once instead of interleaving its
writes.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import TypeVar

from cell._jobtypes import JobState, StateChange
from jobs._counting import CounterMark
from jobs._model import JobRecord
from jobs._store_rows import (
    INSERT_CHANGE,
    JOB_ASSIGNMENTS,
    JOB_COLUMNS,
    JOB_PLACEHOLDERS,
    UPSERT_MARK,
    change_from_row,
    change_values,
    job_values,
    mark_from_row,
    mark_values,
    record_from_row,
)
from jobs._store_schema import JobStoreError as JobStoreError  # re-exported for its users
from jobs._store_schema import migrate

T = TypeVar("T")

ENDED_PAGE = 1000  # JobResults.ended answers at most this many; ask again from the last end time


@dataclass(frozen=True, slots=True)
class StoreStatistics:
    """Diagnostics of the job store."""

    path: str
    schema_version: int
    live_jobs: int
    removed_jobs: int
    history_rows: int
    transactions: int
    last_transaction_ms: float
    slowest_transaction_ms: float


class JobStore:
    """The durable side of the job book: job rows and their history rows."""

    def __init__(self, path: Path) -> None:
        self._path = Path(path)
        self._db: sqlite3.Connection | None = None
        self._lock_fd: int | None = None
        self._transactions = 0
        self._last_ms = 0.0
        self._slowest_ms = 0.0

    # -- lifecycle ------------------------------------------------------------------------

    def open(self) -> JobStore:
        """Take the store's lock, open the database and migrate it."""
        if self._db is not None:
            return self
        self._path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        lock_fd = os.open(self._path.with_suffix(".lock"), os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            os.close(lock_fd)
            raise JobStoreError(f"another process owns the job store {self._path}") from err
        try:
            # Autocommit mode: every write below opens its own explicit transaction.
            db = sqlite3.connect(self._path, isolation_level=None, check_same_thread=False)
            db.row_factory = sqlite3.Row
            mode = db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise JobStoreError(f"the job store {self._path} cannot use WAL (got {mode})")
            db.execute("PRAGMA synchronous = FULL")
            db.execute("PRAGMA foreign_keys = ON")
            migrate(db)
        except BaseException:
            fcntl.flock(lock_fd, fcntl.LOCK_UN)
            os.close(lock_fd)
            raise
        self._db, self._lock_fd = db, lock_fd
        return self

    def close(self) -> None:
        """Close the database and release the lock; safe to call twice."""
        db, self._db = self._db, None
        if db is not None:
            db.close()
        lock_fd, self._lock_fd = self._lock_fd, None
        if lock_fd is not None:
            fcntl.flock(lock_fd, fcntl.LOCK_UN)
            os.close(lock_fd)

    def __enter__(self) -> JobStore:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def path(self) -> Path:
        """The database file."""
        return self._path

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise JobStoreError("the job store is not open")
        return self._db

    # -- writes -----------------------------------------------------------------------------

    def _in_transaction(self, work: Callable[[sqlite3.Connection], T]) -> T:
        """Run `work` in one transaction: all of it is durable on return, or none of it."""
        db = self._conn()
        started = time.perf_counter()
        try:
            db.execute("BEGIN IMMEDIATE")
            result = work(db)
            db.execute("COMMIT")
        except sqlite3.Error as err:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise JobStoreError(f"the job store could not record it: {err}") from err
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise
        elapsed_ms = (time.perf_counter() - started) * 1000
        self._transactions += 1
        self._last_ms = elapsed_ms
        self._slowest_ms = max(self._slowest_ms, elapsed_ms)
        return result

    def insert(self, record: JobRecord) -> JobRecord:
        """Store a new job with its history so far; returns it with its store sequence."""

        def work(db: sqlite3.Connection) -> int:
            seq = db.execute(
                f"INSERT INTO job ({JOB_COLUMNS}) VALUES ({JOB_PLACEHOLDERS})",
                job_values(record),
            ).lastrowid
            assert seq is not None
            db.executemany(INSERT_CHANGE, [change_values(seq, c) for c in record.history])
            return seq

        return replace(record, seq=self._in_transaction(work))

    def save(self, record: JobRecord, change: StateChange | None) -> None:
        """Write the job's new state and, if given, its history entry, in one transaction."""

        def work(db: sqlite3.Connection) -> None:
            updated = db.execute(
                f"UPDATE job SET {JOB_ASSIGNMENTS} WHERE seq = ?",
                (*job_values(record), record.seq),
            ).rowcount
            if updated != 1:
                raise JobStoreError(f"job row {record.seq} ({record.job_order_id!r}) is missing")
            if change is not None:
                db.execute(INSERT_CHANGE, change_values(record.seq, change))

        self._in_transaction(work)

    def save_counts(self, record: JobRecord, mark: CounterMark | None) -> None:
        """Write the job's counts and its counter mark (None: no run open) in one transaction."""

        def work(db: sqlite3.Connection) -> None:
            updated = db.execute(
                f"UPDATE job SET {JOB_ASSIGNMENTS} WHERE seq = ?",
                (*job_values(record), record.seq),
            ).rowcount
            if updated != 1:
                raise JobStoreError(f"job row {record.seq} ({record.job_order_id!r}) is missing")
            if mark is None:
                db.execute("DELETE FROM job_counter_mark WHERE job_seq = ?", (record.seq,))
            else:
                db.execute(UPSERT_MARK, mark_values(record.seq, mark))

        self._in_transaction(work)

    # -- reads ------------------------------------------------------------------------------

    def _with_history(self, rows: list[sqlite3.Row]) -> list[JobRecord]:
        db = self._conn()
        records = []
        for row in rows:
            history = tuple(
                change_from_row(h)
                for h in db.execute(
                    "SELECT * FROM job_history WHERE job_seq = ? ORDER BY id", (row["seq"],)
                )
            )
            records.append(record_from_row(row, history))
        return records

    def load_live(self) -> list[JobRecord]:
        """The jobs on the job order list, in store order."""
        rows = self._conn().execute("SELECT * FROM job WHERE removed_at_ns = 0 ORDER BY seq")
        return self._with_history(list(rows))

    def removed(self, job_order_id: str) -> JobRecord | None:
        """The most recently removed job with this id, or None when there is none."""
        rows = self._conn().execute(
            "SELECT * FROM job WHERE job_order_id = ? AND removed_at_ns > 0 "
            "ORDER BY seq DESC LIMIT 1",
            (job_order_id,),
        )
        records = self._with_history(list(rows))
        return records[0] if records else None

    def by_seq(self, seq: int) -> JobRecord | None:
        """The job stored as row `seq`, on the list or removed; None when there is none."""
        rows = self._conn().execute("SELECT * FROM job WHERE seq = ?", (seq,))
        records = self._with_history(list(rows))
        return records[0] if records else None

    def counter_marks(self) -> list[tuple[int, str, CounterMark]]:
        """The counter marks kept (job row, job order id, mark), in store order."""
        rows = self._conn().execute(
            "SELECT m.*, j.job_order_id FROM job_counter_mark m JOIN job j ON j.seq = m.job_seq "
            "ORDER BY m.job_seq"
        )
        return [(row["job_seq"], row["job_order_id"], mark_from_row(row)) for row in rows]

    def has_results(self, job_order_id: str) -> bool:
        """Whether a removed job with this id ended or was aborted (its id is spent)."""
        row = (
            self._conn()
            .execute(
                "SELECT 1 FROM job WHERE job_order_id = ? AND removed_at_ns > 0 "
                "AND state IN (?, ?) LIMIT 1",
                (job_order_id, JobState.ENDED.value, JobState.ABORTED.value),
            )
            .fetchone()
        )
        return row is not None

    def ended_since(self, since_ns: int, limit: int = ENDED_PAGE) -> list[JobRecord]:
        """Jobs (removed ones included) that ended or were aborted at or after `since_ns`."""
        rows = self._conn().execute(
            "SELECT * FROM job WHERE ended_at_ns > 0 AND ended_at_ns >= ? "
            "ORDER BY ended_at_ns, seq LIMIT ?",
            (since_ns, limit),
        )
        return self._with_history(list(rows))

    def statistics(self) -> StoreStatistics:
        """Counts and timings for the console and /metrics."""
        db = self._conn()
        live, removed = db.execute(
            "SELECT COALESCE(SUM(removed_at_ns = 0), 0), COALESCE(SUM(removed_at_ns > 0), 0) "
            "FROM job"
        ).fetchone()
        history_rows = db.execute("SELECT COUNT(*) FROM job_history").fetchone()[0]
        version = db.execute("PRAGMA user_version").fetchone()[0]
        return StoreStatistics(
            path=str(self._path),
            schema_version=int(version),
            live_jobs=int(live),
            removed_jobs=int(removed),
            history_rows=int(history_rows),
            transactions=self._transactions,
            last_transaction_ms=round(self._last_ms, 3),
            slowest_transaction_ms=round(self._slowest_ms, 3),
        )
