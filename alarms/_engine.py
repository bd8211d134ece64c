"""The ISA-18.2 alarm engine: pure, on an injected clock, fed readings and actions.

It holds one state machine per alarm definition (Normal, UnackActive, AckActive,
ReturnedUnack), with the overlays Shelved, Suppressed-by-design and Out-of-service on top. An
overlaid point is not annunciated: it shows Normal while its condition is still followed, and
is re-evaluated against the current condition when the overlay ends. Every transition comes
back as a journal entry; the engine does no I/O.

What a point must carry across a restart of the alarm service (state, activation time, latch,
ack and silence, first-out, detail, shelve, out of service) is a `PointSnapshot`: the service
stores the snapshots beside the journal and hands them back to `restore` when it starts again.

The points themselves are `alarms._points`, the operator actions `alarms._actions`, and the
snapshots with their conversions `alarms._snapshots`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

from alarms._actions import ACTIONS, role_refusal
from alarms._definitions import AlarmDefinition, AlarmInputs
from alarms._points import NS_PER_S, Point
from alarms._snapshots import PointSnapshot as PointSnapshot  # re-exported for its users
from alarms._snapshots import ShelveSnapshot as ShelveSnapshot  # re-exported for its users
from alarms._snapshots import restore_point, restored_value, snapshot_of
from cell import (
    ActionRefusal,
    ActionResult,
    AlarmAction,
    AlarmInfo,
    AlarmPriority,
    AlarmState,
    CellMode,
    Clock,
    JournalEntry,
    Role,
    sort_for_operator,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class EngineSettings:
    """The engine's site-wide limits."""

    # ISA-18.2 wants shelving time-limited; one shift is the usual ceiling.
    shelve_max_s: float = 8 * 3600
    # Activations within this long of a cascade's first one are its followers, not first-out.
    first_out_window_s: float = 2.0
    # "Occurs and clears three or more times in a minute" (PAS, EEMUA 191).
    chatter_window_s: float = 60.0
    chatter_activations: int = 3


class AlarmEngine:
    """Alarm state machines for a table of definitions; every change is a journal entry."""

    def __init__(
        self,
        definitions: Iterable[AlarmDefinition],
        clock: Clock,
        settings: EngineSettings | None = None,
    ) -> None:
        self._clock = clock
        self._settings = settings or EngineSettings()
        self._points: dict[str, Point] = {}
        for order, definition in enumerate(definitions):
            if definition.key in self._points:
                raise ValueError(f"two alarm definitions with the key {definition.key!r}")
            self._points[definition.key] = Point(definition, order)
        self._mode = CellMode.UNKNOWN
        self._safety_trusted = False
        self._drives_live = False
        self._cascade_start_ns: int | None = None
        self._out: list[JournalEntry] = []
        self._readings = 0

    @property
    def keys(self) -> tuple[str, ...]:
        """Every alarm point's key, in table order."""
        return tuple(self._points)

    # ------------------------------------------------------------------ readings and time

    def update(self, inputs: AlarmInputs) -> list[JournalEntry]:
        """Take a new reading; returns the transitions it caused."""
        now = self._clock.monotonic_ns()
        self._mode = inputs.safety.mode
        self._safety_trusted = inputs.safety.data_trusted
        self._drives_live = inputs.drives_live
        self._readings += 1
        for point in self._points.values():
            raw = self._evaluate(point, inputs)
            if point.restored:
                # A stored condition is no live signal whose bounces the off-delay must ride
                # through: one the first reading after a restart finds gone is gone now.
                point.restored = False
                point.condition = point.condition and raw
            if raw != point.raw:
                point.raw = raw
                point.raw_since_ns = now
                if raw:
                    point.rises_ns.append(now)
                    point.detail = _safe_detail(point.definition, inputs)
                    point.taken_priority = _safe_priority(point.definition, inputs)
            elif raw and point.definition.priority_of is not None:
                self._follow_cause(point, inputs)
            suppressed = self._mode in point.definition.suppressed_in_modes
            if suppressed != point.suppressed:
                point.suppressed = suppressed
                if suppressed:
                    self._hide(point, "suppress", f"mode {self._mode.value}")
                else:
                    self._emit(point, "unsuppress", f"mode {self._mode.value}")
        return self.tick()

    def tick(self) -> list[JournalEntry]:
        """Let time act (delays, shelve expiry, chatter decay); returns the transitions."""
        now = self._clock.monotonic_ns()
        rising: list[Point] = []
        for point in self._points.values():
            self._settle(point, now, rising)
        # Highest priority, then table order, breaks ties inside one reading.
        for point in sorted(rising, key=lambda p: (-p.priority.rank, p.order)):
            self._activate(point, now)
        out, self._out = self._out, []
        return out

    def next_due_ns(self) -> int | None:
        """The monotonic time the next timer (delay, shelve, chatter decay) is due, if any."""
        due: list[int] = []
        for p in self._points.values():
            d = p.definition
            if p.raw and not p.condition:
                due.append(p.raw_since_ns + int(d.on_delay_s * NS_PER_S))
            elif not p.raw and p.condition:
                due.append(p.raw_since_ns + int(d.off_delay_s * NS_PER_S))
            if p.shelve is not None and not p.shelve.one_shot:
                due.append(p.shelve.until_mono_ns)
            if p.rises_ns:
                due.append(p.rises_ns[0] + int(self._settings.chatter_window_s * NS_PER_S))
            if p.chatter_hold_until_ns:
                due.append(p.chatter_hold_until_ns)
        return min(due, default=None)

    # ------------------------------------------------------------------ restarts

    def snapshots(self) -> list[PointSnapshot]:
        """Every point as it would be carried over a restart, in table order."""
        return [snapshot_of(p) for p in self._points.values()]

    def restore(self, snapshots: Iterable[PointSnapshot]) -> list[JournalEntry]:
        """Take back the points a previous run left standing, before the first reading.

        Activation times, latches, ack and silence, first-out, detail and overlays come back as
        they were, with one `restored` entry per point and no activation: the next readings
        carry on from there. A timed shelve keeps its wall-clock end. A key that no longer
        exists is ignored, and a latch whose definition no longer latches is dropped.
        """
        if self._readings:
            raise RuntimeError("points can be restored only before the first reading")
        now = self._clock.monotonic_ns()
        wall = self._clock.wall_ns()
        unknown: list[str] = []
        for snap in snapshots:
            p = self._points.get(snap.key)
            if p is None:
                unknown.append(snap.key)
                continue
            if not snap.standing:
                continue
            restore_point(p, snap, now, wall, self._settings)
            if p.first_out and p.state in (AlarmState.UNACK_ACTIVE, AlarmState.ACK_ACTIVE):
                # A trip cascade still under way keeps its first-out across the restart.
                started = now - max(0, wall - p.since_ns)
                self._cascade_start_ns = max(self._cascade_start_ns or started, started)
            self._emit(p, "restored", restored_value(p))
        if unknown:
            log.warning(
                "stored alarm points with no definition now are ignored: %s",
                ", ".join(sorted(unknown)),
            )
        out, self._out = self._out, []
        return out

    # ------------------------------------------------------------------ views

    def active(self) -> list[AlarmInfo]:
        """Every alarm not Normal, every shelved or out-of-service one, and every suppressed
        one whose condition is present; highest priority first, then oldest."""
        shown = [
            self._info(p)
            for p in self._points.values()
            if p.state is not AlarmState.NORMAL
            or p.shelve is not None
            or p.out_of_service
            or (p.suppressed and p.raw)
        ]
        return sort_for_operator(shown)

    def info(self, key: str) -> AlarmInfo | None:
        """One alarm point as an operator sees it; None for an unknown key."""
        point = self._points.get(key)
        return None if point is None else self._info(point)

    def statistics(self) -> dict[str, int]:
        """Counts for diagnostics."""
        points = self._points.values()
        return {
            "points": len(self._points),
            "active": sum(1 for p in points if p.state is not AlarmState.NORMAL),
            "shelved": sum(1 for p in points if p.shelve is not None),
            "out_of_service": sum(1 for p in points if p.out_of_service),
            "chattering": sum(1 for p in points if p.chattering),
        }

    # ------------------------------------------------------------------ actions

    def act(
        self,
        key: str,
        action: AlarmAction,
        person: str,
        roles: Iterable[Role],
        comment: str = "",
        duration_s: float = 0.0,
    ) -> tuple[ActionResult, list[JournalEntry]]:
        """Take an operator action; the result says why not when it was refused."""
        point = self._points.get(key)
        if point is None:
            return ActionResult.refused(ActionRefusal.UNKNOWN_ALARM, f"no alarm {key!r}"), []
        refusal = role_refusal(roles, action)
        if refusal is not None:
            return refusal, []
        comment = comment.strip()
        result = ACTIONS[action](self, point, person, comment, duration_s)
        out, self._out = self._out, []
        if result.done:
            out += self.tick()  # an overlay lifted is re-evaluated against the condition now
        return result, out

    # ------------------------------------------------------------------ internals

    def _evaluate(self, point: Point, inputs: AlarmInputs) -> bool:
        try:
            return bool(point.definition.condition(inputs))
        except Exception:
            # A broken condition must not silence every other alarm; it reads as present,
            # so the fault shows instead of hiding.
            log.exception("alarm condition %s failed; treating it as present", point.definition.key)
            return True

    def _settle(self, p: Point, now: int, rising: list[Point]) -> None:
        d = p.definition
        window_ns = int(self._settings.chatter_window_s * NS_PER_S)
        while p.rises_ns and p.rises_ns[0] <= now - window_ns:
            p.rises_ns.popleft()
        if p.chatter_hold_until_ns and now >= p.chatter_hold_until_ns:
            p.chatter_hold_until_ns = 0
        chattering = (
            len(p.rises_ns) >= self._settings.chatter_activations or p.chatter_hold_until_ns > 0
        )
        if chattering != p.chattering:
            p.chattering = chattering
            self._emit(p, "chattering" if chattering else "chattering_ended")
        if p.raw and not p.condition and now - p.raw_since_ns >= int(d.on_delay_s * NS_PER_S):
            p.condition = True
        elif not p.raw and p.condition and now - p.raw_since_ns >= int(d.off_delay_s * NS_PER_S):
            p.condition = False
        if p.shelve is not None:
            p.shelve.seen_active = p.shelve.seen_active or p.condition
            if not p.shelve.one_shot and now >= p.shelve.until_mono_ns:
                p.shelve = None
                self._emit(p, "shelve_expired")
            elif p.shelve.one_shot and p.shelve.seen_active and not p.condition:
                p.shelve = None
                self._emit(p, "shelve_ended", "returned to normal")
        if p.hidden:
            return
        if p.state in (AlarmState.NORMAL, AlarmState.RETURNED_UNACK):
            if p.active:
                rising.append(p)
        elif not p.active:
            if p.state is AlarmState.UNACK_ACTIVE:
                p.state = AlarmState.RETURNED_UNACK
                self._emit(p, "clear")
            else:
                self._to_normal(p)
                self._emit(p, "clear")

    def _follow_cause(self, p: Point, inputs: AlarmInputs) -> None:
        # A row whose priority comes from its cause (a drive's last EMCY) follows a new cause
        # while its condition stands: the words and priority change, and an acknowledged
        # alarm is annunciated again, since the new cause is news to the operator.
        detail = _safe_detail(p.definition, inputs)
        if detail == p.detail:
            return
        p.detail = detail
        p.taken_priority = _safe_priority(p.definition, inputs)
        if p.hidden or p.state is AlarmState.NORMAL:
            return
        if p.state is AlarmState.ACK_ACTIVE:
            p.state = AlarmState.UNACK_ACTIVE
        p.silenced = False
        self._emit(p, "cause_changed", detail)

    def _activate(self, p: Point, now: int) -> None:
        p.state = AlarmState.UNACK_ACTIVE
        p.since_ns = self._clock.wall_ns()
        p.silenced = False
        p.latch_held = p.latch_held or p.definition.latched
        window_ns = int(self._settings.first_out_window_s * NS_PER_S)
        first = self._cascade_start_ns is None or now - self._cascade_start_ns > window_ns
        if first:
            self._cascade_start_ns = now
        p.first_out = first
        self._emit(p, "activate", p.detail)
        if first:
            self._emit(p, "first_out")

    def _to_normal(self, p: Point) -> None:
        p.state = AlarmState.NORMAL
        p.first_out = False
        p.silenced = False
        p.since_ns = self._clock.wall_ns()

    def _hide(
        self, p: Point, event: str, value: str = "", person: str = "", comment: str = ""
    ) -> None:
        # An overlaid alarm is not annunciated; it is re-evaluated when the overlay ends.
        self._to_normal(p)
        self._emit(p, event, value, person=person, comment=comment)

    def _emit(
        self, p: Point, event: str, value: str = "", *, person: str = "", comment: str = ""
    ) -> None:
        self._out.append(
            JournalEntry(
                at_ns=self._clock.wall_ns(),
                key=p.definition.key,
                priority=p.priority,
                state=p.state,
                event=event,
                value=value,
                person=person,
                comment=comment,
            )
        )

    def _info(self, p: Point) -> AlarmInfo:
        d = p.definition
        return AlarmInfo(
            key=d.key,
            text=f"{d.text} ({p.detail})" if p.detail else d.text,
            priority=p.priority,
            state=p.state,
            latched=p.latch_held,
            shelved=p.shelve is not None,
            suppressed=p.suppressed,
            out_of_service=p.out_of_service,
            first_out=p.first_out,
            chattering=p.chattering,
            silenced=p.silenced,
            since_ns=p.since_ns,
            action=d.action,
            shelved_until_ns=p.shelve.until_wall_ns if p.shelve is not None else 0,
        )


def _safe_detail(definition: AlarmDefinition, inputs: AlarmInputs) -> str:
    try:
        return definition.detail(inputs)
    except Exception:
        log.exception("alarm detail %s failed", definition.key)
        return ""


def _safe_priority(definition: AlarmDefinition, inputs: AlarmInputs) -> AlarmPriority | None:
    if definition.priority_of is None:
        return None
    try:
        return definition.priority_of(inputs)
    except Exception:
        # The row's own priority is the one the table promises; it stands in.
        log.exception("alarm priority %s failed", definition.key)
        return None
