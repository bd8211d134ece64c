"""Drive boards as the CANopen gateway would push them, for the console's drive tests."""

from __future__ import annotations

from dataclasses import replace

from cell._drivetypes import (
    DriveBoard,
    DriveEmcy,
    DriveSnapshot,
    NmtState,
    cia402_state,
)

# Statuswords (0x6041) of the states the tests need, per the CiA 402 state coding.
SWITCH_ON_DISABLED = 0x0250
OPERATION_ENABLED = 0x0237
FAULT = 0x0218

# 2026-12-18 12:00:00 UTC, when the tests' EMCY arrives.
EMCY_AT_NS = 1_797_595_200_000_000_000


def drive(
    name: str, node_id: int, statusword: int = SWITCH_ON_DISABLED, **changes: object
) -> DriveSnapshot:
    """A present, operational drive whose heartbeat is 40 ms old, in the statusword's state."""
    snapshot = DriveSnapshot(
        name=name,
        node_id=node_id,
        present=True,
        nmt=NmtState.OPERATIONAL,
        state=cia402_state(statusword),
        statusword=statusword,
        heartbeat_fresh=True,
        heartbeat_age_ms=40,
    )
    return replace(snapshot, **changes)  # type: ignore[arg-type]


def over_current(active: bool = True) -> DriveEmcy:
    """Continuous over-current (CiA 301 0x2310), current bit in the error register."""
    return DriveEmcy(
        code=0x2310,
        error_register=0x03,
        text="Continuous over-current",
        at_ns=EMCY_AT_NS,
        active=active,
    )


def board(checked_at_mono_ns: int, *drives: DriveSnapshot, revision: int = 1) -> DriveBoard:
    """A board with the bus up that the gateway stood behind at `checked_at_mono_ns`."""
    return DriveBoard(
        revision=revision,
        drives=drives,
        bus_up=True,
        source="socketcand://127.0.0.1:29536/can0",
        checked_at_mono_ns=checked_at_mono_ns,
    )


def both_switch_on_disabled(checked_at_mono_ns: int, revision: int = 1) -> DriveBoard:
    """The sim cell's drives just after boot: operational, not enabled."""
    return board(checked_at_mono_ns, drive("conveyor", 2), drive("gripper", 3), revision=revision)


def gripper_faulted(checked_at_mono_ns: int, revision: int = 2) -> DriveBoard:
    """The gripper in 402 Fault after a continuous over-current EMCY."""
    return board(
        checked_at_mono_ns,
        drive("conveyor", 2),
        drive("gripper", 3, FAULT, last_emcy=over_current()),
        revision=revision,
    )
