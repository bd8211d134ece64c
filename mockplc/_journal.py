"""The journal of every command the mock PLC executed, stamped with the host's clocks.

The cell reports what it did (`CommandRecord`); this keeps the newest entries, numbered with a
running index that goes on counting past the bound, so a reader can tell when it missed some.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass

from mockplc._cell import CommandRecord
from mockplc._registers import Command

JOURNAL_CAPACITY = 10_000
# How many of the newest entries `status` shows.
STATUS_JOURNAL_ENTRIES = 50


@dataclass(frozen=True, slots=True)
class JournalEntry:
    """One executed command with its running index and when the PLC executed it."""

    index: int
    record: CommandRecord
    wall_time_ns: int
    # CLOCK_MONOTONIC (the PLC's scan clock), comparable with time.monotonic_ns() on the host.
    monotonic_ns: int

    @property
    def command_name(self) -> str | None:
        """START, STOP, ...; None for a code the map does not define."""
        try:
            return Command(self.record.command).name
        except ValueError:
            return None

    def to_json(self) -> dict[str, object]:
        """The entry as the control protocol and `journal` print it."""
        record = self.record
        counters = record.counters_before
        return {
            "index": self.index,
            "source": record.source.value,
            "seq": record.seq,
            "command": record.command,
            "command_name": self.command_name,
            "program": record.program,
            "result": record.result.name,
            "mode_before": record.mode_before.name,
            "mode_after": record.mode_after.name,
            "counters_before": None
            if counters is None
            else {
                "cycle_count": counters.cycle_count,
                "parts_good": counters.parts_good,
                "parts_bad": counters.parts_bad,
            },
            "wall_time_ns": self.wall_time_ns,
            "monotonic_ns": self.monotonic_ns,
        }


class CommandJournal:
    """The newest `capacity` entries; older ones are dropped, the index keeps counting."""

    def __init__(self, capacity: int = JOURNAL_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError("the journal must hold at least one entry")
        self._entries: deque[JournalEntry] = deque(maxlen=capacity)
        self._total = 0

    @property
    def total(self) -> int:
        """How many entries were ever recorded: the index of the newest, 0 when none."""
        return self._total

    def record(
        self, record: CommandRecord, *, wall_time_ns: int, monotonic_ns: int
    ) -> JournalEntry:
        """Append one executed command; returns its entry."""
        self._total += 1
        entry = JournalEntry(self._total, record, wall_time_ns, monotonic_ns)
        self._entries.append(entry)
        return entry

    def since(self, index: int) -> tuple[JournalEntry, ...]:
        """The kept entries with an index above `index`, oldest first."""
        # Indexes are consecutive, so the wanted entries are the newest `total - index`.
        wanted = max(0, min(self._total - index, len(self._entries)))
        newest_first = tuple(itertools.islice(reversed(self._entries), wanted))
        return newest_first[::-1]

    def newest(self, count: int) -> tuple[JournalEntry, ...]:
        """The newest `count` entries, oldest first."""
        return self.since(self._total - count)
