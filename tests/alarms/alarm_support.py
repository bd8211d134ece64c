"""Builders for alarm tests: readings with chosen reasons, an engine on a fake clock."""

from __future__ import annotations

import dataclasses

from alarms._definitions import DEFINITIONS, AlarmInputs
from alarms._engine import AlarmEngine
from cell import CellMode, CellStatus, FakeClock, RobotMode, SafetyReason, SafetySnapshot, StopCause


def snapshot(*reasons: SafetyReason, mode: CellMode = CellMode.AUTO) -> SafetySnapshot:
    """A safety snapshot with these reasons (none: safe), link up."""
    return SafetySnapshot(
        revision=1,
        ok=not reasons,
        reasons=tuple(reasons),
        stop_cause=StopCause.ESTOP if SafetyReason.ESTOP in reasons else StopCause.NONE,
        mode=mode,
        age_ms=10,
        source="test",
        taken_at_ns=0,
        event_counter=0,
        link_up=SafetyReason.LINK_DOWN not in reasons,
        checked_at_mono_ns=1,  # checked by the gateway: the engine's inputs are a live copy
    )


def running_status(**changes: object) -> CellStatus:
    """A running cell with the link up and the watchdog seen."""
    base = dataclasses.replace(
        CellStatus.unknown(),
        revision=1,
        link_up=True,
        plc_state=2,
        robot_mode=RobotMode.RUNNING,
        comm_watchdog_ok=True,
        known=True,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def inputs(*reasons: SafetyReason, mode: CellMode = CellMode.AUTO, **status: object) -> AlarmInputs:
    """Readings with these safety reasons and status fields."""
    return AlarmInputs(snapshot(*reasons, mode=mode), running_status(**status))


def engine_on(clock: FakeClock) -> AlarmEngine:
    """An engine on the shipped definitions."""
    return AlarmEngine(DEFINITIONS, clock)
