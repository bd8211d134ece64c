"""The operator actions on an alarm point: who may take them, and what each one does.

Acknowledge, silence, reset, shelve and unshelve, out of service and back. Each action is a
transition of the engine's state machine on one point: `AlarmEngine.act` checks the role, looks
the action up in ACTIONS and calls it with itself, and the action changes the point through the
engine's own primitives (`_to_normal`, `_hide`, `_emit`), so every change is a journal entry.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

from alarms._points import NS_PER_S, Point, Shelve
from cell import ActionRefusal, ActionResult, AlarmAction, AlarmState, Role

if TYPE_CHECKING:
    from alarms._engine import AlarmEngine

# Alarm points fed by the PLC's safety data (see alarms._definitions).
SAFETY_PREFIX = "safety."
# Alarm points fed by the CANopen gateway's drive board (see alarms._drivedefs).
DRIVE_PREFIX = "drive."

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


def role_refusal(roles: Iterable[Role], action: AlarmAction) -> ActionResult | None:
    """Why someone with these roles may not take this action; None when they may."""
    if may_act(roles, action):
        return None
    needed = _RANK_NAME[_NEEDED_RANK[action]]
    reason = f"{action.value} needs {needed} or above"
    return ActionResult.refused(ActionRefusal.ROLE, reason)


def _ack(
    engine: AlarmEngine, p: Point, person: str, comment: str, _duration_s: float
) -> ActionResult:
    if p.state is AlarmState.UNACK_ACTIVE:
        p.state = AlarmState.ACK_ACTIVE
    elif p.state is AlarmState.RETURNED_UNACK:
        engine._to_normal(p)
    else:
        return ActionResult.refused(ActionRefusal.NOTHING_TO_ACK, "nothing to acknowledge")
    # Acknowledging also silences (OPC UA Part 9 §5.8.2).
    p.silenced = True
    engine._emit(p, "ack", person=person, comment=comment)
    return ActionResult(done=True)


def _silence(
    engine: AlarmEngine, p: Point, person: str, comment: str, _duration_s: float
) -> ActionResult:
    if p.state not in (AlarmState.UNACK_ACTIVE, AlarmState.RETURNED_UNACK) or p.silenced:
        return ActionResult.refused(ActionRefusal.NOT_ANNUNCIATING, "the horn is not on for it")
    p.silenced = True
    engine._emit(p, "silence", person=person, comment=comment)
    return ActionResult(done=True)


def _reset(
    engine: AlarmEngine, p: Point, person: str, comment: str, _duration_s: float
) -> ActionResult:
    if not p.definition.latched:
        return ActionResult.refused(ActionRefusal.NOT_LATCHED, "this alarm does not latch")
    if not p.latch_held:
        return ActionResult.refused(ActionRefusal.NOTHING_TO_RESET, "nothing to reset")
    if not engine._readings:
        # A latch carried over a restart: whether its cause is gone is not known yet.
        reason = "the alarm service has not read the cell since it started; try again"
        return ActionResult.refused(ActionRefusal.UNAVAILABLE, reason)
    if p.raw or p.condition:
        reason = "the condition is still present; clear it at the cell first"
        return ActionResult.refused(ActionRefusal.CONDITION_PRESENT, reason)
    if p.definition.key.startswith(SAFETY_PREFIX) and not engine._safety_trusted:
        # With the PLC's data lost, stale or corrupt, a safety cause reads as absent: that
        # proves nothing, so the latch stays until the cell can be read again.
        reason = "the PLC's safety state cannot be read now, so the cause is not known gone"
        return ActionResult.refused(ActionRefusal.CONDITION_PRESENT, reason)
    if p.definition.key.startswith(DRIVE_PREFIX) and not engine._drives_live:
        # The same for a drive: with no board from the CANopen gateway, a heartbeat reads as
        # absent without being known back.
        reason = "the drives' state cannot be read now, so the drive is not known back"
        return ActionResult.refused(ActionRefusal.CONDITION_PRESENT, reason)
    p.latch_held = False
    if p.state is AlarmState.UNACK_ACTIVE:
        p.state = AlarmState.RETURNED_UNACK
    elif p.state is AlarmState.ACK_ACTIVE:
        engine._to_normal(p)
    engine._emit(p, "reset", person=person, comment=comment)
    return ActionResult(done=True)


def _shelve(
    engine: AlarmEngine, p: Point, person: str, comment: str, duration_s: float
) -> ActionResult:
    if not comment:
        return ActionResult.refused(ActionRefusal.REASON_REQUIRED, "say why it is shelved")
    if duration_s < 0 or duration_s > engine._settings.shelve_max_s:
        reason = f"shelving is limited to {engine._settings.shelve_max_s:g} s"
        return ActionResult.refused(ActionRefusal.DURATION_TOO_LONG, reason)
    if p.shelve is not None:
        return ActionResult.refused(ActionRefusal.ALREADY_SHELVED, "already shelved")
    one_shot = duration_s == 0
    mono = engine._clock.monotonic_ns() + int(duration_s * NS_PER_S)
    wall = 0 if one_shot else engine._clock.wall_ns() + int(duration_s * NS_PER_S)
    p.shelve = Shelve(one_shot, mono, wall, seen_active=p.condition)
    value = "one-shot" if one_shot else f"timed {duration_s:g} s"
    engine._hide(p, "shelve", value, person=person, comment=comment)
    return ActionResult(done=True)


def _unshelve(
    engine: AlarmEngine, p: Point, person: str, comment: str, _duration_s: float
) -> ActionResult:
    if p.shelve is None:
        return ActionResult.refused(ActionRefusal.NOT_SHELVED, "not shelved")
    p.shelve = None
    engine._emit(p, "unshelve", person=person, comment=comment)
    return ActionResult(done=True)


def _remove(
    engine: AlarmEngine, p: Point, person: str, comment: str, _duration_s: float
) -> ActionResult:
    if not comment:
        reason = "say why it is taken out of service"
        return ActionResult.refused(ActionRefusal.REASON_REQUIRED, reason)
    if p.out_of_service:
        reason = "already out of service"
        return ActionResult.refused(ActionRefusal.ALREADY_OUT_OF_SERVICE, reason)
    p.out_of_service = True
    engine._hide(p, "out_of_service", person=person, comment=comment)
    return ActionResult(done=True)


def _restore(
    engine: AlarmEngine, p: Point, person: str, comment: str, _duration_s: float
) -> ActionResult:
    if not p.out_of_service:
        return ActionResult.refused(ActionRefusal.NOT_OUT_OF_SERVICE, "not out of service")
    p.out_of_service = False
    engine._emit(p, "return_to_service", person=person, comment=comment)
    return ActionResult(done=True)


ACTIONS: dict[AlarmAction, Callable[[AlarmEngine, Point, str, str, float], ActionResult]] = {
    AlarmAction.ACK: _ack,
    AlarmAction.SILENCE: _silence,
    AlarmAction.RESET: _reset,
    AlarmAction.SHELVE: _shelve,
    AlarmAction.UNSHELVE: _unshelve,
    AlarmAction.OUT_OF_SERVICE: _remove,
    AlarmAction.RETURN_TO_SERVICE: _restore,
}
