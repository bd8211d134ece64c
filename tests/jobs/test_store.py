"""The job store: durable, one transaction a transition, migrated by version, one owner."""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

import pytest

from cell import FakeClock
from cell._jobtypes import JobParameter, JobState, JobSubstate, Refusal, StateChange, Transition
from jobs import JobBook, JobRecord, JobStore, JobStoreError
from jobs._counting import CounterMark, RunCounters
from jobs._store_schema import MIGRATIONS, SCHEMA_VERSION, migrate
from tests.jobs.conftest import MES, OPERATOR, Harness, order, settle

pytestmark = pytest.mark.timeout(10)


def _open_raw(path: Path) -> sqlite3.Connection:
    path.parent.mkdir(parents=True, exist_ok=True)
    db = sqlite3.connect(path, isolation_level=None)
    db.row_factory = sqlite3.Row
    return db


async def test_jobs_and_their_history_survive_a_restart(harness: Harness) -> None:
    full = order(
        "PO-7",
        priority=3,
        name="Halter links",
        parameters=(JobParameter("speed", "80", "%"), JobParameter("fixture", "B")),
    )
    await harness.submit(full, start=False, actor=MES)
    await harness.submit(order("J-2"))
    lease = await harness.approve()
    await harness.publish(cycles=1, good=1)
    await harness.do("J-2", Transition.PAUSE, reason="jam")
    await harness.submit(order("J-3"), start=False)
    await harness.do("J-3", Transition.CANCEL)
    before = {j.order.job_order_id: j for j in harness.control.jobs()}
    cancelled = harness.control.results("J-3")
    assert lease.commands == ["run", "hold"]

    await harness.restart()

    after = {j.order.job_order_id: j for j in harness.control.jobs()}
    assert set(after) == {"PO-7", "J-2"}
    assert after["PO-7"] == before["PO-7"]  # order, state, history: all of it
    # The paused job lost its lease with the restart; everything it had is kept.
    assert after["J-2"].history[: len(before["J-2"].history)] == before["J-2"].history
    assert (after["J-2"].runs_completed, after["J-2"].parts_good) == (1, 1)
    assert harness.control.results("J-3") == cancelled


def test_the_database_is_wal_with_full_sync(store_path: Path) -> None:
    with JobStore(store_path) as store:
        db = store._conn()
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert store.statistics().schema_version == SCHEMA_VERSION
    assert store_path.parent.stat().st_mode & 0o777 == 0o700


def test_a_new_database_is_migrated_from_version_0(store_path: Path) -> None:
    _open_raw(store_path).close()  # an empty file: user_version 0
    with JobStore(store_path) as store:
        assert store.statistics().schema_version == SCHEMA_VERSION == len(MIGRATIONS)
        assert store.load_live() == []


def test_a_version_1_database_keeps_its_jobs_when_migrated(
    store_path: Path, clock: FakeClock
) -> None:
    db = _open_raw(store_path)
    assert migrate(db, target=1) == 1
    db.close()
    with JobStore(store_path) as store:
        # Bring it back to version 1 by hand after writing a job, as an older build would have.
        record = store.insert(
            JobRecord(0, order(), JobState.NOT_ALLOWED_TO_START, JobSubstate.NONE, clock.wall_ns())
        )
        store._conn().execute("DROP INDEX job_by_ended_at")
        store._conn().execute("DROP TABLE job_counter_mark")
        store._conn().execute("PRAGMA user_version = 1")
    with JobStore(store_path) as store:
        assert store.statistics().schema_version == SCHEMA_VERSION
        assert [r.seq for r in store.load_live()] == [record.seq]
        indexes = {r[1] for r in store._conn().execute("PRAGMA index_list(job)")}
        assert "job_by_ended_at" in indexes


def test_a_version_2_database_keeps_its_jobs_and_gets_counter_marks(
    store_path: Path, clock: FakeClock
) -> None:
    with JobStore(store_path) as store:
        record = store.insert(
            JobRecord(0, order(), JobState.NOT_ALLOWED_TO_START, JobSubstate.NONE, clock.wall_ns())
        )
        store._conn().execute("DROP TABLE job_counter_mark")
        store._conn().execute("PRAGMA user_version = 2")
    with JobStore(store_path) as store:
        assert store.statistics().schema_version == SCHEMA_VERSION
        assert [r.seq for r in store.load_live()] == [record.seq]
        assert store.counter_marks() == []


def test_counts_and_their_counter_mark_are_one_transaction(
    store_path: Path, clock: FakeClock
) -> None:
    with JobStore(store_path) as store:
        record = store.insert(JobRecord(0, order(), JobState.RUNNING, JobSubstate.NONE, 1))
        awaiting = CounterMark("A-1", started=False, counters=None)
        store.save_counts(record, awaiting)
        assert store.counter_marks() == [(record.seq, "J-1", awaiting)]
        counted = dataclasses.replace(record, runs_completed=3, parts_good=2, parts_bad=1)
        mark = CounterMark("A-1", started=True, counters=RunCounters(3, 2, 1))
        store.save_counts(counted, mark)
        store._conn().execute(
            "CREATE TRIGGER no_marks BEFORE INSERT ON job_counter_mark BEGIN "
            "SELECT RAISE(ABORT, 'disk says no'); END"
        )
        later = dataclasses.replace(counted, runs_completed=4)
        with pytest.raises(JobStoreError, match="disk says no"):
            store.save_counts(later, CounterMark("A-1", True, RunCounters(4, 2, 1)))
        [kept] = store.load_live()
        assert kept.runs_completed == 3  # the count went with its mark, or not at all
    with JobStore(store_path) as store:
        assert store.counter_marks() == [(record.seq, "J-1", mark)]
        store.save_counts(counted, None)  # the run closed
        assert store.counter_marks() == []


def test_a_database_from_a_newer_version_is_refused(store_path: Path) -> None:
    db = _open_raw(store_path)
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    db.close()
    with pytest.raises(JobStoreError, match="newer than this program"):
        JobStore(store_path).open()


def test_a_second_process_cannot_open_the_same_store(store_path: Path) -> None:
    with JobStore(store_path), pytest.raises(JobStoreError, match="another process owns"):
        JobStore(store_path).open()
    with JobStore(store_path):
        pass  # the lock went with the first store


def test_a_transition_is_one_transaction(store_path: Path, clock: FakeClock) -> None:
    with JobStore(store_path) as store:
        record = store.insert(
            JobRecord(0, order(), JobState.NOT_ALLOWED_TO_START, JobSubstate.NONE, 1)
        )
        moved = dataclasses.replace(record, state=JobState.ALLOWED_TO_START)
        broken = StateChange(2, JobState.ALLOWED_TO_START, JobSubstate.WAITING, None, OPERATOR)  # type: ignore[arg-type]
        with pytest.raises(JobStoreError):
            store.save(moved, broken)  # the job row is written first, then the history fails
        [kept] = store.load_live()
        assert kept.state is JobState.NOT_ALLOWED_TO_START
        assert kept.history == ()


def test_a_store_that_cannot_write_refuses_the_transition(
    store_path: Path, clock: FakeClock
) -> None:
    with JobStore(store_path) as store:
        book = JobBook(store, clock)
        assert book.store_new(order(), OPERATOR, start=False).ok
        store._conn().execute(
            "CREATE TRIGGER no_writes BEFORE UPDATE ON job BEGIN "
            "SELECT RAISE(ABORT, 'disk says no'); END"
        )
        result = book.apply("J-1", Transition.START, OPERATOR)
        assert result.refusal is Refusal.UNABLE_TO_ACCEPT
        assert "disk says no" in result.detail
        live = book.live("J-1")
        assert live is not None and live.state is JobState.NOT_ALLOWED_TO_START


async def test_ids_of_jobs_with_results_are_not_reused_but_cancelled_ones_are(
    harness: Harness,
) -> None:
    await harness.submit(order("draft"), start=False)
    await harness.do("draft", Transition.CANCEL)
    assert (await harness.submit(order("draft"), start=False)).ok

    await harness.submit(order("done"), start=False)
    await harness.do("done", Transition.ABORT)
    await harness.do("done", Transition.CLEAR)
    again = await harness.submit(order("done"), start=False)
    assert (again.refusal, again.field_name) == (Refusal.UNABLE_TO_ACCEPT, "job_order_id")
    result = harness.control.results("done")
    assert result is not None and result.removed and result.state is JobState.ABORTED


async def test_ended_jobs_are_found_by_end_time(harness: Harness) -> None:
    t0 = harness.clock.wall_ns()
    await harness.submit(order("a"), start=False)
    await harness.do("a", Transition.ABORT)
    await harness.clock.advance(10)
    t1 = harness.clock.wall_ns()
    await harness.running(order("b", runs_planned=1))
    await harness.publish(cycles=1)
    await harness.do("b", Transition.CLEAR)
    await settle()
    assert [j.order.job_order_id for j in harness.control.ended(t0)] == ["a", "b"]
    assert [j.order.job_order_id for j in harness.control.ended(t1)] == ["b"]
    assert harness.control.ended(t1)[0].removed


def test_statistics(store_path: Path, clock: FakeClock) -> None:
    with JobStore(store_path) as store:
        book = JobBook(store, clock)
        book.store_new(order("a"), OPERATOR, start=False)
        book.store_new(order("b"), OPERATOR, start=False)
        book.apply("b", Transition.CANCEL, OPERATOR)
        stats = store.statistics()
        assert (stats.live_jobs, stats.removed_jobs, stats.history_rows) == (1, 1, 3)
        assert stats.transactions == 3
        assert stats.slowest_transaction_ms >= stats.last_transaction_ms > 0
        assert book.statistics().live_jobs == {"NotAllowedToStart": 1}
