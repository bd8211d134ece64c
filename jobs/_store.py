"""The job store: one SQLite database, owned by the jobs process, one transaction a transition.

WAL with `synchronous=FULL`, so a transition the service has answered survives a power cut; the
schema is migrated step by step by `PRAGMA user_version`. A job's counts are written together
with the counter mark of its open program run (`jobs._counting`), in one transaction. A lock
file makes a second process that opens the same store fail at once instead of interleaving its
writes.
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import TypeVar

from cell import Actor
from cell._jobtypes import (
    JobOrder,
    JobParameter,
    JobResult,
    JobState,
    JobSubstate,
    StateChange,
)
from jobs._counting import CounterMark, RunCounters
from jobs._model import InterruptCause, JobRecord

T = TypeVar("T")

# Each step moves the schema from version i to i+1 and runs in its own transaction.
MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        """CREATE TABLE job (
            seq INTEGER PRIMARY KEY AUTOINCREMENT,
            job_order_id TEXT NOT NULL,
            program INTEGER NOT NULL,
            runs_planned INTEGER NOT NULL,
            priority INTEGER NOT NULL,
            start_time_ns INTEGER NOT NULL,
            end_time_ns INTEGER NOT NULL,
            name TEXT NOT NULL,
            parameters_json TEXT NOT NULL,
            state TEXT NOT NULL,
            substate TEXT NOT NULL,
            runs_completed INTEGER NOT NULL,
            parts_good INTEGER NOT NULL,
            parts_bad INTEGER NOT NULL,
            result TEXT NOT NULL,
            started_at_ns INTEGER NOT NULL,
            ended_at_ns INTEGER NOT NULL,
            approval_id TEXT NOT NULL,
            stored_at_ns INTEGER NOT NULL,
            started_by_json TEXT NOT NULL,
            resume_by_json TEXT NOT NULL,
            interrupt_cause TEXT NOT NULL,
            removed_at_ns INTEGER NOT NULL
        )""",
        # One live job per id; removed (cancelled, cleared) rows stay for results and audit.
        "CREATE UNIQUE INDEX job_live_id ON job(job_order_id) WHERE removed_at_ns = 0",
        """CREATE TABLE job_history (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            job_seq INTEGER NOT NULL REFERENCES job(seq),
            at_ns INTEGER NOT NULL,
            state TEXT NOT NULL,
            substate TEXT NOT NULL,
            reason TEXT NOT NULL,
            actor_service TEXT NOT NULL,
            actor_person TEXT NOT NULL,
            actor_terminal TEXT NOT NULL
        )""",
        "CREATE INDEX job_history_by_job ON job_history(job_seq, id)",
    ),
    # JobResults.ended asks by end time; without this it scans every job ever kept.
    ("CREATE INDEX job_by_ended_at ON job(ended_at_ns) WHERE ended_at_ns > 0",),
    # The counter mark of a job's open program run (jobs._counting), written in the same
    # transaction as the job's counts, so that a restart counts on from exactly there.
    (
        """CREATE TABLE job_counter_mark (
            job_seq INTEGER PRIMARY KEY REFERENCES job(seq),
            run_id TEXT NOT NULL,
            started INTEGER NOT NULL,
            cycle_count INTEGER,
            parts_good INTEGER,
            parts_bad INTEGER
        )""",
    ),
)
SCHEMA_VERSION = len(MIGRATIONS)
ENDED_PAGE = 1000  # JobResults.ended answers at most this many; ask again from the last end time

_JOB_COLUMNS = (
    "job_order_id, program, runs_planned, priority, start_time_ns, end_time_ns, name, "
    "parameters_json, state, substate, runs_completed, parts_good, parts_bad, result, "
    "started_at_ns, ended_at_ns, approval_id, stored_at_ns, started_by_json, resume_by_json, "
    "interrupt_cause, removed_at_ns"
)
_JOB_PLACEHOLDERS = ", ".join("?" for _ in _JOB_COLUMNS.split(","))
_INSERT_CHANGE = (
    "INSERT INTO job_history (job_seq, at_ns, state, substate, reason, actor_service, "
    "actor_person, actor_terminal) VALUES (?, ?, ?, ?, ?, ?, ?, ?)"
)
_JOB_ASSIGNMENTS = ", ".join(f"{c.strip()} = ?" for c in _JOB_COLUMNS.split(","))
_UPSERT_MARK = (
    "INSERT OR REPLACE INTO job_counter_mark (job_seq, run_id, started, cycle_count, "
    "parts_good, parts_bad) VALUES (?, ?, ?, ?, ?, ?)"
)


class JobStoreError(Exception):
    """The job store cannot be opened or written; the message says why."""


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


def _actor_json(actor: Actor | None) -> str:
    if actor is None:
        return ""
    values = {"service": actor.service, "person": actor.person, "terminal": actor.terminal}
    return json.dumps(values)


def _actor_from_json(text: str) -> Actor | None:
    if not text:
        return None
    values = json.loads(text)
    return Actor(
        service=str(values["service"]),
        person=str(values.get("person", "")),
        terminal=str(values.get("terminal", "")),
    )


def _job_values(record: JobRecord) -> tuple[object, ...]:
    order = record.order
    parameters = [{"key": p.key, "value": p.value, "unit": p.unit} for p in order.parameters]
    return (
        order.job_order_id,
        order.program,
        order.runs_planned,
        order.priority,
        order.start_time_ns,
        order.end_time_ns,
        order.name,
        json.dumps(parameters),
        record.state.value,
        record.substate.value,
        record.runs_completed,
        record.parts_good,
        record.parts_bad,
        record.result.value,
        record.started_at_ns,
        record.ended_at_ns,
        record.approval_id,
        record.stored_at_ns,
        _actor_json(record.started_by),
        _actor_json(record.resume_by),
        record.cause.value,
        record.removed_at_ns,
    )


def _change_values(job_seq: int, change: StateChange) -> tuple[object, ...]:
    return (
        job_seq,
        change.at_ns,
        change.state.value,
        change.substate.value,
        change.reason,
        change.actor.service,
        change.actor.person,
        change.actor.terminal,
    )


def _record_from_row(row: sqlite3.Row, history: tuple[StateChange, ...]) -> JobRecord:
    order = JobOrder(
        job_order_id=row["job_order_id"],
        program=row["program"],
        runs_planned=row["runs_planned"],
        priority=row["priority"],
        start_time_ns=row["start_time_ns"],
        end_time_ns=row["end_time_ns"],
        name=row["name"],
        parameters=tuple(
            JobParameter(key=p["key"], value=p["value"], unit=p.get("unit", ""))
            for p in json.loads(row["parameters_json"])
        ),
    )
    return JobRecord(
        seq=row["seq"],
        order=order,
        state=JobState(row["state"]),
        substate=JobSubstate(row["substate"]),
        stored_at_ns=row["stored_at_ns"],
        runs_completed=row["runs_completed"],
        parts_good=row["parts_good"],
        parts_bad=row["parts_bad"],
        result=JobResult(row["result"]),
        started_at_ns=row["started_at_ns"],
        ended_at_ns=row["ended_at_ns"],
        approval_id=row["approval_id"],
        started_by=_actor_from_json(row["started_by_json"]),
        resume_by=_actor_from_json(row["resume_by_json"]),
        cause=InterruptCause(row["interrupt_cause"]),
        removed_at_ns=row["removed_at_ns"],
        history=history,
    )


def _change_from_row(row: sqlite3.Row) -> StateChange:
    return StateChange(
        at_ns=row["at_ns"],
        state=JobState(row["state"]),
        substate=JobSubstate(row["substate"]),
        reason=row["reason"],
        actor=Actor(
            service=row["actor_service"],
            person=row["actor_person"],
            terminal=row["actor_terminal"],
        ),
    )


def _mark_values(job_seq: int, mark: CounterMark) -> tuple[object, ...]:
    counters = mark.counters
    return (
        job_seq,
        mark.run_id,
        int(mark.started),
        None if counters is None else counters.cycles,
        None if counters is None else counters.good,
        None if counters is None else counters.bad,
    )


def _mark_from_row(row: sqlite3.Row) -> CounterMark:
    counters = None
    if row["cycle_count"] is not None:
        counters = RunCounters(row["cycle_count"], row["parts_good"], row["parts_bad"])
    return CounterMark(run_id=row["run_id"], started=bool(row["started"]), counters=counters)


def migrate(db: sqlite3.Connection, target: int = SCHEMA_VERSION) -> int:
    """Bring the schema up to `target`, one transaction per step; returns the version now."""
    version = int(db.execute("PRAGMA user_version").fetchone()[0])
    if version > SCHEMA_VERSION:
        raise JobStoreError(
            f"the job store is at schema version {version}, newer than this program "
            f"({SCHEMA_VERSION}); refusing to touch it"
        )
    for step in range(version, target):
        db.execute("BEGIN IMMEDIATE")
        try:
            for statement in MIGRATIONS[step]:
                db.execute(statement)
            db.execute(f"PRAGMA user_version = {step + 1}")
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        version = step + 1
    return version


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
                f"INSERT INTO job ({_JOB_COLUMNS}) VALUES ({_JOB_PLACEHOLDERS})",
                _job_values(record),
            ).lastrowid
            assert seq is not None
            db.executemany(_INSERT_CHANGE, [_change_values(seq, c) for c in record.history])
            return seq

        return replace(record, seq=self._in_transaction(work))

    def save(self, record: JobRecord, change: StateChange | None) -> None:
        """Write the job's new state and, if given, its history entry, in one transaction."""

        def work(db: sqlite3.Connection) -> None:
            updated = db.execute(
                f"UPDATE job SET {_JOB_ASSIGNMENTS} WHERE seq = ?",
                (*_job_values(record), record.seq),
            ).rowcount
            if updated != 1:
                raise JobStoreError(f"job row {record.seq} ({record.job_order_id!r}) is missing")
            if change is not None:
                db.execute(_INSERT_CHANGE, _change_values(record.seq, change))

        self._in_transaction(work)

    def save_counts(self, record: JobRecord, mark: CounterMark | None) -> None:
        """Write the job's counts and its counter mark (None: no run open) in one transaction."""

        def work(db: sqlite3.Connection) -> None:
            updated = db.execute(
                f"UPDATE job SET {_JOB_ASSIGNMENTS} WHERE seq = ?",
                (*_job_values(record), record.seq),
            ).rowcount
            if updated != 1:
                raise JobStoreError(f"job row {record.seq} ({record.job_order_id!r}) is missing")
            if mark is None:
                db.execute("DELETE FROM job_counter_mark WHERE job_seq = ?", (record.seq,))
            else:
                db.execute(_UPSERT_MARK, _mark_values(record.seq, mark))

        self._in_transaction(work)

    # -- reads ------------------------------------------------------------------------------

    def _with_history(self, rows: list[sqlite3.Row]) -> list[JobRecord]:
        db = self._conn()
        records = []
        for row in rows:
            history = tuple(
                _change_from_row(h)
                for h in db.execute(
                    "SELECT * FROM job_history WHERE job_seq = ? ORDER BY id", (row["seq"],)
                )
            )
            records.append(_record_from_row(row, history))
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
        return [(row["job_seq"], row["job_order_id"], _mark_from_row(row)) for row in rows]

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
