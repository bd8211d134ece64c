"""The drives as values: one CiA 402 drive's snapshot, the board of all of them, their commands.

`gateways.canopen` makes them from CAN traffic; every other service reads them through
`DriveStatus` (`cell._drivecaps`) and ages them on its own clock, as safety snapshots are: a
board the gateway has not stood behind within the data-age limit reads as unknown, so every
drive on it is not ok.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace

# How often the gateway re-sends an unchanged board (its check time moved on), at the most.
DRIVE_PUSH_PERIOD_S = 0.1


def push_period_s(data_age_limit_ms: int) -> float:
    """How often the gateway re-sends an unchanged board: four times within the consumers'
    data-age limit (0.125 s at the 500 ms default), never more often than DRIVE_PUSH_PERIOD_S.
    Each re-send crosses the launcher to five holders; more often would only cost CPU."""
    return max(DRIVE_PUSH_PERIOD_S, data_age_limit_ms / 4000)


# `DriveSnapshot.heartbeat_age_ms` when no heartbeat was ever heard.
NEVER_HEARD_MS = 0xFFFFFFFF


class NmtState(enum.StrEnum):
    """A node's NMT state (CiA 301), as its heartbeat or boot-up reports it."""

    UNKNOWN = "unknown"
    INITIALISING = "initialising"
    STOPPED = "stopped"
    PRE_OPERATIONAL = "pre-operational"
    OPERATIONAL = "operational"


class Cia402State(enum.StrEnum):
    """The CiA 402 power state machine's state, decoded from the statusword (0x6041)."""

    UNKNOWN = "unknown"
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value) of the statusword bits 0-3, 5 and 6 per CiA 402 (table "state coding").
_STATE_CODING: tuple[tuple[int, int, Cia402State], ...] = (
    (0x004F, 0x0000, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x004F, 0x0040, Cia402State.SWITCH_ON_DISABLED),
    (0x006F, 0x0021, Cia402State.READY_TO_SWITCH_ON),
    (0x006F, 0x0023, Cia402State.SWITCHED_ON),
    (0x006F, 0x0027, Cia402State.OPERATION_ENABLED),
    (0x006F, 0x0007, Cia402State.QUICK_STOP_ACTIVE),
    (0x004F, 0x000F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x004F, 0x0008, Cia402State.FAULT),
)


def cia402_state(statusword: int) -> Cia402State:
    """The 402 state a statusword codes; UNKNOWN for a combination the profile does not define."""
    for mask, value, state in _STATE_CODING:
        if statusword & mask == value:
            return state
    return Cia402State.UNKNOWN


class DriveAction(enum.StrEnum):
    """What a DriveCommand can ask of one drive."""

    ENABLE = "enable"
    DISABLE = "disable"
    FAULT_RESET = "fault_reset"


@dataclass(frozen=True, slots=True)
class DriveEmcy:
    """The last emergency message (EMCY, CiA 301) a drive sent."""

    code: int
    error_register: int
    # The code in words (the CiA 301 / 402 error code classes), e.g. "Continuous over-current".
    text: str
    # Wall-clock time it arrived, ns since the Unix epoch.
    at_ns: int
    # No "error reset" EMCY (code 0) has come since.
    active: bool


@dataclass(frozen=True, slots=True)
class DriveSnapshot:
    """One drive as the gateway sees it."""

    name: str
    node_id: int
    present: bool = False
    nmt: NmtState = NmtState.UNKNOWN
    state: Cia402State = Cia402State.UNKNOWN
    statusword: int = 0
    heartbeat_fresh: bool = False
    # Age of the last heartbeat when the board was checked; NEVER_HEARD_MS when none was.
    heartbeat_age_ms: int = NEVER_HEARD_MS
    # Latched by the gateway when the heartbeat stops; cleared by an approved fault reset.
    heartbeat_lost: bool = False
    last_emcy: DriveEmcy | None = None
    detail: str = ""

    @property
    def faulted(self) -> bool:
        """The drive reports a 402 fault (or is reacting to one)."""
        return self.state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE)

    @property
    def healthy(self) -> bool:
        """Present, heard, operational and not faulted: nothing about it holds the cell.
        (A healthy drive may still be disabled; that does not hold a start.)"""
        return (
            self.present
            and self.heartbeat_fresh
            and not self.heartbeat_lost
            and self.nmt is NmtState.OPERATIONAL
            and not self.faulted
        )

    @property
    def enabled(self) -> bool:
        """In 402 Operation enabled and healthy."""
        return self.healthy and self.state is Cia402State.OPERATION_ENABLED

    def problem(self) -> str:
        """Why the drive is not healthy, in words; "" when it is."""
        if not self.present:
            return f"drive {self.name} (node {self.node_id}) is missing"
        if self.heartbeat_lost or not self.heartbeat_fresh:
            return f"drive {self.name} heartbeat lost"
        if self.faulted:
            emcy = self.last_emcy
            said = f" ({emcy.text}, EMCY 0x{emcy.code:04X})" if emcy and emcy.active else ""
            return f"drive {self.name} in fault{said}"
        if self.nmt is not NmtState.OPERATIONAL:
            return f"drive {self.name} is {self.nmt.value}, not operational"
        return ""


@dataclass(frozen=True, slots=True)
class DriveBoard:
    """Every configured drive at one moment, as the gateway stands behind it."""

    revision: int
    drives: tuple[DriveSnapshot, ...]
    bus_up: bool
    source: str
    # CLOCK_MONOTONIC when the gateway last stood behind this board; 0: never checked.
    checked_at_mono_ns: int = 0
    detail: str = ""

    @classmethod
    def unknown(cls, nodes: tuple[tuple[str, int], ...], source: str, why: str) -> DriveBoard:
        """The board before anything is known (or once it can no longer be trusted)."""
        return cls(
            revision=0,
            drives=tuple(DriveSnapshot(name, node_id, detail=why) for name, node_id in nodes),
            bus_up=False,
            source=source,
            detail=why,
        )

    def drive(self, name: str) -> DriveSnapshot | None:
        """The drive of that name, None when the board has none."""
        for drive in self.drives:
            if drive.name == name:
                return drive
        return None

    def problems(self) -> tuple[str, ...]:
        """Why drives hold the cell, one sentence each; empty when every drive is healthy."""
        return tuple(p for p in (d.problem() for d in self.drives) if p)

    def lost(self, why: str) -> DriveBoard:
        """This board as a consumer must read it once it can no longer be trusted: unknown."""
        return replace(
            self,
            drives=tuple(
                replace(d, heartbeat_fresh=False, present=False, detail=why) for d in self.drives
            ),
            bus_up=False,
            detail=why,
        )

    def silent_ms_at(self, now_mono_ns: int) -> int:
        """How long the gateway has not stood behind this board at `now_mono_ns`."""
        if self.checked_at_mono_ns <= 0:
            return 0
        return max(0, (now_mono_ns - self.checked_at_mono_ns) // 1_000_000)
