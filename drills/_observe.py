"""What the observers saw during one drill: timestamped samples per channel and the timeline.

Observers live as long as the cell connection; each drill gets a `DrillRecord` of its own whose
clock starts at the drill's start (`t_ms`). The last value of every channel is carried into the
next record as its sample at t_ms = 0, so a drill always knows the state it started from.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol

from drills._results import Lane, TimelineEvent

# Channels: the latest value of a state (`status`, `jobs`, `approvals`, `alarms`, `mock`) or
# one sample per entry seen (`journal`, `opcua`, `ledger`).
STATE_CHANNELS = ("status", "jobs", "approvals", "alarms", "mock")
ENTRY_CHANNELS = ("journal", "opcua", "ledger")


class Clock(Protocol):
    """Monotonic and wall time, injected so the judging can be tested without sleeping."""

    def monotonic_ns(self) -> int:
        """CLOCK_MONOTONIC, the clock of the mock's journal stamps."""
        ...

    def wall_ns(self) -> int:
        """Wall-clock time, ns since the epoch."""
        ...


class SystemClock:
    """The host's clocks."""

    def monotonic_ns(self) -> int:
        """CLOCK_MONOTONIC."""
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        """Wall-clock time."""
        return time.time_ns()


@dataclass(frozen=True, slots=True)
class Sample:
    """One observation: what a channel read at `t_ms`."""

    t_ms: float
    value: Any


@dataclass
class DrillRecord:
    """One drill's observations and timeline."""

    clock: Clock
    t0_ns: int
    wall0_ns: int
    channels: dict[str, list[Sample]] = field(default_factory=dict)
    timeline: list[TimelineEvent] = field(default_factory=list)
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    # The start of the window a `no_command` is judged over (set by the judge).
    window_ms: float = 0.0

    def t_ms(self, at_ns: int | None = None) -> float:
        """Milliseconds since the drill began (now, or at a monotonic stamp)."""
        ns = self.clock.monotonic_ns() if at_ns is None else at_ns
        return round((ns - self.t0_ns) / 1e6, 1)

    def add(self, channel: str, value: Any, at_ns: int | None = None) -> None:
        """Append a sample (kept in time order) and wake whoever waits for one."""
        samples = self.channels.setdefault(channel, [])
        sample = Sample(self.t_ms(at_ns), value)
        if samples and samples[-1].t_ms > sample.t_ms:
            bisect.insort(samples, sample, key=lambda s: s.t_ms)
        else:
            samples.append(sample)
        self.changed.set()

    def note(
        self, lane: Lane, label: str, detail: dict[str, Any] | None = None, at_ns: int | None = None
    ) -> None:
        """Put an event on the timeline."""
        self.timeline.append(TimelineEvent(self.t_ms(at_ns), lane, label, detail or {}))

    def samples(self, channel: str) -> list[Sample]:
        """Every sample of a channel, oldest first."""
        return self.channels.get(channel, [])

    def value_at(self, channel: str, t_ms: float) -> Any:
        """A state channel's value as it stood at `t_ms` (None before its first sample)."""
        samples = self.samples(channel)
        i = bisect.bisect_right(samples, t_ms, key=lambda s: s.t_ms)
        return samples[i - 1].value if i else None

    def entries_between(self, channel: str, from_ms: float, to_ms: float) -> list[Any]:
        """An entry channel's values with from_ms <= t_ms <= to_ms."""
        return [s.value for s in self.samples(channel) if from_ms <= s.t_ms <= to_ms]

    def times(self, channels: tuple[str, ...], from_ms: float, to_ms: float) -> Iterator[float]:
        """The sample times of those channels within [from_ms, to_ms], in order."""
        found = {s.t_ms for ch in channels for s in self.samples(ch) if from_ms <= s.t_ms <= to_ms}
        return iter(sorted(found))

    async def wait_change(self, timeout_s: float) -> None:
        """Until a sample arrives after the last `changed.clear()`, or the timeout."""
        if timeout_s <= 0:
            return
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await self.changed.wait()

    def sorted_timeline(self) -> tuple[TimelineEvent, ...]:
        """The timeline in time order."""
        return tuple(sorted(self.timeline, key=lambda e: e.t_ms))


class Recorder:
    """Where the observers write: the current drill's record, and each channel's last value."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._last: dict[str, Any] = {}
        self.record = DrillRecord(clock, clock.monotonic_ns(), clock.wall_ns())

    def begin(self) -> DrillRecord:
        """A new record for a drill starting now, seeded with every state channel's value."""
        record = DrillRecord(self.clock, self.clock.monotonic_ns(), self.clock.wall_ns())
        for channel, value in self._last.items():
            record.add(channel, value, record.t0_ns)
        self.record = record
        return record

    def last(self, channel: str) -> Any:
        """A state channel's newest value (None before the first)."""
        return self._last.get(channel)

    def set(self, channel: str, value: Any, at_ns: int | None = None) -> None:
        """A state channel's new value (recorded only when it changed)."""
        if channel in self._last and self._last[channel] == value:
            return
        self._last[channel] = value
        self.record.add(channel, value, at_ns)

    def entry(self, channel: str, value: Any, at_ns: int | None = None) -> None:
        """One entry seen on an entry channel."""
        self.record.add(channel, value, at_ns)

    def note(
        self, lane: Lane, label: str, detail: dict[str, Any] | None = None, at_ns: int | None = None
    ) -> None:
        """A timeline event in the current drill."""
        self.record.note(lane, label, detail, at_ns)
