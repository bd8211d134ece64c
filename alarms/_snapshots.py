"""What an alarm point carries across a restart of the alarm service, and how it comes back.

The engine hands out a `PointSnapshot` per point (`AlarmEngine.snapshots`); the service stores
them beside the journal and gives them back to `AlarmEngine.restore` when it starts again, which
puts each into its point with `restore_point`. Times are stored as wall-clock times, since the
monotonic clock starts again with the machine.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from alarms._points import NS_PER_S, Point, Shelve
from cell import AlarmPriority, AlarmState

if TYPE_CHECKING:
    from alarms._engine import EngineSettings

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ShelveSnapshot:
    """A shelve as it is stored: one-shot, or timed until a wall-clock time."""

    one_shot: bool
    until_wall_ns: int
    # A one-shot shelve ends when the alarm next returns to normal, once it has been active.
    seen_active: bool


@dataclass(frozen=True, slots=True)
class PointSnapshot:
    """What one alarm point carries across a restart of the alarm service.

    Times are wall-clock (the monotonic clock starts again with the machine). `condition` is
    the debounced condition as of the point's last transition: under an overlay or a held latch
    it may have changed since without a transition, and the first reading after a restart says
    what it is now.
    """

    key: str
    state: AlarmState = AlarmState.NORMAL
    since_ns: int = 0
    # The latch is held: the alarm stays active until a person resets it.
    latched: bool = False
    condition: bool = False
    silenced: bool = False
    first_out: bool = False
    detail: str = ""
    shelve: ShelveSnapshot | None = None
    suppressed: bool = False
    out_of_service: bool = False
    chattering: bool = False
    # The priority its activation took when the row's depends on the cause; None: the row's.
    priority: AlarmPriority | None = None

    @property
    def standing(self) -> bool:
        """Something to carry over: not Normal, latched, overlaid or chattering."""
        return (
            self.state is not AlarmState.NORMAL
            or self.latched
            or self.shelve is not None
            or self.suppressed
            or self.out_of_service
            or self.chattering
        )

    def same_standing(self, other: PointSnapshot) -> bool:
        """True when the two differ at most in the condition (which needs no write alone)."""
        return dataclasses.replace(self, condition=other.condition) == other


def snapshot_of(p: Point) -> PointSnapshot:
    """The point as it would be carried over a restart."""
    shelve = None
    if p.shelve is not None:
        shelve = ShelveSnapshot(p.shelve.one_shot, p.shelve.until_wall_ns, p.shelve.seen_active)
    return PointSnapshot(
        key=p.definition.key,
        state=p.state,
        since_ns=p.since_ns,
        latched=p.latch_held,
        condition=p.condition,
        silenced=p.silenced,
        first_out=p.first_out,
        detail=p.detail,
        shelve=shelve,
        suppressed=p.suppressed,
        out_of_service=p.out_of_service,
        chattering=p.chattering,
        priority=p.taken_priority,
    )


def restore_point(
    p: Point, snap: PointSnapshot, now: int, wall: int, settings: EngineSettings
) -> None:
    """Put what `snap` carried back into its point, at monotonic `now` and wall-clock `wall`.

    A latch whose definition no longer latches is dropped; a timed shelve keeps its wall-clock
    end. The condition stands until the first reading replaces it (`Point.restored`).
    """
    if snap.latched and not p.definition.latched:
        log.info("alarm %s no longer latches; its latch is not restored", snap.key)
    p.state = snap.state
    p.since_ns = snap.since_ns
    p.latch_held = snap.latched and p.definition.latched
    p.raw = p.condition = snap.condition
    p.raw_since_ns = now
    p.restored = True
    p.silenced = snap.silenced
    p.first_out = snap.first_out
    p.detail = snap.detail
    p.taken_priority = snap.priority if p.definition.priority_of is not None else None
    p.suppressed = snap.suppressed
    p.out_of_service = snap.out_of_service
    p.chattering = snap.chattering
    if snap.chattering:
        p.chatter_hold_until_ns = now + int(settings.chatter_window_s * NS_PER_S)
    if snap.shelve is not None:
        p.shelve = _restored_shelve(snap.shelve, now, wall, settings.shelve_max_s)


def _restored_shelve(shelve: ShelveSnapshot, now: int, wall: int, shelve_max_s: float) -> Shelve:
    if shelve.one_shot:
        return Shelve(True, now, 0, shelve.seen_active)
    # Wall time left, converted to this run's monotonic clock; one that ended while the
    # service was down ends at the next tick, and a wall clock set back cannot lengthen it
    # past the longest shelve allowed.
    left_ns = min(shelve.until_wall_ns - wall, int(shelve_max_s * NS_PER_S))
    return Shelve(False, now + left_ns, wall + left_ns, shelve.seen_active)


def restored_value(p: Point) -> str:
    """What came back, in words, for the journal reader."""
    words = [
        word
        for word, held in (
            ("latched", p.latch_held),
            ("silenced", p.silenced),
            ("first out", p.first_out),
            ("shelved", p.shelve is not None),
            ("suppressed", p.suppressed),
            ("out of service", p.out_of_service),
            ("chattering", p.chattering),
        )
        if held
    ]
    return ", ".join(words)
