"""Builders for drive alarm tests: drive boards as the CANopen gateway would send them."""

from __future__ import annotations

import dataclasses

from alarms._definitions import AlarmInputs
from alarms._drivedefs import definitions_for
from alarms._engine import AlarmEngine
from cell import (
    Cia402State,
    DriveBoard,
    DriveEmcy,
    DriveSnapshot,
    FakeClock,
    NmtState,
)
from tests.alarms.alarm_support import running_status, snapshot

NODES = (("conveyor", 2), ("gripper", 3))


def healthy(name: str, node_id: int, **changes: object) -> DriveSnapshot:
    """A present, operational, enabled drive whose heartbeat is fresh, with `changes`."""
    base = DriveSnapshot(
        name=name,
        node_id=node_id,
        present=True,
        nmt=NmtState.OPERATIONAL,
        state=Cia402State.OPERATION_ENABLED,
        statusword=0x0237,
        heartbeat_fresh=True,
        heartbeat_age_ms=40,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def board(*changed: DriveSnapshot, bus_up: bool = True, revision: int = 1) -> DriveBoard:
    """Both drives healthy except those given."""
    by_name = {d.name: d for d in changed}
    drives = tuple(by_name.get(name, healthy(name, node)) for name, node in NODES)
    return DriveBoard(
        revision=revision,
        drives=drives,
        bus_up=bus_up,
        source="socketcand://127.0.0.1:29536/can0",
        checked_at_mono_ns=1,
        detail="" if bus_up else "the CAN bus is not connected",
    )


def emcy(code: int, register: int, text: str, *, active: bool = True) -> DriveEmcy:
    """An EMCY as the gateway decodes it."""
    return DriveEmcy(code, register, text, at_ns=1_700_000_000_000_000_000, active=active)


def reading(drives: DriveBoard, *, live: bool = True) -> AlarmInputs:
    """A safe, running cell with this drive board (live: the gateway stands behind it)."""
    return AlarmInputs(snapshot(), running_status(), frozenset(), drives, live)


def drive_engine(clock: FakeClock) -> AlarmEngine:
    """An engine on the whole table of a cell with a conveyor and a gripper drive."""
    return AlarmEngine(definitions_for(NODES), clock)
