"""The ledger writer, its verifier and search, against real SQLite files."""

from __future__ import annotations

import json
import os
import sqlite3
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from cell.audit import (
    GENESIS_MAC,
    AuditEntry,
    KeyFileError,
    Ledger,
    LedgerError,
    LedgerIntegrityError,
    LedgerLockedError,
    LedgerNotFoundError,
    LedgerPaths,
    ledger_paths,
    search,
    verify,
)

Entry = Callable[..., AuditEntry]
Tamper = Callable[..., None]
N = 10  # entries in the `filled` fixture
FIELDS = (
    "time_ns",
    "source",
    "action",
    "person",
    "parameters",
    "result",
    "cell_mode",
    "safety_revision",
    "approval_id",
    "prev_mac",
    "mac",
)


def _verify(paths: LedgerPaths) -> tuple[bool, int | None, str]:
    report = verify(paths.db, paths.key, head_path=paths.head)
    return report.ok, report.first_bad_seq, report.reason


def _edit(field: str) -> str:
    """SQL expression that changes a field of any type to a different value of that type."""
    if field in ("time_ns", "safety_revision"):
        return f"{field} + 1"
    if field == "parameters":
        return """'{"program":"P999"}'"""
    if field in ("prev_mac", "mac"):
        return f"(CASE WHEN {field} LIKE 'f%' THEN 'e' ELSE 'f' END) || substr({field}, 2)"
    return f"{field} || 'x'"


# --- layout and the happy path -------------------------------------------------------------


def test_ledger_paths_layout(tmp_path: Path) -> None:
    paths = ledger_paths(tmp_path)
    assert paths.db == tmp_path / "audit" / "ledger.sqlite3"
    assert paths.key == tmp_path / "audit" / "ledger.key"
    assert paths.head == tmp_path / "audit" / "ledger.head"


def test_intact_ledger_verifies(filled: LedgerPaths) -> None:
    report = verify(filled.db, filled.key, head_path=filled.head)
    assert report.ok
    assert report.entries == N
    assert report.first_bad_seq is None
    assert report.reason == "ok"


def test_head_defaults_to_next_to_the_key(filled: LedgerPaths) -> None:
    assert verify(filled.db, filled.key).ok


def test_empty_ledger_verifies(ledger: Ledger, paths: LedgerPaths) -> None:
    ledger.close()
    report = verify(paths.db, paths.key)
    assert (report.ok, report.entries) == (True, 0)


def test_append_returns_the_stored_record(
    ledger: Ledger, paths: LedgerPaths, sample_entry: Entry
) -> None:
    first = ledger.append(sample_entry(1))
    second = ledger.append(sample_entry(2))
    assert (first.seq, second.seq) == (1, 2)
    assert first.prev_mac == GENESIS_MAC
    assert second.prev_mac == first.mac
    assert second.time_ns > first.time_ns
    assert first.parameters == {"program": "P001", "comment": "ok to run", "speed_pct": 51}
    assert search(paths.db) == [first, second]


def test_append_is_visible_to_other_connections_before_close(
    ledger: Ledger, paths: LedgerPaths, sample_entry: Entry
) -> None:
    ledger.append(sample_entry(1))
    record = ledger.append(sample_entry(2))
    conn = sqlite3.connect(paths.db)
    try:
        assert conn.execute("SELECT max(seq) FROM ledger").fetchone() == (2,)
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)
        assert conn.execute("PRAGMA user_version").fetchone() == (1,)
    finally:
        conn.close()
    head = json.loads(paths.head.read_text())
    assert (head["seq"], head["mac"]) == (2, record.mac)
    assert verify(paths.db, paths.key).ok


def test_reopen_continues_the_chain(
    filled: LedgerPaths, clock: Callable[[], int], sample_entry: Entry
) -> None:
    with Ledger(filled.db, filled.key, clock) as ledger:
        record = ledger.append(sample_entry(11))
        assert ledger.statistics().entries == N + 1
    assert record.seq == N + 1
    assert verify(filled.db, filled.key).ok


def test_statistics(ledger: Ledger, sample_entry: Entry) -> None:
    assert ledger.statistics().entries == 0
    ledger.append_many(sample_entry(i) for i in range(1, 6))
    stats = ledger.statistics()
    assert (stats.entries, stats.last_seq) == (5, 5)
    assert stats.db_bytes > 0


def test_close_is_idempotent_and_append_after_close_fails(
    ledger: Ledger, sample_entry: Entry
) -> None:
    ledger.close()
    ledger.close()
    with pytest.raises(LedgerError, match="closed"):
        ledger.append(sample_entry(1))


def test_append_many_empty_is_a_no_op(ledger: Ledger) -> None:
    assert ledger.append_many([]) == []
    assert ledger.statistics().last_seq == 0


def test_rejected_entry_leaves_the_ledger_unchanged(
    ledger: Ledger, paths: LedgerPaths, sample_entry: Entry
) -> None:
    ledger.append(sample_entry(1))
    bad = replace(sample_entry(2), parameters={"speed": float("nan")})
    with pytest.raises(ValueError):
        ledger.append_many([sample_entry(3), bad])
    with pytest.raises(TypeError):
        ledger.append(replace(sample_entry(2), parameters={"when": object()}))
    with pytest.raises(TypeError):
        ledger.append(replace(sample_entry(2), safety_revision=True))
    with pytest.raises(ValueError, match="source"):
        ledger.append(replace(sample_entry(2), source=""))
    assert ledger.append(sample_entry(2)).seq == 2
    ledger.close()
    assert verify(paths.db, paths.key).ok


def test_parameters_round_trip_unicode_and_nesting(ledger: Ledger, paths: LedgerPaths) -> None:
    parameters = {"operator": "Jürgen Müller", "z": [1, 2.5, None], "a": {"nested": True}}
    entry = AuditEntry("login", "jürgen", parameters, "ok", "manual", 7)
    ledger.writer_for("web").append(entry)
    ledger.close()
    (record,) = search(paths.db)
    assert record.parameters == parameters
    assert verify(paths.db, paths.key).ok


def test_service_writer_stamps_its_own_source(ledger: Ledger, sample_entry: Entry) -> None:
    jobs = ledger.writer_for("jobs")
    assert jobs.append(sample_entry(1, source="gateways.plc")).source == "jobs"
    assert [r.source for r in jobs.append_many([sample_entry(2, source="web")])] == ["jobs"]
    with pytest.raises(ValueError):
        ledger.writer_for("")


def test_concurrent_appends_keep_one_chain(
    ledger: Ledger, paths: LedgerPaths, sample_entry: Entry
) -> None:
    def append_some(source: str) -> None:
        writer = ledger.writer_for(source)
        for i in range(25):
            writer.append(sample_entry(i))

    threads = [threading.Thread(target=append_some, args=(f"svc{n}",)) for n in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    ledger.close()
    report = verify(paths.db, paths.key)
    assert (report.ok, report.entries) == (True, 100)


def test_ten_thousand_entries_append_and_verify_quickly(
    ledger: Ledger, paths: LedgerPaths, sample_entry: Entry
) -> None:
    started = time.perf_counter()
    records = ledger.append_many(sample_entry(i) for i in range(10_000))
    appended = time.perf_counter()
    ledger.close()
    report = verify(paths.db, paths.key)
    verified = time.perf_counter()
    assert records[-1].seq == 10_000
    assert (report.ok, report.entries) == (True, 10_000)
    # Generous bound for slow CI; locally this is well under a second each.
    assert appended - started < 10
    assert verified - appended < 10


# --- tampering is detected and located ---------------------------------------------------------


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("seq", [1, N // 2, N])
def test_editing_any_field_of_any_row_names_that_row(
    filled: LedgerPaths, tamper: Tamper, seq: int, field: str
) -> None:
    tamper(filled.db, f"UPDATE ledger SET {field} = {_edit(field)} WHERE seq = {seq}")
    ok, bad_seq, reason = _verify(filled)
    assert not ok
    assert bad_seq == seq
    assert reason == "mac mismatch"


def test_whitespace_only_edit_of_parameters_is_detected(
    filled: LedgerPaths, tamper: Tamper
) -> None:
    tamper(filled.db, "UPDATE ledger SET parameters = replace(parameters, ':', ': ') WHERE seq = 3")
    assert _verify(filled) == (False, 3, "mac mismatch")


@pytest.mark.parametrize(
    ("deleted", "bad_seq", "reason"),
    [
        ("seq = 5", 5, "sequence gap: entry 5 missing"),
        ("seq BETWEEN 4 AND 6", 4, "sequence gap: entries 4-6 missing"),
        ("seq = 1", 1, "sequence gap: entry 1 missing"),
    ],
)
def test_deleting_rows_names_the_gap(
    filled: LedgerPaths, tamper: Tamper, deleted: str, bad_seq: int, reason: str
) -> None:
    tamper(filled.db, f"DELETE FROM ledger WHERE {deleted}")
    assert _verify(filled) == (False, bad_seq, reason)


def test_deleting_the_tail_is_detected(filled: LedgerPaths, tamper: Tamper) -> None:
    tamper(filled.db, f"DELETE FROM ledger WHERE seq > {N - 2}")
    report = verify(filled.db, filled.key)
    assert (report.ok, report.first_bad_seq) == (False, N - 1)
    assert report.reason == f"tail truncated: head says {N}, ledger ends at {N - 2}"
    assert report.entries == N - 2


def test_deleting_every_row_is_detected(filled: LedgerPaths, tamper: Tamper) -> None:
    tamper(filled.db, "DELETE FROM ledger")
    assert _verify(filled) == (False, 1, f"tail truncated: head says {N}, ledger ends at 0")


def test_deleting_the_database_is_detected(filled: LedgerPaths) -> None:
    filled.db.unlink()
    assert _verify(filled) == (False, 1, f"ledger missing: head says {N} entries")


def test_reordering_rows_is_detected(filled: LedgerPaths, tamper: Tamper) -> None:
    tamper(
        filled.db,
        "UPDATE ledger SET seq = -1 WHERE seq = 3",
        "UPDATE ledger SET seq = 3 WHERE seq = 7",
        "UPDATE ledger SET seq = 7 WHERE seq = -1",
    )
    assert _verify(filled) == (False, 3, "mac mismatch")


def test_appending_a_forged_row_is_detected(filled: LedgerPaths, tamper: Tamper) -> None:
    # An attacker without the key copies the last row's shape and chains it by hand.
    tamper(
        filled.db,
        f"INSERT INTO ledger SELECT seq + 1, time_ns, source, 'plc.command.start', person,"
        f" parameters, result, cell_mode, safety_revision, approval_id, mac, mac"
        f" FROM ledger WHERE seq = {N}",
    )
    assert _verify(filled) == (False, N + 1, "mac mismatch")


def test_splicing_a_genuine_row_from_another_ledger_breaks_the_chain(
    tmp_path: Path, clock: Callable[[], int], sample_entry: Entry, tamper: Tamper
) -> None:
    # Two ledgers sharing one key: each row carries a valid MAC, but not in the other's chain.
    key = tmp_path / "shared.key"
    ledgers = [tmp_path / "a.sqlite3", tmp_path / "b.sqlite3"]
    for n, db in enumerate(ledgers):
        with Ledger(db, key, clock, head_path=db.with_suffix(".head")) as ledger:
            ledger.append_many(sample_entry(i + 100 * n) for i in range(1, 6))
    tamper(
        ledgers[1],
        f"ATTACH '{ledgers[0]}' AS a",
        "DELETE FROM ledger WHERE seq = 3",
        "INSERT INTO ledger SELECT * FROM a.ledger WHERE seq = 3",
    )
    report = verify(ledgers[1], key, head_path=ledgers[1].with_suffix(".head"))
    assert (report.ok, report.first_bad_seq) == (False, 3)
    assert report.reason == "chain broken: prev_mac does not match entry 2"


def test_swapping_in_another_ledger_is_detected_by_the_head(
    tmp_path: Path, clock: Callable[[], int], sample_entry: Entry
) -> None:
    key = tmp_path / "shared.key"
    real, other = tmp_path / "real.sqlite3", tmp_path / "other.sqlite3"
    with Ledger(real, key, clock, head_path=tmp_path / "real.head") as ledger:
        ledger.append_many(sample_entry(i) for i in range(1, 4))
    with Ledger(other, key, clock, head_path=tmp_path / "other.head") as ledger:
        ledger.append_many(sample_entry(i + 50) for i in range(1, 6))
    report = verify(other, key, head_path=tmp_path / "real.head")
    assert (report.ok, report.first_bad_seq) == (False, 3)
    assert report.reason.startswith("head mismatch")


def test_changing_the_key_fails(filled: LedgerPaths) -> None:
    filled.key.unlink()
    fd = os.open(filled.key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.write(fd, os.urandom(32))
    os.close(fd)
    ok, bad_seq, reason = _verify(filled)
    assert (ok, bad_seq) == (False, 1)
    assert reason.startswith("mac mismatch")
    assert "wrong key" in reason


def test_missing_head_file_fails(filled: LedgerPaths) -> None:
    filled.head.unlink()
    assert _verify(filled) == (False, None, "head file missing")


def test_forged_head_file_fails(filled: LedgerPaths, tamper: Tamper) -> None:
    # Truncate, then point the head at the new last row: the head's own MAC gives it away.
    tamper(filled.db, f"DELETE FROM ledger WHERE seq > {N - 2}")
    head = json.loads(filled.head.read_text())
    conn = sqlite3.connect(filled.db)
    (mac,) = conn.execute(f"SELECT mac FROM ledger WHERE seq = {N - 2}").fetchone()
    conn.close()
    filled.head.write_text(json.dumps({**head, "seq": N - 2, "mac": mac}))
    ok, bad_seq, reason = _verify(filled)
    assert (ok, bad_seq) == (False, None)
    assert reason.startswith("head file MAC mismatch")


def test_garbage_head_file_fails(filled: LedgerPaths) -> None:
    filled.head.write_text("[1, 2")
    assert _verify(filled) == (False, None, "head file corrupt")


def test_a_head_behind_the_end_is_accepted_and_caught_up(
    ledger: Ledger, paths: LedgerPaths, clock: Callable[[], int], sample_entry: Entry
) -> None:
    # A crash between the database commit and the head update leaves the head one step behind.
    ledger.append_many(sample_entry(i) for i in range(1, 4))
    old_head = paths.head.read_bytes()
    ledger.append(sample_entry(4))
    ledger.close()
    paths.head.write_bytes(old_head)
    assert _verify(paths) == (True, None, "ok")
    with Ledger(paths.db, paths.key, clock) as reopened:
        assert reopened.statistics().last_seq == 4
    assert json.loads(paths.head.read_text())["seq"] == 4


def test_corrupt_database_fails_without_raising(filled: LedgerPaths) -> None:
    for suffix in ("-wal", "-shm"):
        Path(f"{filled.db}{suffix}").unlink(missing_ok=True)
    filled.db.write_bytes(b"not a database at all" * 100)
    ok, _, reason = _verify(filled)
    assert not ok
    assert reason.startswith("database unreadable")


# --- the writer refuses to extend a damaged ledger -------------------------------------------


def test_writer_refuses_a_truncated_ledger_and_keeps_the_evidence(
    filled: LedgerPaths, tamper: Tamper, clock: Callable[[], int]
) -> None:
    tamper(filled.db, f"DELETE FROM ledger WHERE seq > {N - 2}")
    head_before = filled.head.read_bytes()
    with pytest.raises(LedgerIntegrityError, match="tail truncated") as caught:
        Ledger(filled.db, filled.key, clock)
    assert caught.value.report.first_bad_seq == N - 1
    assert filled.head.read_bytes() == head_before
    assert not _verify(filled)[0]


def test_writer_refuses_an_edited_last_row(
    filled: LedgerPaths, tamper: Tamper, clock: Callable[[], int]
) -> None:
    tamper(filled.db, f"UPDATE ledger SET result = 'ok' WHERE seq = {N}")
    with pytest.raises(LedgerIntegrityError, match="mac mismatch"):
        Ledger(filled.db, filled.key, clock)


def test_writer_refuses_a_missing_head(filled: LedgerPaths, clock: Callable[[], int]) -> None:
    filled.head.unlink()
    with pytest.raises(LedgerIntegrityError, match="head file missing"):
        Ledger(filled.db, filled.key, clock)


def test_append_only_triggers_stop_accidental_edits(filled: LedgerPaths) -> None:
    conn = sqlite3.connect(filled.db)
    try:
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            conn.execute("DELETE FROM ledger WHERE seq = 1")
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            conn.execute("UPDATE ledger SET person = 'x'")
    finally:
        conn.close()


def test_second_writer_is_refused(ledger: Ledger, paths: LedgerPaths) -> None:
    with pytest.raises(LedgerLockedError):
        Ledger(paths.db, paths.key, lambda: 0)
    ledger.close()
    Ledger(paths.db, paths.key, lambda: 0).close()


def test_newer_schema_is_refused(filled: LedgerPaths, clock: Callable[[], int]) -> None:
    conn = sqlite3.connect(filled.db)
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    with pytest.raises(LedgerError, match="newer"):
        Ledger(filled.db, filled.key, clock)
    with pytest.raises(LedgerError, match="newer"):
        verify(filled.db, filled.key)


# --- the key file ----------------------------------------------------------------------------


def test_key_is_created_0600_even_with_a_permissive_umask(
    paths: LedgerPaths, clock: Callable[[], int]
) -> None:
    old_umask = os.umask(0)
    try:
        Ledger(paths.db, paths.key, clock).close()
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(paths.key.stat().st_mode) == 0o600
    assert len(paths.key.read_bytes()) == 32
    assert stat.S_IMODE(paths.key.parent.stat().st_mode) == 0o700


def test_key_readable_by_others_is_refused(filled: LedgerPaths, clock: Callable[[], int]) -> None:
    filled.key.chmod(0o644)
    with pytest.raises(KeyFileError, match="0644"):
        Ledger(filled.db, filled.key, clock)
    with pytest.raises(KeyFileError, match="0644"):
        verify(filled.db, filled.key)


def test_owner_only_read_only_key_is_accepted(filled: LedgerPaths) -> None:
    filled.key.chmod(0o400)
    assert verify(filled.db, filled.key).ok


def test_missing_key_with_existing_entries_is_refused(
    filled: LedgerPaths, clock: Callable[[], int]
) -> None:
    filled.key.unlink()
    with pytest.raises(KeyFileError, match="missing"):
        Ledger(filled.db, filled.key, clock)
    assert not filled.key.exists()
    with pytest.raises(KeyFileError, match="missing"):
        verify(filled.db, filled.key)


def test_key_of_the_wrong_length_is_refused(filled: LedgerPaths, clock: Callable[[], int]) -> None:
    filled.key.write_bytes(b"short")
    with pytest.raises(KeyFileError, match="32 bytes"):
        Ledger(filled.db, filled.key, clock)


def test_verify_of_a_missing_database_raises(paths: LedgerPaths) -> None:
    with pytest.raises(LedgerNotFoundError):
        verify(paths.db, paths.key)


# --- search ---------------------------------------------------------------------------------


def test_search_filters(filled: LedgerPaths) -> None:
    everything = search(filled.db, limit=1000)
    assert [r.seq for r in everything] == list(range(1, N + 1))
    assert all(r.person == "operator1" for r in search(filled.db, person="operator1"))
    assert {r.seq for r in search(filled.db, person="operator1")} == {1, 4, 7, 10}
    assert {r.seq for r in search(filled.db, action_prefix="approval.")} == {1, 3, 5, 7, 9}
    assert search(filled.db, action_prefix="approval.*") == []
    assert len(search(filled.db, source="approval")) == N
    assert search(filled.db, source="web") == []
    window = search(filled.db, start_ns=everything[2].time_ns, end_ns=everything[5].time_ns)
    assert [r.seq for r in window] == [3, 4, 5]


def test_search_paging_and_order(filled: LedgerPaths) -> None:
    newest = search(filled.db, newest_first=True, limit=3)
    assert [r.seq for r in newest] == [10, 9, 8]
    assert [r.seq for r in search(filled.db, newest_first=True, limit=3, offset=3)] == [7, 6, 5]
    assert [r.seq for r in search(filled.db, limit=2, offset=N - 1)] == [N]
    with pytest.raises(ValueError):
        search(filled.db, limit=-1)


def test_search_of_a_missing_database_raises(paths: LedgerPaths) -> None:
    with pytest.raises(LedgerNotFoundError):
        search(paths.db)
