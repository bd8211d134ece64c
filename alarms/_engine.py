"""The ISA-18.2 alarm engine: pure, on an injected clock, fed readings and actions.

It holds one state machine per alarm definition (Normal, UnackActive, AckActive,
ReturnedUnack), with the overlays Shelved, Suppressed-by-design and Out-of-service on top. An
overlaid point is not annunciated: it shows Normal while its condition is still followed, and
is re-evaluated against the current condition when the overlay ends. Every transition comes
back as a journal entry; the engine does no I/O.

What a point must carry across a restart of the alarm service (state, activation time, latch,
ack and silence, first-out, detail, shelve, out of service) is a `PointSnapshot`: the service
stores the snapshots beside the journal and hands them back to `restore` when it starts again.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from alarms._definitions import AlarmDefinition, AlarmInputs
from cell import (
    ActionRefusal,
    ActionResult,
    AlarmAction,
    AlarmInfo,
    AlarmState,
    CellMode,
    Clock,
    JournalEntry,
    Role,
    sort_for_operator,
)

log = logging.getLogger(__name__)

_NS = 1_000_000_000
# Alarm points fed by the PLC's safety data (see alarms._definitions).
SAFETY_PREFIX = "safety."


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


_ROLE_RANK = {Role.VIEWER: 0, Role.OPERATOR: 1, Role.SUPERVISOR: 2, Role.ADMIN: 3}
_NEEDED_RANK = {
    AlarmAction.ACK: 1,
    AlarmAction.SILENCE: 1,
    AlarmAction.RESET: 1,
    AlarmAction.SHELVE: 2,
    AlarmAction.UNSHELVE: 2,
    AlarmAction.OUT_OF_SERVICE: 3,
    AlarmAction.RETURN_TO_SERVICE: 3,
}
_RANK_NAME = {1: "an operator", 2: "a supervisor", 3: "an administrator"}


def may_act(roles: Iterable[Role], action: AlarmAction) -> bool:
    """True when someone with these roles may take this action."""
    rank = max((_ROLE_RANK.get(role, -1) for role in roles), default=-1)
    return rank >= _NEEDED_RANK[action]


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


@dataclass(slots=True)
class _Shelve:
    one_shot: bool
    until_mono_ns: int
    until_wall_ns: int
    # A one-shot shelve ends when the alarm next returns to normal, so it must have been active.
    seen_active: bool


@dataclass(slots=True)
class _Point:
    definition: AlarmDefinition
    order: int
    raw: bool = False
    raw_since_ns: int = 0
    condition: bool = False
    latch_held: bool = False
    state: AlarmState = AlarmState.NORMAL
    since_ns: int = 0
    silenced: bool = False
    shelve: _Shelve | None = None
    suppressed: bool = False
    out_of_service: bool = False
    first_out: bool = False
    chattering: bool = False
    # A chattering flag carried over a restart (its edges were not kept) holds until then.
    chatter_hold_until_ns: int = 0
    detail: str = ""
    rises_ns: deque[int] = field(default_factory=deque)
    # Carried over a restart and not read since: the first reading replaces its condition.
    restored: bool = False

    @property
    def hidden(self) -> bool:
        return self.shelve is not None or self.suppressed or self.out_of_service

    @property
    def active(self) -> bool:
        return self.condition or self.latch_held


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
        self._points: dict[str, _Point] = {}
        for order, definition in enumerate(definitions):
            if definition.key in self._points:
                raise ValueError(f"two alarm definitions with the key {definition.key!r}")
            self._points[definition.key] = _Point(definition, order)
        self._mode = CellMode.UNKNOWN
        self._safety_trusted = False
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
        rising: list[_Point] = []
        for point in self._points.values():
            self._settle(point, now, rising)
        # Highest priority, then table order, breaks ties inside one reading.
        for point in sorted(rising, key=lambda p: (-p.definition.priority.rank, p.order)):
            self._activate(point, now)
        out, self._out = self._out, []
        return out

    def next_due_ns(self) -> int | None:
        """The monotonic time the next timer (delay, shelve, chatter decay) is due, if any."""
        due: list[int] = []
        for p in self._points.values():
            d = p.definition
            if p.raw and not p.condition:
                due.append(p.raw_since_ns + int(d.on_delay_s * _NS))
            elif not p.raw and p.condition:
                due.append(p.raw_since_ns + int(d.off_delay_s * _NS))
            if p.shelve is not None and not p.shelve.one_shot:
                due.append(p.shelve.until_mono_ns)
            if p.rises_ns:
                due.append(p.rises_ns[0] + int(self._settings.chatter_window_s * _NS))
            if p.chatter_hold_until_ns:
                due.append(p.chatter_hold_until_ns)
        return min(due, default=None)

    # ------------------------------------------------------------------ restarts

    def snapshots(self) -> list[PointSnapshot]:
        """Every point as it would be carried over a restart, in table order."""
        return [self._snapshot(p) for p in self._points.values()]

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
            p.suppressed = snap.suppressed
            p.out_of_service = snap.out_of_service
            p.chattering = snap.chattering
            if snap.chattering:
                p.chatter_hold_until_ns = now + int(self._settings.chatter_window_s * _NS)
            if snap.shelve is not None:
                p.shelve = self._restored_shelve(snap.shelve, now, wall)
            if p.first_out and p.state in (AlarmState.UNACK_ACTIVE, AlarmState.ACK_ACTIVE):
                # A trip cascade still under way keeps its first-out across the restart.
                started = now - max(0, wall - p.since_ns)
                self._cascade_start_ns = max(self._cascade_start_ns or started, started)
            self._emit(p, "restored", _restored_value(p))
        if unknown:
            log.warning(
                "stored alarm points with no definition now are ignored: %s",
                ", ".join(sorted(unknown)),
            )
        out, self._out = self._out, []
        return out

    def _restored_shelve(self, shelve: ShelveSnapshot, now: int, wall: int) -> _Shelve:
        if shelve.one_shot:
            return _Shelve(True, now, 0, shelve.seen_active)
        # Wall time left, converted to this run's monotonic clock; one that ended while the
        # service was down ends at the next tick, and a wall clock set back cannot lengthen it
        # past the longest shelve allowed.
        left_ns = min(shelve.until_wall_ns - wall, int(self._settings.shelve_max_s * _NS))
        return _Shelve(False, now + left_ns, wall + left_ns, shelve.seen_active)

    def _snapshot(self, p: _Point) -> PointSnapshot:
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
        )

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
        if not may_act(roles, action):
            needed = _RANK_NAME[_NEEDED_RANK[action]]
            reason = f"{action.value} needs {needed} or above"
            return ActionResult.refused(ActionRefusal.ROLE, reason), []
        comment = comment.strip()
        result = self._ACTIONS[action](self, point, person, comment, duration_s)
        out, self._out = self._out, []
        if result.done:
            out += self.tick()  # an overlay lifted is re-evaluated against the condition now
        return result, out

    def _ack(self, p: _Point, person: str, comment: str, _duration_s: float) -> ActionResult:
        if p.state is AlarmState.UNACK_ACTIVE:
            p.state = AlarmState.ACK_ACTIVE
        elif p.state is AlarmState.RETURNED_UNACK:
            self._to_normal(p)
        else:
            return ActionResult.refused(ActionRefusal.NOTHING_TO_ACK, "nothing to acknowledge")
        # Acknowledging also silences (OPC UA Part 9 §5.8.2).
        p.silenced = True
        self._emit(p, "ack", person=person, comment=comment)
        return ActionResult(done=True)

    def _silence(self, p: _Point, person: str, comment: str, _duration_s: float) -> ActionResult:
        if p.state not in (AlarmState.UNACK_ACTIVE, AlarmState.RETURNED_UNACK) or p.silenced:
            return ActionResult.refused(ActionRefusal.NOT_ANNUNCIATING, "the horn is not on for it")
        p.silenced = True
        self._emit(p, "silence", person=person, comment=comment)
        return ActionResult(done=True)

    def _reset(self, p: _Point, person: str, comment: str, _duration_s: float) -> ActionResult:
        if not p.definition.latched:
            return ActionResult.refused(ActionRefusal.NOT_LATCHED, "this alarm does not latch")
        if not p.latch_held:
            return ActionResult.refused(ActionRefusal.NOTHING_TO_RESET, "nothing to reset")
        if not self._readings:
            # A latch carried over a restart: whether its cause is gone is not known yet.
            reason = "the alarm service has not read the cell since it started; try again"
            return ActionResult.refused(ActionRefusal.UNAVAILABLE, reason)
        if p.raw or p.condition:
            reason = "the condition is still present; clear it at the cell first"
            return ActionResult.refused(ActionRefusal.CONDITION_PRESENT, reason)
        if p.definition.key.startswith(SAFETY_PREFIX) and not self._safety_trusted:
            # With the PLC's data lost, stale or corrupt, a safety cause reads as absent: that
            # proves nothing, so the latch stays until the cell can be read again.
            reason = "the PLC's safety state cannot be read now, so the cause is not known gone"
            return ActionResult.refused(ActionRefusal.CONDITION_PRESENT, reason)
        p.latch_held = False
        if p.state is AlarmState.UNACK_ACTIVE:
            p.state = AlarmState.RETURNED_UNACK
        elif p.state is AlarmState.ACK_ACTIVE:
            self._to_normal(p)
        self._emit(p, "reset", person=person, comment=comment)
        return ActionResult(done=True)

    def _shelve(self, p: _Point, person: str, comment: str, duration_s: float) -> ActionResult:
        if not comment:
            return ActionResult.refused(ActionRefusal.REASON_REQUIRED, "say why it is shelved")
        if duration_s < 0 or duration_s > self._settings.shelve_max_s:
            reason = f"shelving is limited to {self._settings.shelve_max_s:g} s"
            return ActionResult.refused(ActionRefusal.DURATION_TOO_LONG, reason)
        if p.shelve is not None:
            return ActionResult.refused(ActionRefusal.ALREADY_SHELVED, "already shelved")
        one_shot = duration_s == 0
        mono = self._clock.monotonic_ns() + int(duration_s * _NS)
        wall = 0 if one_shot else self._clock.wall_ns() + int(duration_s * _NS)
        p.shelve = _Shelve(one_shot, mono, wall, seen_active=p.condition)
        value = "one-shot" if one_shot else f"timed {duration_s:g} s"
        self._hide(p, "shelve", value, person=person, comment=comment)
        return ActionResult(done=True)

    def _unshelve(self, p: _Point, person: str, comment: str, _duration_s: float) -> ActionResult:
        if p.shelve is None:
            return ActionResult.refused(ActionRefusal.NOT_SHELVED, "not shelved")
        p.shelve = None
        self._emit(p, "unshelve", person=person, comment=comment)
        return ActionResult(done=True)

    def _remove(self, p: _Point, person: str, comment: str, _duration_s: float) -> ActionResult:
        if not comment:
            reason = "say why it is taken out of service"
            return ActionResult.refused(ActionRefusal.REASON_REQUIRED, reason)
        if p.out_of_service:
            reason = "already out of service"
            return ActionResult.refused(ActionRefusal.ALREADY_OUT_OF_SERVICE, reason)
        p.out_of_service = True
        self._hide(p, "out_of_service", person=person, comment=comment)
        return ActionResult(done=True)

    def _restore(self, p: _Point, person: str, comment: str, _duration_s: float) -> ActionResult:
        if not p.out_of_service:
            return ActionResult.refused(ActionRefusal.NOT_OUT_OF_SERVICE, "not out of service")
        p.out_of_service = False
        self._emit(p, "return_to_service", person=person, comment=comment)
        return ActionResult(done=True)

    _ACTIONS = {
        AlarmAction.ACK: _ack,
        AlarmAction.SILENCE: _silence,
        AlarmAction.RESET: _reset,
        AlarmAction.SHELVE: _shelve,
        AlarmAction.UNSHELVE: _unshelve,
        AlarmAction.OUT_OF_SERVICE: _remove,
        AlarmAction.RETURN_TO_SERVICE: _restore,
    }

    # ------------------------------------------------------------------ internals

    def _evaluate(self, point: _Point, inputs: AlarmInputs) -> bool:
        try:
            return bool(point.definition.condition(inputs))
        except Exception:
            # A broken condition must not silence every other alarm; it reads as present,
            # so the fault shows instead of hiding.
            log.exception("alarm condition %s failed; treating it as present", point.definition.key)
            return True

    def _settle(self, p: _Point, now: int, rising: list[_Point]) -> None:
        d = p.definition
        window_ns = int(self._settings.chatter_window_s * _NS)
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
        if p.raw and not p.condition and now - p.raw_since_ns >= int(d.on_delay_s * _NS):
            p.condition = True
        elif not p.raw and p.condition and now - p.raw_since_ns >= int(d.off_delay_s * _NS):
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

    def _activate(self, p: _Point, now: int) -> None:
        p.state = AlarmState.UNACK_ACTIVE
        p.since_ns = self._clock.wall_ns()
        p.silenced = False
        p.latch_held = p.latch_held or p.definition.latched
        window_ns = int(self._settings.first_out_window_s * _NS)
        first = self._cascade_start_ns is None or now - self._cascade_start_ns > window_ns
        if first:
            self._cascade_start_ns = now
        p.first_out = first
        self._emit(p, "activate", p.detail)
        if first:
            self._emit(p, "first_out")

    def _to_normal(self, p: _Point) -> None:
        p.state = AlarmState.NORMAL
        p.first_out = False
        p.silenced = False
        p.since_ns = self._clock.wall_ns()

    def _hide(
        self, p: _Point, event: str, value: str = "", person: str = "", comment: str = ""
    ) -> None:
        # An overlaid alarm is not annunciated; it is re-evaluated when the overlay ends.
        self._to_normal(p)
        self._emit(p, event, value, person=person, comment=comment)

    def _emit(
        self, p: _Point, event: str, value: str = "", *, person: str = "", comment: str = ""
    ) -> None:
        self._out.append(
            JournalEntry(
                at_ns=self._clock.wall_ns(),
                key=p.definition.key,
                priority=p.definition.priority,
                state=p.state,
                event=event,
                value=value,
                person=person,
                comment=comment,
            )
        )

    def _info(self, p: _Point) -> AlarmInfo:
        d = p.definition
        return AlarmInfo(
            key=d.key,
            text=f"{d.text} ({p.detail})" if p.detail else d.text,
            priority=d.priority,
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


def _restored_value(p: _Point) -> str:
    # What came back, in words, for the journal reader.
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
