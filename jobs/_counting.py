"""Counting a job's runs and parts from the PLC's own counters: a pure rule, no I/O, no clock.

The PLC counts CYCLE_COUNT, PARTS_GOOD and PARTS_BAD for the current program run and resets them
to 0 at every START, nowhere else (DESIGN §4.1). Every START of a job's program run is one the
jobs service sent itself, through the lease of an approval it asked for, so between two STARTs
the counters are that one run's, and a job's runs and parts are, exactly, the sum over its runs
of what the counters read when each run ended:

- a reading counts only when it is `known` (a trusted image). An unknown one (link down,
  corrupt image, a PLC gateway that restarts; its fields read 0) is neither a count nor a reset;
- until a reading proves that the run's START was carried out, the counters may still be the
  previous run's and count nothing (the START then reset them to 0); from then on each reading
  adds what the counters advanced since the last one counted (the mark), 16 bits wide, so a
  wrap is an advance;
- the run stays open after the job stops running it (a safety trip, a lost lease, a stop, a
  restart) until the PLC positively reports the robot stopped: a known reading of the run that
  shows it not moving. The cycles the PLC finished meanwhile are the job's as well.

The mark is what a restart of the jobs service needs. It is kept with the job in the store, in
the same transaction as the counts, so after a restart the first known reading adds what the
PLC did since the mark: no START can have come in between, because the next one for the cell
needs an approval that the jobs service asks for itself, and only once this run is closed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cell import CellStatus

_U16 = 0xFFFF
# A 16-bit counter that "advanced" this far since the mark went back instead: the PLC reset it
# without a START of this run (a PLC restart, a START from the cell's own panel).
_WENT_BACK = 0x8000
# An awaiting run whose START never showed: once nothing more is wanted of it and the robot has
# read as stopped for this long, the START did not happen (or did and counted nothing).
START_SETTLE_S = 1.0
_START_SETTLE_NS = int(START_SETTLE_S * 1e9)


@dataclass(frozen=True, slots=True)
class RunCounters:
    """CYCLE_COUNT, PARTS_GOOD and PARTS_BAD: as a reading shows them, or what they added."""

    cycles: int = 0
    good: int = 0
    bad: int = 0

    @classmethod
    def of(cls, status: CellStatus) -> RunCounters:
        """The counters a cell status reading shows."""
        return cls(status.cycle_count, status.parts_good, status.parts_bad)

    def advance_since(self, earlier: RunCounters) -> RunCounters | None:
        """How far the counters advanced from `earlier` to these, 16 bits wide (a wrap is an
        advance); None when any of them went back."""
        deltas = (
            (self.cycles - earlier.cycles) & _U16,
            (self.good - earlier.good) & _U16,
            (self.bad - earlier.bad) & _U16,
        )
        if any(delta >= _WENT_BACK for delta in deltas):
            return None
        return RunCounters(*deltas)

    def __add__(self, other: RunCounters) -> RunCounters:
        return RunCounters(self.cycles + other.cycles, self.good + other.good, self.bad + other.bad)

    def __bool__(self) -> bool:
        return bool(self.cycles or self.good or self.bad)


NOTHING = RunCounters()


@dataclass(frozen=True, slots=True)
class CounterMark:
    """What the job store keeps of a job's open program run, with its counts."""

    run_id: str  # the approval whose lease STARTs the run: one lease, one START
    # Whether a reading has shown the START carried out: the counters are then the run's.
    started: bool
    # Started: the counters as last counted. Not yet: as the PLC read just before the START
    # went out (a different reading later proves the START), None when that was not known.
    counters: RunCounters | None


@dataclass(frozen=True, slots=True)
class Tally:
    """An open program run being counted: its mark, and what this process knows of its START.

    Times are CLOCK_MONOTONIC, compared with `CellStatus.read_at_mono_ns` (the read a status's
    fields were first seen in). A tally recovered after a restart has no times: its START, if
    any, went out before this process began, so every reading now is later than it.
    """

    job_order_id: str
    job_seq: int  # the job's row in the store: ids of cancelled jobs can be reused
    mark: CounterMark
    sent_at_ns: int | None = None  # when its START went out: a moving reading later is the run's
    confirmed_at_ns: int | None = None  # when the run came back accepted: any later read is its
    # Since when nothing more is wanted of the run (the job was suspended, stopped, ended): from
    # then on a stopped reading closes it.
    released_at_ns: int | None = None


@dataclass(frozen=True, slots=True)
class Counted:
    """What one reading does to a tally."""

    tally: Tally  # the tally after the reading
    added: RunCounters  # to add to the job's runs completed and parts good and bad
    closed: bool  # the run is over: its mark goes, nothing more is counted for it
    went_back: bool  # the counters went back without a START of the run: re-based, not counted


def count(tally: Tally, status: CellStatus, now_ns: int) -> Counted:
    """Apply one cell status reading to an open program run."""
    if not status.known:
        return Counted(tally, NOTHING, closed=False, went_back=False)
    counters = RunCounters.of(status)
    mark = tally.mark
    advance: RunCounters | None
    if mark.started:
        assert mark.counters is not None
        advance = counters.advance_since(mark.counters)
    elif _proves_start(tally, status, counters):
        advance = counters  # the START reset them to 0: all they show is the run's
    else:
        return Counted(tally, NOTHING, _over_unstarted(tally, status, now_ns), False)
    marked = CounterMark(mark.run_id, started=True, counters=counters)
    closed = tally.released_at_ns is not None and not status.moving
    after = dataclasses.replace(tally, mark=marked)
    return Counted(after, advance or NOTHING, closed, went_back=advance is None)


def settle_left_s(tally: Tally, now_ns: int) -> float | None:
    """How long until an awaiting run may close by time alone; None when time does not help."""
    if tally.mark.started or tally.released_at_ns is None:
        return None
    return max(0.0, (tally.released_at_ns + _START_SETTLE_NS - now_ns) / 1e9)


def _read_since(status: CellStatus, since_ns: int | None) -> bool:
    return since_ns is None or status.read_at_mono_ns >= since_ns


def _proves_start(tally: Tally, status: CellStatus, counters: RunCounters) -> bool:
    """Whether a known reading shows the run's START carried out (the counters are the run's).

    Before its START the robot was idle (the PLC starts nothing that moves) with the previous
    run's counters frozen; so a moving reading read after the START went out, any reading read
    after the START was acknowledged, or counters that differ from those before it, are later.
    """
    if status.moving and _read_since(status, tally.sent_at_ns):
        return True
    confirmed = tally.confirmed_at_ns
    if confirmed is not None and status.read_at_mono_ns > confirmed:
        return True
    before = tally.mark.counters
    return before is not None and counters != before and _read_since(status, tally.sent_at_ns)


def _over_unstarted(tally: Tally, status: CellStatus, now_ns: int) -> bool:
    """Whether a run whose START never showed is over: released, and the robot stopped in a
    reading after that or for START_SETTLE_S since (an unchanged status keeps its old read)."""
    released = tally.released_at_ns
    if released is None or status.moving:
        return False
    return status.read_at_mono_ns >= released or now_ns - released >= _START_SETTLE_NS
