"""The command journal: running index, bounded memory, and the JSON a reader gets."""

from __future__ import annotations

import pytest

from mockplc import (
    Command,
    CommandJournal,
    CommandRecord,
    CommandResult,
    CommandSource,
    RobotMode,
    RunCounters,
)

STOP = CommandRecord(
    CommandSource.SUPERVISOR, Command.STOP, CommandResult.OK, RobotMode.IDLE, RobotMode.IDLE, seq=9
)


def fill(journal: CommandJournal, count: int) -> None:
    for n in range(count):
        journal.record(STOP, wall_time_ns=n, monotonic_ns=n)


def test_index_runs_on_past_the_bound_so_a_reader_sees_what_it_missed() -> None:
    journal = CommandJournal(capacity=3)
    fill(journal, 5)
    assert journal.total == 5
    assert [entry.index for entry in journal.since(0)] == [3, 4, 5]  # 1 and 2 were dropped
    assert [entry.index for entry in journal.since(3)] == [4, 5]
    assert journal.since(5) == ()
    assert journal.since(99) == ()
    assert [entry.index for entry in journal.newest(2)] == [4, 5]
    assert [entry.index for entry in journal.newest(50)] == [3, 4, 5]


def test_the_default_bound_keeps_the_newest_ten_thousand() -> None:
    journal = CommandJournal()
    fill(journal, 10_005)
    kept = journal.since(0)
    assert len(kept) == 10_000
    assert (kept[0].index, kept[-1].index) == (6, 10_005)
    assert kept[-1].wall_time_ns == 10_004


def test_an_empty_journal() -> None:
    journal = CommandJournal()
    assert journal.total == 0 and journal.since(0) == () and journal.newest(50) == ()
    with pytest.raises(ValueError, match="at least one entry"):
        CommandJournal(capacity=0)


def test_entry_json_names_every_field() -> None:
    journal = CommandJournal()
    start = CommandRecord(
        CommandSource.LOCAL,
        Command.START,
        CommandResult.OK,
        RobotMode.IDLE,
        RobotMode.RUNNING,
        program=4,
        counters_before=RunCounters(7, 12, 2),
    )
    entry = journal.record(start, wall_time_ns=1_700_000_000_000_000_000, monotonic_ns=42)
    assert entry.to_json() == {
        "index": 1,
        "source": "local",
        "seq": None,
        "command": 1,
        "command_name": "START",
        "program": 4,
        "result": "OK",
        "mode_before": "IDLE",
        "mode_after": "RUNNING",
        "counters_before": {"cycle_count": 7, "parts_good": 12, "parts_bad": 2},
        "wall_time_ns": 1_700_000_000_000_000_000,
        "monotonic_ns": 42,
    }
    unknown = CommandRecord(
        CommandSource.SUPERVISOR,
        99,
        CommandResult.INVALID,
        RobotMode.IDLE,
        RobotMode.IDLE,
        seq=3,
    )
    shown = journal.record(unknown, wall_time_ns=0, monotonic_ns=0).to_json()
    assert (shown["command"], shown["command_name"], shown["program"]) == (99, None, None)
    assert shown["counters_before"] is None and shown["index"] == 2
