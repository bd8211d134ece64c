"""The alarm journal: every transition, in SQLite, written in batches by one writer task.

`<state_dir>/alarms/journal.sqlite3`, owned by the alarms process alone. WAL, so searches from
the console never block the writer, and `synchronous=FULL`: the journal is the record of what
operators were shown and did, and a power cut must not lose transitions the console already
showed. FULL costs one fsync per commit, and the writer commits a whole batch at a time, so a
trip cascade or a flood still costs a handful of fsyncs, not one per row.

The queue in front of the writer is bounded but never drops: when it is full, `append` waits,
which holds the engine back briefly instead of losing a row.
"""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
from collections.abc import AsyncIterator, Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import ParamSpec, TypeVar

from cell import (
    AlarmPriority,
    AlarmState,
    JournalEntry,
    JournalQuery,
    journal_csv,
)

SCHEMA_VERSION = 1
DEFAULT_QUEUE_SIZE = 4096
BATCH_ROWS = 2000
QUERY_LIMIT_MAX = 100_000

P = ParamSpec("P")
R = TypeVar("R")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS transitions (
    id INTEGER PRIMARY KEY,
    at_ns INTEGER NOT NULL,
    key TEXT NOT NULL,
    priority TEXT NOT NULL,
    state TEXT NOT NULL,
    event TEXT NOT NULL,
    value TEXT NOT NULL,
    person TEXT NOT NULL,
    comment TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS transitions_at ON transitions (at_ns);
CREATE INDEX IF NOT EXISTS transitions_key_at ON transitions (key, at_ns);
"""


def journal_path(state_dir: Path) -> Path:
    """Where the journal of a cell's state directory lives."""
    return state_dir / "alarms" / "journal.sqlite3"


@dataclass(frozen=True, slots=True)
class JournalStatistics:
    """The journal's counters, for diagnostics."""

    rows_written: int
    batches: int
    largest_batch: int
    queued: int
    waits_on_full_queue: int


class AlarmJournal:
    """The journal: `append` queues a transition, the writer task stores it; searches read."""

    def __init__(self, db: sqlite3.Connection, queue_size: int) -> None:
        self._db = db
        self._queue: asyncio.Queue[JournalEntry] = asyncio.Queue(maxsize=queue_size)
        # One connection, used from worker threads one call at a time.
        self._db_lock = asyncio.Lock()
        self._rows_written = 0
        self._batches = 0
        self._largest_batch = 0
        self._waits = 0

    async def append(self, entry: JournalEntry) -> None:
        """Queue one transition; waits (never drops) while the queue is full."""
        if self._queue.full():
            self._waits += 1
        await self._queue.put(entry)

    async def append_many(self, entries: Iterable[JournalEntry]) -> None:
        """Queue transitions in order."""
        for entry in entries:
            await self.append(entry)

    async def flush(self) -> None:
        """Wait until every queued transition is stored."""
        await self._queue.join()

    async def query(self, query: JournalQuery) -> list[JournalEntry]:
        """Stored transitions matching the query, oldest first (after a flush)."""
        await self.flush()
        clauses: list[str] = []
        params: list[object] = []
        if query.from_ns:
            clauses.append("at_ns >= ?")
            params.append(query.from_ns)
        if query.to_ns:
            clauses.append("at_ns <= ?")
            params.append(query.to_ns)
        if query.key:
            clauses.append("key = ?")
            params.append(query.key)
        if query.priority is not None:
            clauses.append("priority = ?")
            params.append(query.priority.value)
        if query.state is not None:
            clauses.append("state = ?")
            params.append(query.state.value)
        where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
        limit = max(0, min(query.limit, QUERY_LIMIT_MAX))
        # The newest `limit` rows, returned oldest first: a search wants the recent end.
        sql = (
            "SELECT at_ns, key, priority, state, event, value, person, comment FROM ("
            f"SELECT * FROM transitions {where} ORDER BY at_ns DESC, id DESC LIMIT ?"
            ") ORDER BY at_ns, id"
        )
        rows = await self._run(self._fetch, sql, (*params, limit))
        return [_entry(row) for row in rows]

    async def count(self) -> int:
        """How many transitions are stored (after a flush)."""
        await self.flush()
        rows = await self._run(self._fetch, "SELECT count(*) FROM transitions", ())
        return int(str(rows[0][0]))

    async def export_csv(self, query: JournalQuery) -> str:
        """The matching transitions as CSV."""
        return journal_csv(await self.query(query))

    def statistics(self) -> JournalStatistics:
        """Counters for diagnostics."""
        return JournalStatistics(
            rows_written=self._rows_written,
            batches=self._batches,
            largest_batch=self._largest_batch,
            queued=self._queue.qsize(),
            waits_on_full_queue=self._waits,
        )

    async def write_forever(self) -> None:
        """The writer task: take what is queued (up to a batch), store it in one commit."""
        while True:
            batch = [await self._queue.get()]
            while len(batch) < BATCH_ROWS and not self._queue.empty():
                batch.append(self._queue.get_nowait())
            try:
                await self._run(self._store, batch)
            finally:
                for _ in batch:
                    self._queue.task_done()
            self._rows_written += len(batch)
            self._batches += 1
            self._largest_batch = max(self._largest_batch, len(batch))

    def _fetch(self, sql: str, params: tuple[object, ...]) -> list[tuple[object, ...]]:
        return list(self._db.execute(sql, params).fetchall())

    def _store(self, batch: list[JournalEntry]) -> None:
        with self._db:
            self._db.executemany(
                "INSERT INTO transitions (at_ns, key, priority, state, event, value, person,"
                " comment) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (
                        e.at_ns,
                        e.key,
                        e.priority.value,
                        e.state.value,
                        e.event,
                        e.value,
                        e.person,
                        e.comment,
                    )
                    for e in batch
                ],
            )

    async def _run(self, func: Callable[P, R], *args: P.args, **kwargs: P.kwargs) -> R:
        async with self._db_lock:
            return await asyncio.to_thread(func, *args, **kwargs)


def _entry(row: tuple[object, ...]) -> JournalEntry:
    at_ns, key, priority, state, event, value, person, comment = row
    return JournalEntry(
        at_ns=int(str(at_ns)),
        key=str(key),
        priority=AlarmPriority(priority),
        state=AlarmState(state),
        event=str(event),
        value=str(value),
        person=str(person),
        comment=str(comment),
    )


def _connect(path: Path) -> sqlite3.Connection:
    path.parent.mkdir(parents=True, exist_ok=True)
    db = sqlite3.connect(path, check_same_thread=False)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    version = int(db.execute("PRAGMA user_version").fetchone()[0])
    if version > SCHEMA_VERSION:
        db.close()
        raise RuntimeError(f"{path} has journal schema {version}; this version knows 1")
    db.executescript(_SCHEMA)
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
    return db


@contextlib.asynccontextmanager
async def open_journal(
    path: Path, queue_size: int = DEFAULT_QUEUE_SIZE
) -> AsyncIterator[AlarmJournal]:
    """Open (or create) the journal and run its writer; on the way out store what is queued."""
    db = await asyncio.to_thread(_connect, path)
    journal = AlarmJournal(db, queue_size)
    try:
        async with asyncio.TaskGroup() as group:
            writer = group.create_task(journal.write_forever())
            try:
                yield journal
                await journal.flush()
            finally:
                writer.cancel()
    finally:
        db.close()
