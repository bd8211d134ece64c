"""The ISA-18.2 engine on a fake clock: states, latching, delays, overlays, chatter, first-out,
and what a point carries over a restart."""

from __future__ import annotations

import pytest

from alarms._definitions import DEFINITIONS, apply_overrides
from alarms._engine import AlarmEngine
from alarms._snapshots import PointSnapshot
from cell import (
    ActionRefusal,
    AlarmAction,
    AlarmInfo,
    AlarmState,
    CellMode,
    FakeClock,
    Role,
    SafetyReason,
)
from tests.alarms.alarm_support import engine_on, inputs

R = SafetyReason
VIEWER = frozenset({Role.VIEWER})
OPERATOR = frozenset({Role.OPERATOR})
SUPERVISOR = frozenset({Role.SUPERVISOR})
ADMIN = frozenset({Role.ADMIN})
ESTOP = "safety.estop"
DOOR = "safety.guard_door_open"
IMAGE = "safety.image_corrupt"
LINK = "safety.link_down"


def state(engine: AlarmEngine, key: str) -> AlarmState:
    """The state of one alarm point."""
    info = engine.info(key)
    assert info is not None
    return info.state


def events(entries: list[object], key: str) -> list[str]:
    """The journal events of one alarm point, in order."""
    return [e.event for e in entries if getattr(e, "key", "") == key]  # type: ignore[attr-defined]


def test_active_acknowledged_then_cleared_goes_back_to_normal() -> None:
    engine = engine_on(FakeClock())
    assert events(engine.update(inputs(R.IMAGE_CORRUPT)), IMAGE) == ["activate", "first_out"]
    assert state(engine, IMAGE) is AlarmState.UNACK_ACTIVE
    result, entries = engine.act(IMAGE, AlarmAction.ACK, "op1", OPERATOR, "seen")
    assert result.done
    assert entries[0].person == "op1" and entries[0].comment == "seen"
    assert state(engine, IMAGE) is AlarmState.ACK_ACTIVE
    engine.update(inputs())
    assert state(engine, IMAGE) is AlarmState.NORMAL
    assert engine.active() == []


def test_cleared_before_ack_waits_for_the_ack_and_can_come_back() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.IMAGE_CORRUPT))
    engine.update(inputs())
    assert state(engine, IMAGE) is AlarmState.RETURNED_UNACK
    engine.update(inputs(R.IMAGE_CORRUPT))
    assert state(engine, IMAGE) is AlarmState.UNACK_ACTIVE
    engine.update(inputs())
    result, _ = engine.act(IMAGE, AlarmAction.ACK, "op1", OPERATOR)
    assert result.done
    assert state(engine, IMAGE) is AlarmState.NORMAL
    again, _ = engine.act(IMAGE, AlarmAction.ACK, "op1", OPERATOR)
    assert again.refusal is ActionRefusal.NOTHING_TO_ACK


def test_latched_estop_stays_until_reset_and_reset_needs_the_cause_gone() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.ESTOP))
    engine.act(ESTOP, AlarmAction.ACK, "op1", OPERATOR)
    refused, _ = engine.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR, "try")
    assert refused.refusal is ActionRefusal.CONDITION_PRESENT
    engine.update(inputs())
    info = engine.info(ESTOP)
    assert info is not None and info.latched and info.state is AlarmState.ACK_ACTIVE
    viewer, _ = engine.act(ESTOP, AlarmAction.RESET, "viewer", VIEWER)
    assert viewer.refusal is ActionRefusal.ROLE
    done, entries = engine.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR, "inspected")
    assert done.done and entries[0].event == "reset" and entries[0].person == "op1"
    assert state(engine, ESTOP) is AlarmState.NORMAL
    nothing, _ = engine.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR)
    assert nothing.refusal is ActionRefusal.NOTHING_TO_RESET
    not_latched, _ = engine.act(IMAGE, AlarmAction.RESET, "op1", OPERATOR)
    assert not_latched.refusal is ActionRefusal.NOT_LATCHED


def test_a_latched_safety_alarm_cannot_be_reset_while_the_plc_cannot_be_read() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.ESTOP))
    engine.update(inputs(R.LINK_DOWN))  # the e-stop reads as gone only because nothing is read
    refused, _ = engine.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR, "looks fine")
    assert refused.refusal is ActionRefusal.CONDITION_PRESENT
    assert "cannot be read" in refused.reason
    info = engine.info(ESTOP)
    assert info is not None and info.latched
    engine.update(inputs())  # the link is back and the cause is really gone
    done, _ = engine.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR, "inspected")
    assert done.done


def test_unacked_latched_alarm_after_reset_still_wants_its_ack() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.ESTOP))
    engine.update(inputs())
    assert state(engine, ESTOP) is AlarmState.UNACK_ACTIVE
    engine.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR)
    assert state(engine, ESTOP) is AlarmState.RETURNED_UNACK


async def test_on_delay_ignores_a_blip_and_off_delay_rides_through_bounces() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.LINK_DOWN))
    await clock.advance(0.5)
    engine.update(inputs())
    await clock.advance(2)
    assert engine.tick() == [] and state(engine, LINK) is AlarmState.NORMAL
    engine.update(inputs(R.LINK_DOWN))
    await clock.advance(0.9)
    assert engine.tick() == []
    due = engine.next_due_ns()
    assert due is not None and due == clock.monotonic_ns() + 100_000_000
    await clock.advance(0.1)
    assert events(engine.tick(), LINK)[0] == "activate"
    # The door's off-delay (1 s) keeps one activation through a 100 ms bounce.
    engine.update(inputs(R.GUARD_DOOR_OPEN))
    engine.act(DOOR, AlarmAction.ACK, "op1", OPERATOR)
    engine.update(inputs())
    await clock.advance(0.1)
    engine.update(inputs(R.GUARD_DOOR_OPEN))
    assert state(engine, DOOR) is AlarmState.ACK_ACTIVE


async def test_timed_shelve_hides_the_alarm_and_expires_on_its_own() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.IMAGE_CORRUPT))
    operator, _ = engine.act(IMAGE, AlarmAction.SHELVE, "op1", OPERATOR, "known", 60)
    assert operator.refusal is ActionRefusal.ROLE
    no_reason, _ = engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "  ", 60)
    assert no_reason.refusal is ActionRefusal.REASON_REQUIRED
    too_long, _ = engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "x", 8 * 3600 + 1)
    assert too_long.refusal is ActionRefusal.DURATION_TOO_LONG
    done, _ = engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "PLC swap", 60)
    assert done.done
    info = engine.info(IMAGE)
    assert info is not None and info.shelved and info.state is AlarmState.NORMAL
    assert info.shelved_until_ns == clock.wall_ns() + 60 * 1_000_000_000
    await clock.advance(59)
    assert engine.tick() == []
    await clock.advance(1)
    assert events(engine.tick(), IMAGE) == ["shelve_expired", "activate", "first_out"]
    assert state(engine, IMAGE) is AlarmState.UNACK_ACTIVE


def test_one_shot_shelve_ends_when_the_alarm_returns_to_normal() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.IMAGE_CORRUPT))
    engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "known fault", 0)
    engine.update(inputs(R.IMAGE_CORRUPT))
    assert engine.info(IMAGE).shelved  # type: ignore[union-attr]
    assert events(engine.update(inputs()), IMAGE) == ["shelve_ended"]
    assert engine.active() == []
    engine.update(inputs(R.IMAGE_CORRUPT))
    assert state(engine, IMAGE) is AlarmState.UNACK_ACTIVE


def test_unshelve_reannunciates_a_standing_condition() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.IMAGE_CORRUPT))
    not_shelved, _ = engine.act(IMAGE, AlarmAction.UNSHELVE, "sup1", SUPERVISOR)
    assert not_shelved.refusal is ActionRefusal.NOT_SHELVED
    engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "x", 600)
    result, entries = engine.act(IMAGE, AlarmAction.UNSHELVE, "sup1", SUPERVISOR)
    assert result.done and [e.event for e in entries][:2] == ["unshelve", "activate"]


def test_door_open_is_suppressed_in_manual_mode_and_returns_in_auto() -> None:
    engine = engine_on(FakeClock())
    entries = engine.update(inputs(R.GUARD_DOOR_OPEN, mode=CellMode.T1))
    assert "activate" not in events(entries, DOOR) and "suppress" in events(entries, DOOR)
    info = engine.info(DOOR)
    assert info is not None and info.suppressed and info.state is AlarmState.NORMAL
    # The door is listed as suppressed, not annunciated; T1 itself is a low alarm of its own.
    assert [a.key for a in engine.active()] == [DOOR, "cell.manual_mode"]
    engine.update(inputs(R.GUARD_DOOR_OPEN, mode=CellMode.AUTO))
    assert state(engine, DOOR) is AlarmState.UNACK_ACTIVE


def test_out_of_service_is_for_admins_with_a_reason() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.IMAGE_CORRUPT))
    sup, _ = engine.act(IMAGE, AlarmAction.OUT_OF_SERVICE, "sup1", SUPERVISOR, "broken")
    assert sup.refusal is ActionRefusal.ROLE
    no_reason, _ = engine.act(IMAGE, AlarmAction.OUT_OF_SERVICE, "admin", ADMIN)
    assert no_reason.refusal is ActionRefusal.REASON_REQUIRED
    done, _ = engine.act(IMAGE, AlarmAction.OUT_OF_SERVICE, "admin", ADMIN, "sensor swap")
    assert done.done and engine.info(IMAGE).out_of_service  # type: ignore[union-attr]
    back, _ = engine.act(IMAGE, AlarmAction.RETURN_TO_SERVICE, "admin", ADMIN)
    assert back.done and state(engine, IMAGE) is AlarmState.UNACK_ACTIVE


def test_viewer_may_not_ack_and_silence_is_its_own_action() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.IMAGE_CORRUPT))
    viewer, entries = engine.act(IMAGE, AlarmAction.ACK, "viewer", VIEWER)
    assert viewer.refusal is ActionRefusal.ROLE and entries == []
    silenced, _ = engine.act(IMAGE, AlarmAction.SILENCE, "op1", OPERATOR)
    info = engine.info(IMAGE)
    assert silenced.done and info is not None
    assert info.silenced and info.state is AlarmState.UNACK_ACTIVE
    twice, _ = engine.act(IMAGE, AlarmAction.SILENCE, "op1", OPERATOR)
    assert twice.refusal is ActionRefusal.NOT_ANNUNCIATING
    unknown, _ = engine.act("no.such", AlarmAction.ACK, "op1", OPERATOR)
    assert unknown.refusal is ActionRefusal.UNKNOWN_ALARM


async def test_three_activations_in_a_minute_flag_chattering_until_quiet() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    seen: list[str] = []
    for _ in range(3):
        seen += events(engine.update(inputs(R.IMAGE_CORRUPT)), IMAGE)
        await clock.advance(1)
        seen += events(engine.update(inputs()), IMAGE)
        await clock.advance(1)
    assert seen.count("chattering") == 1
    assert engine.info(IMAGE).chattering  # type: ignore[union-attr]
    await clock.advance(60)
    assert events(engine.tick(), IMAGE) == ["chattering_ended"]


async def test_estop_is_first_out_ahead_of_what_it_causes() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.SAFETY_RESET_REQUIRED, R.SAFE_OUTPUTS_OFF, R.ESTOP))
    await clock.advance(0.5)
    engine.update(inputs(R.SAFETY_RESET_REQUIRED, R.SAFE_OUTPUTS_OFF, R.ESTOP, R.MUTING_ACTIVE))
    flags = {a.key: a.first_out for a in engine.active()}
    assert flags == {
        ESTOP: True,
        "safety.safety_reset_required": False,
        "safety.safe_outputs_off": False,
        "safety.muting_active": False,
    }
    assert next(a.key for a in engine.active()) == ESTOP
    # Long after the cascade, a new trip has its own first-out.
    await clock.advance(10)
    engine.update(
        inputs(
            R.SAFETY_RESET_REQUIRED,
            R.SAFE_OUTPUTS_OFF,
            R.ESTOP,
            R.MUTING_ACTIVE,
            R.IMAGE_CORRUPT,
        )
    )
    assert engine.info(IMAGE).first_out  # type: ignore[union-attr]


def test_robot_fault_shows_its_code() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(faulted=True, robot_fault_code=42))
    info = engine.info("robot.fault")
    assert info is not None and info.text == "Robot fault (code 42)"
    engine.update(inputs(prog_sel_status=3))
    assert engine.info("cell.program_select_refused").text.endswith("(robot not ready)")  # type: ignore[union-attr]


def test_the_list_is_sorted_by_priority_then_time() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs(R.MUTING_ACTIVE))
    engine.update(inputs(R.MUTING_ACTIVE, R.ESTOP, R.IMAGE_CORRUPT))
    assert [a.priority.value for a in engine.active()] == ["critical", "high", "low"]


# ---------------------------------------------------------------------- across a restart

_S = 1_000_000_000


def restarted(
    engine: AlarmEngine, clock: FakeClock, down_s: float
) -> tuple[AlarmEngine, FakeClock, list[str]]:
    """A new engine on a new machine clock `down_s` later (its monotonic time starts again),
    restored from the old one's snapshots; with the events the restore journalled, by key."""
    later = FakeClock(wall_ns=clock.wall_ns() + int(down_s * _S), monotonic_ns=7 * _S)
    fresh = engine_on(later)
    entries = fresh.restore(engine.snapshots())
    return fresh, later, [f"{e.key} {e.event}" for e in entries]


def shown(engine: AlarmEngine, key: str) -> AlarmInfo:
    """One point as the console shows it."""
    info = engine.info(key)
    assert info is not None
    return info


def test_a_latched_unacked_estop_comes_back_as_it_was_and_still_needs_its_reset() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.ESTOP))
    engine.update(inputs())  # released at the cell; the latch holds
    before = shown(engine, ESTOP)

    after, _, journalled = restarted(engine, clock, down_s=30)

    assert journalled == [f"{ESTOP} restored"]  # no second activation
    assert shown(after, ESTOP) == before
    assert before.state is AlarmState.UNACK_ACTIVE and before.latched and before.first_out
    unread, _ = after.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR, "inspected")
    assert unread.refusal is ActionRefusal.UNAVAILABLE, "no reset before a reading says why"
    assert after.update(inputs()) == []
    done, entries = after.act(ESTOP, AlarmAction.RESET, "op1", OPERATOR, "inspected")
    assert done.done and events(entries, ESTOP) == ["reset"]
    assert shown(after, ESTOP).state is AlarmState.RETURNED_UNACK


def test_a_condition_still_present_after_a_restart_is_not_a_second_activation() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.IMAGE_CORRUPT, faulted=True, robot_fault_code=42))
    engine.act(IMAGE, AlarmAction.ACK, "op1", OPERATOR, "seen")
    engine.act("robot.fault", AlarmAction.SILENCE, "op1", OPERATOR)
    before = {key: shown(engine, key) for key in (IMAGE, "robot.fault")}

    after, _, _ = restarted(engine, clock, down_s=5)

    assert after.update(inputs(R.IMAGE_CORRUPT, faulted=True, robot_fault_code=42)) == []
    assert {key: shown(after, key) for key in before} == before
    assert shown(after, "robot.fault").text == "Robot fault (code 42)"
    assert shown(after, "robot.fault").silenced


async def test_a_condition_gone_while_the_service_was_down_clears_as_usual() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.IMAGE_CORRUPT, R.GUARD_DOOR_OPEN))
    engine.act(DOOR, AlarmAction.ACK, "op1", OPERATOR)
    engine.act(IMAGE, AlarmAction.ACK, "op1", OPERATOR)

    after, _, _ = restarted(engine, clock, down_s=5)
    entries = after.update(inputs())

    assert events(entries, IMAGE) == ["clear"]
    assert IMAGE not in [a.key for a in after.active()]
    # The door latches: it stays acknowledged and active until someone resets it.
    assert events(entries, DOOR) == []
    assert shown(after, DOOR).state is AlarmState.ACK_ACTIVE and shown(after, DOOR).latched


async def test_a_timed_shelve_keeps_its_wall_clock_end_across_a_restart() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.IMAGE_CORRUPT))
    engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "PLC swap", 600)
    until_ns = shown(engine, IMAGE).shelved_until_ns

    after, later, _ = restarted(engine, clock, down_s=100)
    assert after.update(inputs(R.IMAGE_CORRUPT)) == []
    assert shown(after, IMAGE).shelved and shown(after, IMAGE).shelved_until_ns == until_ns
    await later.advance(499)
    assert after.tick() == []
    await later.advance(1)
    assert events(after.tick(), IMAGE) == ["shelve_expired", "activate", "first_out"]
    assert shown(after, IMAGE).state is AlarmState.UNACK_ACTIVE


def test_a_shelve_that_ended_while_the_service_was_down_ends_at_once() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.IMAGE_CORRUPT))
    engine.act(IMAGE, AlarmAction.SHELVE, "sup1", SUPERVISOR, "PLC swap", 60)

    after, _, _ = restarted(engine, clock, down_s=61)

    assert shown(after, IMAGE).shelved  # until the first reading
    assert events(after.update(inputs(R.IMAGE_CORRUPT)), IMAGE) == [
        "shelve_expired",
        "activate",
        "first_out",
    ]


async def test_a_stored_condition_found_gone_is_not_held_by_the_off_delay() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.LINK_DOWN))
    await clock.advance(1)  # its on-delay
    engine.update(inputs(R.LINK_DOWN))
    engine.act(LINK, AlarmAction.SHELVE, "sup1", SUPERVISOR, "switch swap", 60)

    after, _, _ = restarted(engine, clock, down_s=61)

    # The link came back while the service was down: the expired shelve finds nothing to show.
    assert events(after.update(inputs()), LINK) == ["shelve_expired"]
    assert shown(after, LINK).state is AlarmState.NORMAL


def test_out_of_service_and_one_shot_shelves_come_back() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.IMAGE_CORRUPT, R.MUTING_ACTIVE))
    engine.act(IMAGE, AlarmAction.OUT_OF_SERVICE, "admin", ADMIN, "sensor swap")
    engine.act("safety.muting_active", AlarmAction.SHELVE, "sup1", SUPERVISOR, "known", 0)

    after, _, journalled = restarted(engine, clock, down_s=5)

    assert sorted(journalled) == [f"{IMAGE} restored", "safety.muting_active restored"]
    assert after.update(inputs(R.IMAGE_CORRUPT, R.MUTING_ACTIVE)) == []
    assert shown(after, IMAGE).out_of_service
    assert shown(after, "safety.muting_active").shelved
    # The one-shot shelve still ends when its alarm next returns to normal.
    assert events(after.update(inputs(R.IMAGE_CORRUPT)), "safety.muting_active") == ["shelve_ended"]
    back, entries = after.act(IMAGE, AlarmAction.RETURN_TO_SERVICE, "admin", ADMIN)
    assert back.done and events(entries, IMAGE) == ["return_to_service", "activate", "first_out"]


def test_a_suppressed_door_stays_suppressed_without_a_second_suppress_row() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.GUARD_DOOR_OPEN, mode=CellMode.T1))

    in_t1, _, _ = restarted(engine, clock, down_s=5)
    assert events(in_t1.update(inputs(R.GUARD_DOOR_OPEN, mode=CellMode.T1)), DOOR) == []
    assert shown(in_t1, DOOR).suppressed

    in_auto, _, _ = restarted(engine, clock, down_s=5)
    entries = in_auto.update(inputs(R.GUARD_DOOR_OPEN, mode=CellMode.AUTO))
    assert events(entries, DOOR) == ["unsuppress", "activate", "first_out"]


async def test_a_restored_first_out_keeps_its_cascade_and_chattering_decays() -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    for _ in range(3):
        engine.update(inputs(R.IMAGE_CORRUPT))
        await clock.advance(0.1)
        engine.update(inputs())
        await clock.advance(0.1)
    await clock.advance(3)  # past the chatter's own cascade
    engine.update(inputs(R.ESTOP))
    assert shown(engine, IMAGE).chattering and shown(engine, ESTOP).first_out

    after, later, _ = restarted(engine, clock, down_s=0.5)
    # Half a second into the e-stop's cascade: what follows is not a first-out of its own.
    after.update(inputs(R.ESTOP, R.SAFE_OUTPUTS_OFF))
    assert shown(after, ESTOP).first_out
    assert not shown(after, "safety.safe_outputs_off").first_out
    assert shown(after, IMAGE).chattering
    # Its edges were not kept: the flag holds for one chatter window after the restart.
    await later.advance(59.9)
    assert after.tick() == []
    await later.advance(0.1)
    assert events(after.tick(), IMAGE) == ["chattering_ended"]


def test_a_removed_key_is_ignored_and_a_latch_no_longer_defined_is_dropped(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    engine = engine_on(clock)
    engine.update(inputs(R.ESTOP))
    engine.update(inputs())
    stored = [*engine.snapshots(), PointSnapshot("safety.retired", AlarmState.UNACK_ACTIVE)]
    unlatched = apply_overrides(DEFINITIONS, {ESTOP: {"latched": False}})
    later = FakeClock(wall_ns=clock.wall_ns() + 5 * _S)
    after = AlarmEngine(unlatched, later)

    journalled = after.restore(stored)

    assert [e.key for e in journalled] == [ESTOP]
    assert after.info("safety.retired") is None
    assert "safety.retired" in caplog.text
    assert not shown(after, ESTOP).latched
    assert events(after.update(inputs()), ESTOP) == ["clear"]
    assert shown(after, ESTOP).state is AlarmState.RETURNED_UNACK


def test_restore_comes_before_the_first_reading() -> None:
    engine = engine_on(FakeClock())
    engine.update(inputs())
    with pytest.raises(RuntimeError, match="before the first reading"):
        engine.restore([PointSnapshot(ESTOP, AlarmState.UNACK_ACTIVE, latched=True)])
