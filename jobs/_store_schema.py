"""The job store's schema: the migrations that build it, step by step, and the store's error.

`PRAGMA user_version` says how far a database has come; `migrate` runs each step after that in
its own transaction. A database newer than this program is refused, never touched. The error
lives here, under the rest of the store, because migrating is the first thing that can fail.
"""

from __future__ import annotations

import sqlite3


class JobStoreError(Exception):
    """The job store cannot be opened or written; the message says why."""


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
