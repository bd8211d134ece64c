"""The journal: a burst loses no row, searches filter, CSV exports, the file is WAL + FULL."""

from __future__ import annotations

import resource
import sqlite3
import time
from pathlib import Path

from alarms._definitions import AlarmDefinition, AlarmInputs
from alarms._engine import AlarmEngine
from alarms._journal import journal_path, open_journal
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
