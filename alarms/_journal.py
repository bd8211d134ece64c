"""The alarm journal: every transition, in SQLite, written in batches by one writer task.

`<state_dir>/alarms/journal.sqlite3`, owned by the alarms process alone. WAL, so searches from
the console never block the writer, and `synchronous=FULL`: the journal is the record of what
operators were shown and did. FULL costs one fsync per commit, and the writer commits a whole
batch at a time, so a trip cascade or a flood still costs a handful of fsyncs, not one per row.

Beside the transitions, the `points` table holds what each standing alarm point must carry
across a restart (`PointSnapshot`: state, activation time, latch, overlays), one row per point
that is not plainly Normal. A step (the transitions of one engine call and the snapshots of the
points they touched) is queued as one item and a batch holds whole steps, so each commit
stores transitions and point rows together and the two never disagree on disk.

What a crash can lose is what is queued and the batch being committed: the writer starts a
commit as soon as anything is queued, so normally the last few milliseconds (one fsync), in a
flood at most the queue's bound plus one batch. A caller that must know a step is on disk
(an operator action answered "done") waits for it with `durable=True`.

The queue is bounded in rows but never drops: when it is over its bound, `append_many` waits
after queuing, which holds the engine back briefly instead of losing a row, and keeps the steps
in the order the engine made them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sqlite3
from collections.abc import AsyncIterator, Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ParamSpec, TypeVar

from alarms._engine import PointSnapshot, ShelveSnapshot
from cell import (
    AlarmPriority,
    AlarmState,
    JournalEntry,
    JournalQuery,
    journal_csv,
)

log = logging.getLogger(__name__)

DEFAULT_QUEUE_SIZE = 4096
BATCH_ROWS = 2000
QUERY_LIMIT_MAX = 100_000

P = ParamSpec("P")
R = TypeVar("R")

# Migration n takes `PRAGMA user_version` from n to n + 1, in one transaction.
MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        """CREATE TABLE IF NOT EXISTS transitions (
            id INTEGER PRIMARY KEY,
            at_ns INTEGER NOT NULL,
            key TEXT NOT NULL,
            priority TEXT NOT NULL,
            state TEXT NOT NULL,
            event TEXT NOT NULL,
            value TEXT NOT NULL,
            person TEXT NOT NULL,
            comment TEXT NOT NULL
        )""",
        "CREATE INDEX IF NOT EXISTS transitions_at ON transitions (at_ns)",
        "CREATE INDEX IF NOT EXISTS transitions_key_at ON transitions (key, at_ns)",
    ),
    (
        # shelve: '' (not shelved), 'timed' or 'one_shot'; shelved_until_ns is wall time.
        """CREATE TABLE points (
            key TEXT PRIMARY KEY,
            state TEXT NOT NULL,
            since_ns INTEGER NOT NULL,
            latched INTEGER NOT NULL,
            condition INTEGER NOT NULL,
            silenced INTEGER NOT NULL,
            first_out INTEGER NOT NULL,
            detail TEXT NOT NULL,
            shelve TEXT NOT NULL,
            shelved_until_ns INTEGER NOT NULL,
            shelve_seen_active INTEGER NOT NULL,
            suppressed INTEGER NOT NULL,
            out_of_service INTEGER NOT NULL,
            chattering INTEGER NOT NULL
        ) WITHOUT ROWID""",
    ),
    # The priority an activation took from its cause (a drive EMCY's class); '' for the row's.
    ("ALTER TABLE points ADD COLUMN priority TEXT NOT NULL DEFAULT ''",),
)
SCHEMA_VERSION = len(MIGRATIONS)

_POINT_COLUMNS = (
    "key, state, since_ns, latched, condition, silenced, first_out, detail, shelve,"
    " shelved_until_ns, shelve_seen_active, suppressed, out_of_service, chattering, priority"
)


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
    points_written: int = 0


@dataclass(slots=True)
class _Step:
    """The transitions of one engine call and the points they left changed, stored together."""

    entries: tuple[JournalEntry, ...]
    points: tuple[PointSnapshot, ...]
    stored: asyncio.Future[None] | None = field(default=None)

    @property
    def rows(self) -> int:
        return len(self.entries) + len(self.points)


class AlarmJournal:
    """The journal: `append_many` queues a step, the writer task stores it; searches read."""

    def __init__(self, db: sqlite3.Connection, queue_size: int) -> None:
        self._db = db
        self._queue: asyncio.Queue[_Step] = asyncio.Queue()
        self._queue_size = queue_size
        self._queued_rows = 0
        self._drained = asyncio.Event()
        # One connection, used from worker threads one call at a time.
        self._db_lock = asyncio.Lock()
        self._rows_written = 0
        self._points_written = 0
        self._batches = 0
        self._largest_batch = 0
        self._waits = 0

    async def append(self, entry: JournalEntry) -> None:
        """Queue one transition; waits (never drops) while the queue is full."""
        await self.append_many((entry,))

    async def append_many(
        self,
        entries: Iterable[JournalEntry],
        points: Iterable[PointSnapshot] = (),
        *,
        durable: bool = False,
    ) -> None:
        """Queue transitions in order, with the snapshots of the points they changed, to be
        stored in one commit; waits while the queue is over its bound, and with `durable`
        until the commit is done."""
        # Queued before the first await, so steps are stored in the order they were made.
        step = _Step(tuple(entries), tuple(points))
        if not step.rows:
            return
        if durable:
            step.stored = asyncio.get_running_loop().create_future()
        self._queue.put_nowait(step)
        self._queued_rows += step.rows
        if self._queued_rows > self._queue_size:
            self._waits += 1
            while self._queued_rows > self._queue_size:
                self._drained.clear()
                await self._drained.wait()
        if step.stored is not None:
            await step.stored

    async def flush(self) -> None:
        """Wait until every queued transition is stored."""
        await self._queue.join()

    async def standing(self) -> list[PointSnapshot]:
        """The points a previous run left standing (a row that cannot be read is skipped)."""
        rows = await self._run(self._fetch, f"SELECT {_POINT_COLUMNS} FROM points ORDER BY key", ())
        out: list[PointSnapshot] = []
        for row in rows:
            try:
                out.append(_point(row))
            except (TypeError, ValueError) as err:
                log.error(
                    "stored alarm point %s cannot be read (%s); it is not restored", row[0], err
                )
        return out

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
            queued=self._queued_rows,
            waits_on_full_queue=self._waits,
            points_written=self._points_written,
        )

    async def write_forever(self) -> None:
        """The writer task: take the whole steps queued (up to a batch), store them in one
        commit, and only then tell those waiting for them."""
        while True:
            batch = [await self._queue.get()]
            rows = batch[0].rows
            while rows < BATCH_ROWS and not self._queue.empty():
                step = self._queue.get_nowait()
                batch.append(step)
                rows += step.rows
            try:
                await self._run(self._store, batch)
            except BaseException as err:
                # Whoever waits for these steps hears that they were not stored.
                for step in batch:
                    if step.stored is None or step.stored.done():
                        continue
                    if isinstance(err, Exception):
                        step.stored.set_exception(err)
                    else:
                        step.stored.cancel()
                raise
            finally:
                for _ in batch:
                    self._queue.task_done()
                self._queued_rows -= rows
                self._drained.set()
            for step in batch:
                if step.stored is not None and not step.stored.done():
                    step.stored.set_result(None)
            entries = sum(len(step.entries) for step in batch)
            self._rows_written += entries
            self._points_written += rows - entries
            self._batches += 1
            self._largest_batch = max(self._largest_batch, entries)

    def _fetch(self, sql: str, params: tuple[object, ...]) -> list[tuple[object, ...]]:
        return list(self._db.execute(sql, params).fetchall())

    def _store(self, batch: Sequence[_Step]) -> None:
        latest: dict[str, PointSnapshot] = {}
        for step in batch:
            latest.update((point.key, point) for point in step.points)
        self._db.execute("BEGIN IMMEDIATE")
        try:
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
                    for step in batch
                    for e in step.entries
                ],
            )
            self._db.executemany(
                f"INSERT OR REPLACE INTO points ({_POINT_COLUMNS})"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [_point_row(p) for p in latest.values() if p.standing],
            )
            # A point back to plain Normal has nothing to carry over.
            self._db.executemany(
                "DELETE FROM points WHERE key = ?",
                [(p.key,) for p in latest.values() if not p.standing],
            )
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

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


_SHELVE_KINDS = {"": None, "timed": False, "one_shot": True}


def _point_row(p: PointSnapshot) -> tuple[object, ...]:
    kind = "" if p.shelve is None else ("one_shot" if p.shelve.one_shot else "timed")
    return (
        p.key,
        p.state.value,
        p.since_ns,
        p.latched,
        p.condition,
        p.silenced,
        p.first_out,
        p.detail,
        kind,
        p.shelve.until_wall_ns if p.shelve is not None else 0,
        p.shelve is not None and p.shelve.seen_active,
        p.suppressed,
        p.out_of_service,
        p.chattering,
        p.priority.value if p.priority is not None else "",
    )


def _point(row: tuple[object, ...]) -> PointSnapshot:
    (
        key,
        state,
        since_ns,
        latched,
        condition,
        silenced,
        first_out,
        detail,
        kind,
        until_ns,
        seen_active,
        suppressed,
        out_of_service,
        chattering,
        priority,
    ) = row
    if kind not in _SHELVE_KINDS:
        raise ValueError(f"unknown shelve {kind!r}")
    one_shot = _SHELVE_KINDS[str(kind)]
    shelve = (
        None
        if one_shot is None
        else ShelveSnapshot(one_shot, int(str(until_ns)), bool(seen_active))
    )
    return PointSnapshot(
        key=str(key),
        state=AlarmState(state),
        since_ns=int(str(since_ns)),
        latched=bool(latched),
        condition=bool(condition),
        silenced=bool(silenced),
        first_out=bool(first_out),
        detail=str(detail),
        shelve=shelve,
        suppressed=bool(suppressed),
        out_of_service=bool(out_of_service),
        chattering=bool(chattering),
        priority=AlarmPriority(priority) if priority else None,
    )


def _connect(path: Path) -> sqlite3.Connection:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Autocommit mode: every write below opens its own transaction explicitly.
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        _migrate(db, path)
    except BaseException:
        db.close()
        raise
    return db


def _migrate(db: sqlite3.Connection, path: Path) -> None:
    version = int(db.execute("PRAGMA user_version").fetchone()[0])
    if version > SCHEMA_VERSION:
        raise RuntimeError(
            f"{path} has journal schema {version}; this version knows {SCHEMA_VERSION}"
        )
    for step in range(version, SCHEMA_VERSION):
        db.execute("BEGIN IMMEDIATE")
        try:
            for statement in MIGRATIONS[step]:
                db.execute(statement)
            db.execute(f"PRAGMA user_version = {step + 1}")
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise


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
