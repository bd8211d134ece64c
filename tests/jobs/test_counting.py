"""The counting rule on its own: a job's share of a program run is what the PLC's counters say,
from the run's START (which reset them) until the robot reads stopped after the job let go."""

from __future__ import annotations

import dataclasses

from cell import CellStatus
from jobs._counting import (
    NOTHING,
    START_SETTLE_S,
    Counted,
    CounterMark,
    RunCounters,
    Tally,
    count,
    settle_left_s,
)
from tests.jobs.conftest import cell_status

S = 1_000_000_000  # one second in ns
SENT = 10 * S  # the run's START went out at 10 s
BEFORE = RunCounters(9, 8, 1)  # what the PLC read just before that: the previous run's


def reading(
    cycles: int = 0, good: int = 0, bad: int = 0, *, at_s: float = 11, running: bool = True
) -> CellStatus:
    """A known reading, read at `at_s`."""
    return cell_status(
        1, cycles=cycles, good=good, bad=bad, running=running, read_at_ns=int(at_s * S)
    )


UNKNOWN = cell_status(2, known=False)


def awaiting(
    before: RunCounters | None = BEFORE,
    *,
    confirmed_at_ns: int | None = None,
    released_at_ns: int | None = None,
) -> Tally:
    """A run whose START went out at SENT; the PLC read `before` just before."""
    mark = CounterMark("A-1", started=False, counters=before)
    return Tally("J-1", 1, mark, SENT, confirmed_at_ns, released_at_ns)


def started(
    cycles: int, good: int = 0, bad: int = 0, *, released_at_ns: int | None = None
) -> Tally:
    """A run whose START has shown, counted up to these counters."""
    mark = CounterMark("A-1", started=True, counters=RunCounters(cycles, good, bad))
    return Tally("J-1", 1, mark, SENT, released_at_ns=released_at_ns)


def run_through(tally: Tally, *readings: CellStatus, now_s: float = 20) -> tuple[Tally, Counted]:
    """Apply readings in order; the last result and the total added."""
    total = NOTHING
    result = Counted(tally, NOTHING, closed=False, went_back=False)
    for status in readings:
        result = count(tally, status, int(now_s * S))
        total = total + result.added
        tally = result.tally
    return tally, dataclasses.replace(result, added=total)


def test_the_previous_runs_counters_count_nothing_until_the_start_shows() -> None:
    # Read before the START went out, and unchanged since: the last run's counters.
    stale = reading(9, 8, 1, at_s=9, running=False)
    result = count(awaiting(), stale, 11 * S)
    assert (result.added, result.tally.mark.started, result.closed) == (NOTHING, False, False)

    moving = reading(0, 0, 0, at_s=10.05)  # the robot runs: the START reset the counters
    result = count(awaiting(), moving, 11 * S)
    assert result.tally.mark == CounterMark("A-1", started=True, counters=RunCounters())
    result = count(result.tally, reading(2, 3, 1), 12 * S)
    assert result.added == RunCounters(2, 3, 1)


def test_a_moving_reading_read_before_the_start_is_not_the_runs() -> None:
    result = count(awaiting(), reading(9, 8, 1, at_s=9.9), 11 * S)
    assert not result.tally.mark.started
    assert result.added == NOTHING


def test_counters_read_at_the_first_sight_of_the_run_count_whole() -> None:
    # The first reading of the run may already show cycles (a slow poll); all of them are its.
    result = count(awaiting(), reading(40_000, 40_000, 3, at_s=10.5), 11 * S)
    assert (result.added, result.went_back) == (RunCounters(40_000, 40_000, 3), False)


def test_any_reading_after_the_start_was_acknowledged_is_the_runs() -> None:
    # Started and stopped again between two polls: it never read as moving.
    tally = awaiting(confirmed_at_ns=10 * S + 200)
    result = count(tally, reading(1, 1, 0, at_s=10.5, running=False), 11 * S)
    assert result.tally.mark.started and result.added == RunCounters(1, 1, 0)


def test_counters_that_differ_from_those_before_the_start_prove_it() -> None:
    result = count(awaiting(RunCounters(9, 8, 1)), reading(1, 1, at_s=10.5, running=False), 0)
    assert result.added == RunCounters(1, 1, 0)
    unknown_before = awaiting(before=None)
    result = count(unknown_before, reading(1, 1, at_s=10.5, running=False), 0)
    assert result.added == NOTHING and not result.tally.mark.started


def test_an_unknown_reading_counts_nothing_and_resets_nothing() -> None:
    tally, result = run_through(started(5, 5), UNKNOWN, reading(5, 5), reading(6, 6))
    assert result.added == RunCounters(1, 1, 0)  # not 6: the zeros were no reset
    assert tally.mark.counters == RunCounters(6, 6, 0)
    result = count(started(5, 5, released_at_ns=SENT), UNKNOWN, 99 * S)
    assert not result.closed  # unknown is never "stopped"


def test_a_16_bit_wrap_is_an_advance() -> None:
    _, result = run_through(started(65_534, 65_530, 65_535), reading(3, 2, 1))
    assert result.added == RunCounters(5, 8, 2)
    assert not result.went_back


def test_counters_that_go_back_without_a_start_count_nothing_and_are_followed() -> None:
    # A START from the cell's own panel, or a PLC restart: not one of the run's advances.
    result = count(started(900), reading(2), 0)
    assert (result.added, result.went_back) == (NOTHING, True)
    result = count(result.tally, reading(5), 0)
    assert (result.added, result.went_back) == (RunCounters(3), False)


def test_a_run_the_job_still_runs_stays_open_when_it_reads_stopped() -> None:
    result = count(started(3), reading(3, running=False), 0)
    assert not result.closed  # a program that stops on its own is the sequencer's to judge


def test_a_released_run_counts_on_until_the_robot_reads_stopped() -> None:
    tally = started(3, 3, released_at_ns=12 * S)  # e.g. suspended by a safety trip at 12 s
    tally, result = run_through(tally, reading(4, 4), reading(5, 5, 1))
    assert (result.added, result.closed) == (RunCounters(2, 2, 1), False)
    result = count(tally, reading(6, 5, 1, running=False), 0)
    assert (result.added, result.closed) == (RunCounters(1, 0, 0), True)
    assert result.tally.mark.counters == RunCounters(6, 5, 1)


def test_a_released_run_closes_on_a_stopped_reading_read_before_the_release() -> None:
    # The trip and the stop show in the same poll, before the job is suspended; the status does
    # not change again, so its read stays earlier than the release.
    result = count(started(3, released_at_ns=12 * S), reading(3, at_s=11.9, running=False), 0)
    assert result.closed


def test_a_released_run_whose_start_never_showed_closes_on_a_later_stopped_reading() -> None:
    tally = awaiting(released_at_ns=12 * S)  # the run was refused
    stale = reading(9, 8, 1, at_s=9, running=False)
    assert not count(tally, stale, 12 * S).closed
    assert settle_left_s(tally, 12 * S) == START_SETTLE_S
    after_settle = count(tally, stale, 12 * S + int(START_SETTLE_S * S))
    assert after_settle.closed and after_settle.added == NOTHING
    fresh = reading(9, 8, 1, at_s=12.1, running=False)
    assert count(tally, fresh, 12 * S).closed
    assert not count(tally, reading(9, 8, 1, at_s=9.9), 99 * S).closed  # moving: wait
    assert settle_left_s(started(1, released_at_ns=12 * S), 12 * S) is None


def test_after_a_restart_the_first_known_reading_adds_what_the_plc_did_since_the_mark() -> None:
    mark = CounterMark("A-1", started=True, counters=RunCounters(4, 4, 0))
    recovered = Tally("J-1", 1, mark, released_at_ns=50 * S)  # no times from before the restart
    tally, result = run_through(recovered, UNKNOWN, reading(7, 6, 1, at_s=40))
    assert (result.added, result.closed) == (RunCounters(3, 2, 1), False)  # still moving
    result = count(tally, reading(8, 7, 1, at_s=51, running=False), 0)
    assert (result.added, result.closed) == (RunCounters(1, 1, 0), True)


def test_after_a_restart_an_awaiting_run_that_started_is_counted_whole() -> None:
    mark = CounterMark("A-1", started=False, counters=RunCounters(9, 8, 1))
    recovered = Tally("J-1", 1, mark, released_at_ns=50 * S)
    result = count(recovered, reading(2, 2, 0, at_s=45, running=False), 50 * S)
    assert (result.added, result.closed) == (RunCounters(2, 2, 0), True)
    result = count(recovered, reading(9, 8, 1, at_s=5, running=False), 50 * S)
    assert (result.added, result.closed) == (NOTHING, False)  # not yet: it may still show
