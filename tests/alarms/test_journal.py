"""The journal: a burst loses no row, searches filter, CSV exports, the file is WAL + FULL, and
the standing points are stored with their transitions and read back after a restart."""

from __future__ import annotations

import resource
import sqlite3
import time
from pathlib import Path

import pytest

from alarms._definitions import AlarmDefinition, AlarmInputs
from alarms._engine import AlarmEngine
from alarms._journal import SCHEMA_VERSION, journal_path, open_journal
from alarms._snapshots import PointSnapshot, ShelveSnapshot
from cell import AlarmPriority, AlarmState, FakeClock, JournalEntry, JournalQuery
from tests.alarms.alarm_support import running_status, snapshot

POINTS = 200
TRANSITIONS = 10_000
PER_READING = 20


def _point(i: int) -> AlarmDefinition:
    name = f"p{i:03d}"

    def present(inputs: AlarmInputs) -> bool:
        return name in inputs.events

    priority = list(AlarmPriority)[i % 4]
    return AlarmDefinition(name, f"event {name}", present, priority, f"point {i}", "none")


async def test_a_burst_of_ten_thousand_transitions_loses_no_row(tmp_path: Path) -> None:
    clock = FakeClock()
    engine = AlarmEngine([_point(i) for i in range(POINTS)], clock)
    on: set[str] = set()
    produced = 0
    async with open_journal(journal_path(tmp_path), queue_size=256) as journal:
        started = time.perf_counter()
        step = 0
        while produced < TRANSITIONS:
            for j in range(PER_READING):
                name = f"p{(step * PER_READING + j) % POINTS:03d}"
                on.symmetric_difference_update({name})
            step += 1
            # 500-odd readings inside one second of the engine's time.
            await clock.advance(0.0015)
            entries = engine.update(AlarmInputs(snapshot(), running_status(), frozenset(on)))
            produced += len(entries)
            await journal.append_many(entries)
        await journal.flush()
        elapsed = time.perf_counter() - started
        rows = await journal.count()
        stats = journal.statistics()
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"\nburst: {produced} transitions over {POINTS} points in {elapsed:.2f} s"
        f" = {produced / elapsed:,.0f} transitions/s sustained; {rows} rows;"
        f" {stats.batches} batches (largest {stats.largest_batch});"
        f" {stats.waits_on_full_queue} waits on a full queue; peak RSS {peak_rss_mb:.0f} MB"
    )
    assert rows == produced >= TRANSITIONS
    assert stats.waits_on_full_queue > 0, "the small queue must have pushed back"
    assert elapsed < 10
    states = {a.key: a.state for a in engine.active()}
    assert len(states) == POINTS
    for i in range(POINTS):
        name = f"p{i:03d}"
        expected = AlarmState.UNACK_ACTIVE if name in on else AlarmState.RETURNED_UNACK
        assert states[name] is expected, name


def _e(
    at: int, key: str, priority: AlarmPriority, state: AlarmState, comment: str = ""
) -> JournalEntry:
    return JournalEntry(at, key, priority, state, "activate", "", "op1", comment)


async def test_search_by_time_key_priority_state_and_export_csv(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    async with open_journal(path) as journal:
        await journal.append_many(
            [
                _e(10, "a", AlarmPriority.HIGH, AlarmState.UNACK_ACTIVE),
                _e(20, "b", AlarmPriority.LOW, AlarmState.UNACK_ACTIVE),
                _e(30, "a", AlarmPriority.HIGH, AlarmState.NORMAL, "=HYPERLINK(1)"),
            ]
        )
        assert [e.at_ns for e in await journal.query(JournalQuery(from_ns=15, to_ns=30))] == [
            20,
            30,
        ]
        assert [e.at_ns for e in await journal.query(JournalQuery(key="a"))] == [10, 30]
        low = await journal.query(JournalQuery(priority=AlarmPriority.LOW))
        assert [e.key for e in low] == ["b"]
        normal = await journal.query(JournalQuery(state=AlarmState.NORMAL))
        assert [e.at_ns for e in normal] == [30]
        assert [e.at_ns for e in await journal.query(JournalQuery(limit=1))] == [30]
        csv = await journal.export_csv(JournalQuery(key="a"))
    lines = csv.splitlines()
    assert lines[0] == "at_ns,key,priority,state,event,value,person,comment"
    assert lines[2].endswith(",op1,'=HYPERLINK(1)")  # a spreadsheet must not run it
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert db.execute("SELECT count(*) FROM transitions").fetchone()[0] == 3
    db.close()
    async with open_journal(path) as reopened:
        assert await reopened.count() == 3


ESTOP = PointSnapshot(
    "safety.estop",
    AlarmState.UNACK_ACTIVE,
    since_ns=1_700_000_000_123_456_789,
    latched=True,
    first_out=True,
)
SHELVED = PointSnapshot(
    "robot.fault",
    AlarmState.NORMAL,
    since_ns=1_700_000_001_000_000_000,
    condition=True,
    detail="code 42",
    shelve=ShelveSnapshot(
        one_shot=False, until_wall_ns=1_700_000_601_000_000_000, seen_active=True
    ),
    chattering=True,
)
OUT = PointSnapshot(
    "safety.muting_active",
    AlarmState.ACK_ACTIVE,
    since_ns=5,
    silenced=True,
    shelve=ShelveSnapshot(one_shot=True, until_wall_ns=0, seen_active=False),
    suppressed=True,
    out_of_service=True,
)


def _stored(path: Path) -> tuple[int, int]:
    """(transitions, points) as another connection sees them, without any flush."""
    db = sqlite3.connect(path)
    try:
        counts = tuple(
            db.execute(f"SELECT count(*) FROM {table}").fetchone()[0]
            for table in ("transitions", "points")
        )
    finally:
        db.close()
    return counts  # type: ignore[return-value]


async def test_standing_points_come_back_after_a_reopen_and_normal_ones_go(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    activate = _e(10, "safety.estop", AlarmPriority.CRITICAL, AlarmState.UNACK_ACTIVE)
    async with open_journal(path) as journal:
        await journal.append_many([activate], [ESTOP, SHELVED, OUT])
        # Later steps of the same point win, in the order they were queued.
        acked = PointSnapshot("safety.estop", AlarmState.ACK_ACTIVE, ESTOP.since_ns, latched=True)
        await journal.append_many([], [acked])
        await journal.append_many([], [PointSnapshot("safety.muting_active")])
    async with open_journal(path) as reopened:
        assert await reopened.standing() == [SHELVED, acked]
        assert await reopened.count() == 1


async def test_a_durable_step_is_on_disk_rows_and_points_together(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    ack = JournalEntry(20, "safety.estop", AlarmPriority.CRITICAL, AlarmState.ACK_ACTIVE, "ack")
    async with open_journal(path) as journal:
        await journal.append_many([ack], [ESTOP], durable=True)
        assert _stored(path) == (1, 1)
        assert journal.statistics().points_written == 1


async def test_a_version_1_journal_keeps_its_rows_and_gains_the_points_table(
    tmp_path: Path,
) -> None:
    path = journal_path(tmp_path)
    path.parent.mkdir(parents=True)
    db = sqlite3.connect(path)
    db.executescript(
        """
        CREATE TABLE transitions (id INTEGER PRIMARY KEY, at_ns INTEGER NOT NULL,
            key TEXT NOT NULL, priority TEXT NOT NULL, state TEXT NOT NULL, event TEXT NOT NULL,
            value TEXT NOT NULL, person TEXT NOT NULL, comment TEXT NOT NULL);
        INSERT INTO transitions VALUES (1, 10, 'safety.estop', 'critical', 'unack_active',
            'activate', '', '', '');
        PRAGMA user_version = 1;
        """
    )
    db.close()
    async with open_journal(path) as journal:
        assert await journal.count() == 1
        assert await journal.standing() == []
        await journal.append_many([], [ESTOP])
    assert _stored(path) == (1, 1)
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
    db.close()


async def test_a_newer_journal_is_refused_untouched(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    path.parent.mkdir(parents=True)
    db = sqlite3.connect(path)
    db.execute("PRAGMA user_version = 9")
    db.close()
    with pytest.raises(RuntimeError, match="journal schema 9"):
        async with open_journal(path):
            pass


async def test_an_unreadable_point_row_is_skipped_not_fatal(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    async with open_journal(path) as journal:
        await journal.append_many([], [ESTOP, SHELVED])
    db = sqlite3.connect(path)
    db.execute("UPDATE points SET state = 'exploded' WHERE key = 'robot.fault'")
    db.commit()
    db.close()
    async with open_journal(path) as journal:
        assert await journal.standing() == [ESTOP]
