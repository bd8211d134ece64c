"""The drive alarms on a fake clock: each row raised and cleared by drive boards, the latched
heartbeat, the priority from the EMCY's error class, first-out, and one status-lost alarm for a
board that cannot be believed instead of an alarm per drive."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from alarms._definitions import DEFINITIONS, apply_overrides
from alarms._drivedefs import definitions_for, drive_definitions, emcy_priority
from alarms._engine import AlarmEngine
from alarms._journal import journal_path, open_journal
from cell import (
    ActionRefusal,
    AlarmAction,
    AlarmInfo,
    AlarmPriority,
    AlarmState,
    Cia402State,
    FakeClock,
    Role,
)
from cell._drivetypes import NEVER_HEARD_MS
from tests.alarms.drive_support import NODES, board, drive_engine, emcy, healthy, reading

OPERATOR = frozenset({Role.OPERATOR})
OVER_CURRENT = emcy(0x2310, 0x03, "Continuous over-current")


def shown(engine: AlarmEngine, key: str) -> AlarmInfo:
    """One alarm point as the operator sees it."""
    info = engine.info(key)
    assert info is not None
    return info


def active_keys(engine: AlarmEngine) -> set[str]:
    """The keys of every alarm not Normal."""
    return {a.key for a in engine.active()}


def test_every_configured_drive_gets_its_rows_and_the_placeholders_are_gone() -> None:
    keys = [d.key for d in definitions_for(NODES)]
    for name in ("conveyor", "gripper"):
        for row in ("emcy", "heartbeat", "fault", "missing"):
            assert f"drive.{name}.{row}" in keys
    assert keys.count("drive.status_lost") == 1 and keys.count("drive.bus_down") == 1
    assert len(keys) == len(set(keys))
    for gone in ("drive.conveyor_fault", "drive.gripper_fault", "drive.emcy"):
        assert gone not in keys
    assert "drive.heartbeat_lost" not in keys
    assert drive_definitions(()) == ()
    assert all(d.text and d.action for d in drive_definitions(NODES))
    other = [d.key for d in drive_definitions((("press_feed", 7),))]
    assert "drive.press_feed.heartbeat" in other
    press = next(d for d in drive_definitions((("press_feed", 7),)) if d.key.endswith("missing"))
    assert press.text.startswith("Press feed drive") and "CAN node 7" in press.action


def test_a_healthy_board_raises_nothing() -> None:
    engine = drive_engine(FakeClock())
    engine.update(reading(board()))
    assert engine.active() == []


def test_an_emcy_names_its_code_in_words_and_hex_and_clears_on_the_error_reset() -> None:
    engine = drive_engine(FakeClock())
    gripper = healthy("gripper", 3, last_emcy=OVER_CURRENT)
    engine.update(reading(board(gripper)))
    alarm = shown(engine, "drive.gripper.emcy")
    assert alarm.state is AlarmState.UNACK_ACTIVE
    assert alarm.text == "Gripper drive EMCY (0x2310: Continuous over-current)"
    assert alarm.priority is AlarmPriority.HIGH
    assert "drive fault reset" in alarm.action
    reset = dataclasses.replace(gripper, last_emcy=dataclasses.replace(OVER_CURRENT, active=False))
    engine.update(reading(board(reset)))
    assert shown(engine, "drive.gripper.emcy").state is AlarmState.RETURNED_UNACK
    assert active_keys(engine) == {"drive.gripper.emcy"}


@pytest.mark.parametrize(
    ("code", "register", "priority"),
    [
        (0x2310, 0x03, AlarmPriority.HIGH),  # current
        (0x3210, 0x05, AlarmPriority.HIGH),  # DC link over-voltage
        (0x4310, 0x09, AlarmPriority.HIGH),  # drive temperature
        (0x1000, 0x02, AlarmPriority.HIGH),  # generic code, current bit in the register
        (0x2310, 0x01, AlarmPriority.HIGH),  # current class, register says only generic
        (0x8130, 0x11, AlarmPriority.MEDIUM),  # heartbeat / life guard error
        (0x1000, 0x01, AlarmPriority.MEDIUM),  # generic
        (0xFF01, 0x80, AlarmPriority.MEDIUM),  # manufacturer-specific
        (0x6100, 0x01, AlarmPriority.MEDIUM),  # internal software
    ],
)
def test_the_emcy_priority_comes_from_its_error_class(
    code: int, register: int, priority: AlarmPriority
) -> None:
    assert emcy_priority(code, register) is priority


def test_the_emcy_priority_is_the_activations_and_goes_to_the_journal() -> None:
    engine = drive_engine(FakeClock())
    comms = emcy(0x8130, 0x11, "Life guard error or heartbeat error")
    entries = engine.update(reading(board(healthy("conveyor", 2, last_emcy=comms))))
    activation = next(e for e in entries if e.event == "activate")
    assert activation.key == "drive.conveyor.emcy"
    assert activation.priority is AlarmPriority.MEDIUM
    assert activation.value == "0x8130: Life guard error or heartbeat error"
    assert shown(engine, "drive.conveyor.emcy").priority is AlarmPriority.MEDIUM


def test_a_site_priority_override_replaces_the_emcy_class() -> None:
    table = apply_overrides(definitions_for(NODES), {"drive.gripper.emcy": {"priority": "low"}})
    engine = AlarmEngine(table, FakeClock())
    engine.update(reading(board(healthy("gripper", 3, last_emcy=OVER_CURRENT))))
    assert shown(engine, "drive.gripper.emcy").priority is AlarmPriority.LOW


def test_the_heartbeat_alarm_latches_and_resets_once_the_drive_is_heard_again() -> None:
    engine = drive_engine(FakeClock())
    engine.update(reading(board()))
    lost = healthy("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True, heartbeat_age_ms=312)
    entries = engine.update(reading(board(lost)))
    assert [e.event for e in entries if e.key == "drive.conveyor.heartbeat"] == [
        "activate",
        "first_out",
    ]
    alarm = shown(engine, "drive.conveyor.heartbeat")
    assert alarm.latched and alarm.priority is AlarmPriority.HIGH
    assert alarm.text == "Conveyor drive heartbeat lost (none for 312 ms)"
    assert "CAN cable and power" in alarm.action and "reset the alarm" in alarm.action
    refused, _ = engine.act("drive.conveyor.heartbeat", AlarmAction.RESET, "op1", OPERATOR)
    assert refused.refusal is ActionRefusal.CONDITION_PRESENT
    # Heard again, while the gateway still holds its own latch until the drive fault reset:
    # the alarm stays until a person resets it, and the reset is allowed now.
    back = dataclasses.replace(lost, heartbeat_fresh=True, heartbeat_age_ms=20)
    engine.update(reading(board(back)))
    assert shown(engine, "drive.conveyor.heartbeat").state is AlarmState.UNACK_ACTIVE
    done, _ = engine.act("drive.conveyor.heartbeat", AlarmAction.RESET, "op1", OPERATOR, "cable")
    assert done.done
    engine.act("drive.conveyor.heartbeat", AlarmAction.ACK, "op1", OPERATOR)
    assert engine.active() == []


def test_a_heard_drive_whose_heartbeat_goes_stale_alarms_before_the_gateway_latches() -> None:
    engine = drive_engine(FakeClock())
    stale = healthy("gripper", 3, heartbeat_fresh=False, heartbeat_age_ms=350)
    engine.update(reading(board(stale)))
    assert active_keys(engine) == {"drive.gripper.heartbeat"}


def test_a_drive_not_heard_yet_is_not_a_heartbeat_loss() -> None:
    engine = drive_engine(FakeClock())
    booting = healthy("gripper", 3, heartbeat_fresh=False, heartbeat_age_ms=NEVER_HEARD_MS)
    engine.update(reading(board(booting)))
    assert engine.active() == []


async def test_a_drive_missing_at_boot_is_one_alarm_after_its_on_delay() -> None:
    clock = FakeClock()
    engine = drive_engine(clock)
    missing = healthy(
        "gripper",
        3,
        present=False,
        heartbeat_fresh=False,
        heartbeat_age_ms=NEVER_HEARD_MS,
        state=Cia402State.UNKNOWN,
        detail="no SDO answer; retrying in 2 s",
    )
    engine.update(reading(board(missing)))
    await clock.advance(4.9)
    engine.tick()
    assert engine.active() == []
    await clock.advance(0.1)
    engine.tick()
    assert active_keys(engine) == {"drive.gripper.missing"}
    assert "CAN node 3" in shown(engine, "drive.gripper.missing").action
    engine.update(reading(board()))
    assert shown(engine, "drive.gripper.missing").state is AlarmState.RETURNED_UNACK


def test_a_fault_with_or_without_an_emcy_is_active_while_the_drive_is_faulted() -> None:
    engine = drive_engine(FakeClock())
    bare = healthy("conveyor", 2, state=Cia402State.FAULT, statusword=0x0218)
    engine.update(reading(board(bare)))
    assert shown(engine, "drive.conveyor.fault").text == (
        "Conveyor drive in fault (no EMCY, statusword 0x0218)"
    )
    engine.update(reading(board()))
    assert shown(engine, "drive.conveyor.fault").state is AlarmState.RETURNED_UNACK
    engine.act("drive.conveyor.fault", AlarmAction.ACK, "op1", OPERATOR)
    with_emcy = healthy("gripper", 3, state=Cia402State.FAULT, last_emcy=OVER_CURRENT)
    engine.update(reading(board(with_emcy)))
    assert active_keys(engine) == {"drive.gripper.fault", "drive.gripper.emcy"}
    assert "EMCY 0x2310: Continuous over-current" in shown(engine, "drive.gripper.fault").text


async def test_a_heartbeat_loss_followed_by_a_fault_of_the_same_drive_marks_the_loss_first() -> (
    None
):
    clock = FakeClock()
    engine = drive_engine(clock)
    engine.update(reading(board()))
    lost = healthy("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True, heartbeat_age_ms=310)
    engine.update(reading(board(lost)))
    await clock.advance(0.4)
    faulted = dataclasses.replace(lost, state=Cia402State.FAULT, statusword=0x0218)
    engine.update(reading(board(faulted)))
    assert shown(engine, "drive.conveyor.heartbeat").first_out
    assert not shown(engine, "drive.conveyor.fault").first_out
    assert next(a.key for a in engine.active()) == "drive.conveyor.heartbeat"


async def test_a_board_that_cannot_be_believed_is_one_status_lost_alarm_not_one_per_drive() -> None:
    clock = FakeClock()
    engine = drive_engine(clock)
    engine.update(reading(board()))
    lost = board().lost("nothing from gateways.canopen for 512 ms")
    engine.update(reading(lost, live=False))
    assert engine.active() == []  # the on-delay rides through a restart of the gateway
    await clock.advance(1.0)
    engine.tick()
    assert active_keys(engine) == {"drive.status_lost"}
    alarm = shown(engine, "drive.status_lost")
    assert alarm.priority is AlarmPriority.MEDIUM
    assert alarm.text == (
        "No drive state from the CANopen gateway (nothing from gateways.canopen for 512 ms)"
    )
    engine.update(reading(board()))
    assert shown(engine, "drive.status_lost").state is AlarmState.RETURNED_UNACK
    assert active_keys(engine) == {"drive.status_lost"}


async def test_a_gateway_up_with_its_bus_down_is_one_bus_down_alarm() -> None:
    clock = FakeClock()
    engine = drive_engine(clock)
    silent = tuple(
        healthy(name, node, heartbeat_fresh=False, heartbeat_lost=True) for name, node in NODES
    )
    engine.update(reading(board(*silent, bus_up=False)))
    await clock.advance(1.0)
    engine.tick()
    assert active_keys(engine) == {"drive.bus_down"}
    assert shown(engine, "drive.bus_down").priority is AlarmPriority.HIGH


def test_a_latched_heartbeat_cannot_be_reset_while_the_board_is_lost() -> None:
    engine = drive_engine(FakeClock())
    lost = healthy("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True, heartbeat_age_ms=300)
    engine.update(reading(board(lost)))
    engine.update(reading(board().lost("nothing from gateways.canopen"), live=False))
    refused, _ = engine.act("drive.conveyor.heartbeat", AlarmAction.RESET, "op1", OPERATOR)
    assert refused.refusal is ActionRefusal.CONDITION_PRESENT
    assert "drives' state cannot be read" in refused.reason


def test_drive_rows_are_silent_where_no_drive_feed_is_wired() -> None:
    # The in-process services of older tests run without a drive feed: no status-lost alarm.
    from tests.alarms.alarm_support import inputs

    engine = drive_engine(FakeClock())
    engine.update(inputs())
    assert engine.active() == []
    assert {d.key for d in DEFINITIONS} < {d.key for d in definitions_for(NODES)}


async def test_an_emcy_priority_is_carried_over_a_restart(tmp_path: Path) -> None:
    clock = FakeClock()
    engine = drive_engine(clock)
    comms = emcy(0x8130, 0x11, "Life guard error or heartbeat error")
    entries = engine.update(reading(board(healthy("gripper", 3, last_emcy=comms))))
    async with open_journal(journal_path(tmp_path)) as journal:
        await journal.append_many(entries, engine.snapshots())
    async with open_journal(journal_path(tmp_path)) as journal:
        standing = await journal.standing()
    after = drive_engine(clock)
    after.restore(standing)
    alarm = shown(after, "drive.gripper.emcy")
    assert alarm.state is AlarmState.UNACK_ACTIVE and alarm.priority is AlarmPriority.MEDIUM
    assert "0x8130" in alarm.text


def test_a_new_emcy_while_one_stands_changes_the_words_and_priority_and_asks_again() -> None:
    engine = drive_engine(FakeClock())
    comms = emcy(0x8130, 0x11, "Life guard error or heartbeat error")
    engine.update(reading(board(healthy("gripper", 3, last_emcy=comms))))
    engine.act("drive.gripper.emcy", AlarmAction.ACK, "op1", OPERATOR)
    assert shown(engine, "drive.gripper.emcy").state is AlarmState.ACK_ACTIVE
    entries = engine.update(reading(board(healthy("gripper", 3, last_emcy=OVER_CURRENT))))
    changed = [e for e in entries if e.key == "drive.gripper.emcy"]
    assert [(e.event, e.value) for e in changed] == [
        ("cause_changed", "0x2310: Continuous over-current")
    ]
    alarm = shown(engine, "drive.gripper.emcy")
    assert alarm.state is AlarmState.UNACK_ACTIVE and alarm.priority is AlarmPriority.HIGH
    assert "0x2310" in alarm.text
    # The same EMCY seen again is no news.
    again = engine.update(reading(board(healthy("gripper", 3, last_emcy=OVER_CURRENT))))
    assert [e for e in again if e.key == "drive.gripper.emcy"] == []
