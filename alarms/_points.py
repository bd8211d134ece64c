"""An alarm point's live state inside the engine, shared by its state machine and its actions.

Each definition gets one `Point`; the engine (`alarms._engine`), the operator actions
(`alarms._actions`) and the conversions to and from stored snapshots (`alarms._snapshots`) all
change it. None of it leaves the engine: the outside sees `AlarmInfo`, `JournalEntry` and
`PointSnapshot`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from alarms._definitions import AlarmDefinition
from cell import AlarmPriority, AlarmState

NS_PER_S = 1_000_000_000


@dataclass(slots=True)
class Shelve:
    """A shelve in force: one-shot, or timed until a monotonic (and the matching wall) time."""

    one_shot: bool
    until_mono_ns: int
    until_wall_ns: int
    # A one-shot shelve ends when the alarm next returns to normal, so it must have been active.
    seen_active: bool


@dataclass(slots=True)
class Point:
    """One alarm point: its debounced condition, its ISA-18.2 state and its overlays."""

    definition: AlarmDefinition
    order: int
    raw: bool = False
    raw_since_ns: int = 0
    condition: bool = False
    latch_held: bool = False
    state: AlarmState = AlarmState.NORMAL
    since_ns: int = 0
    silenced: bool = False
    shelve: Shelve | None = None
    suppressed: bool = False
    out_of_service: bool = False
    first_out: bool = False
    chattering: bool = False
    # A chattering flag carried over a restart (its edges were not kept) holds until then.
    chatter_hold_until_ns: int = 0
    detail: str = ""
    # The priority the last activation took (`AlarmDefinition.priority_of`); None: the row's.
    taken_priority: AlarmPriority | None = None
    rises_ns: deque[int] = field(default_factory=deque)
    # Carried over a restart and not read since: the first reading replaces its condition.
    restored: bool = False

    @property
    def priority(self) -> AlarmPriority:
        """The priority the point annunciates and journals with now."""
        return self.taken_priority or self.definition.priority

    @property
    def hidden(self) -> bool:
        """Under an overlay (shelved, suppressed, out of service), so not annunciated."""
        return self.shelve is not None or self.suppressed or self.out_of_service

    @property
    def active(self) -> bool:
        """The condition is present, or its latch still holds."""
        return self.condition or self.latch_held
