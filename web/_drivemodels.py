"""What `GET /api/drives` (and the `drives` server-sent event) answers: the drive board in words.

The console's copy of the board is aged on its own clock as safety is (`cell.mirror_drives`):
a board the CANopen gateway has not stood behind within the data-age limit is not live, and
then every drive on it reads as "Drive state unknown" — no 402 state, no NMT state, no action
offered — whatever the last board said.
"""

from __future__ import annotations

from datetime import datetime
from typing import Literal, TypeAlias

from pydantic import BaseModel, ConfigDict, Field

from cell._drivetypes import (
    NEVER_HEARD_MS,
    Cia402State,
    DriveAction,
    DriveBoard,
    DriveEmcy,
    DriveSnapshot,
    NmtState,
)
from web._models import wall_time

Condition: TypeAlias = Literal[
    "unknown", "missing", "heartbeat_lost", "fault", "not_operational", "enabled", "disabled"
]

NMT_TEXT: dict[NmtState, str] = {
    NmtState.UNKNOWN: "Unknown",
    NmtState.INITIALISING: "Initialising",
    NmtState.STOPPED: "Stopped",
    NmtState.PRE_OPERATIONAL: "Pre-operational",
    NmtState.OPERATIONAL: "Operational",
}

# The CiA 402 state names as the profile writes them, first word capitalised.
STATE_TEXT: dict[Cia402State, str] = {state: state.value.capitalize() for state in Cia402State}

CONDITION_TEXT: dict[Condition, str] = {
    "unknown": "Drive state unknown",
    "missing": "Missing",
    "heartbeat_lost": "Heartbeat lost",
    "fault": "Fault",
    "not_operational": "Not operational",
    "enabled": "Enabled",
    "disabled": "Disabled",
}

# Report by exception (ISA-101): a healthy drive, enabled or not, is not abnormal.
NORMAL_CONDITIONS = frozenset({"enabled", "disabled"})

ACTION_TEXT: dict[DriveAction, str] = {
    DriveAction.ENABLE: "Enable",
    DriveAction.DISABLE: "Disable",
    DriveAction.FAULT_RESET: "Fault reset",
}

# The 402 states from which the state machine can be driven to Operation enabled / switched off.
_ENABLE_FROM = frozenset(
    {Cia402State.SWITCH_ON_DISABLED, Cia402State.READY_TO_SWITCH_ON, Cia402State.SWITCHED_ON}
)
_DISABLE_FROM = frozenset(
    {
        Cia402State.READY_TO_SWITCH_ON,
        Cia402State.SWITCHED_ON,
        Cia402State.OPERATION_ENABLED,
        Cia402State.QUICK_STOP_ACTIVE,
    }
)


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class EmcyOut(_Response):
    """The last emergency message (EMCY, CiA 301) a drive sent."""

    code: int = Field(description="The emergency error code, e.g. 8976.")
    code_hex: str = Field(description="The same code as the manuals write it, e.g. `0x2310`.")
    text: str = Field(description="The code in words, e.g. `Continuous over-current`.")
    error_register: int = Field(description="The error register (0x1001) it carried.")
    error_register_hex: str = Field(description="The same, e.g. `0x03`.")
    at: datetime | None = Field(description="When it arrived (UTC).")
    active: bool = Field(description="No `error reset` EMCY (code 0) has come since.")


class DriveOut(_Response):
    """One CiA 402 drive as the console knows it now."""

    name: str
    node_id: int
    condition: Condition = Field(
        description="The drive in one word: unknown (no live board), missing, heartbeat_lost, "
        "fault, not_operational, enabled or disabled."
    )
    condition_text: str = Field(description="The same, in words for a person.")
    abnormal: bool = Field(description="True unless the drive is healthy (enabled or disabled).")
    present: bool
    nmt: NmtState
    nmt_text: str
    state: Cia402State = Field(description="The CiA 402 power state, from the statusword.")
    state_text: str = Field(description="The same, in words (`Operation enabled`).")
    statusword: int
    statusword_hex: str = Field(description="e.g. `0x0637`.")
    heartbeat_fresh: bool
    heartbeat_age_ms: int | None = Field(
        description="How long ago its last heartbeat was heard, now; null when none was heard "
        "or the board is not live."
    )
    heartbeat_lost: bool = Field(description="Latched; cleared by an approved fault reset.")
    healthy: bool
    enabled: bool
    last_emcy: EmcyOut | None
    problem: str = Field(description="Why the drive holds the cell, in words; empty when not.")
    detail: str
    actions: list[DriveAction] = Field(
        description="What the drive's state allows to be asked for now (each behind approval)."
    )


class DrivesOut(_Response):
    """The drive board: `GET /api/drives` and the `drives` server-sent event."""

    live: bool = Field(
        description="False when the console has no board the CANopen gateway stood behind "
        "within the data-age limit: every drive then reads as `unknown`."
    )
    bus_up: bool
    source: str
    revision: int
    age_ms: int | None = Field(
        description="How long the gateway has not stood behind the board, now; null: never."
    )
    detail: str
    drives: list[DriveOut]


def _hex(value: int, digits: int) -> str:
    return f"0x{value:0{digits}X}"


def emcy_out(emcy: DriveEmcy) -> EmcyOut:
    """An EMCY as the API says it."""
    return EmcyOut(
        code=emcy.code,
        code_hex=_hex(emcy.code, 4),
        text=emcy.text,
        error_register=emcy.error_register,
        error_register_hex=_hex(emcy.error_register, 2),
        at=wall_time(emcy.at_ns),
        active=emcy.active,
    )


def condition_of(drive: DriveSnapshot, live: bool) -> Condition:
    """The drive in one word, worst first."""
    if not live:
        return "unknown"
    if not drive.present:
        return "missing"
    if drive.heartbeat_lost or not drive.heartbeat_fresh:
        return "heartbeat_lost"
    if drive.faulted:
        return "fault"
    if drive.nmt is not NmtState.OPERATIONAL:
        return "not_operational"
    return "enabled" if drive.enabled else "disabled"


def actions_of(drive: DriveSnapshot, live: bool) -> list[DriveAction]:
    """What may be asked of the drive in its state; the approval service checks again."""
    if not live:
        return []
    allowed: list[DriveAction] = []
    if drive.healthy and drive.state in _ENABLE_FROM:
        allowed.append(DriveAction.ENABLE)
    if drive.present and drive.state in _DISABLE_FROM:
        allowed.append(DriveAction.DISABLE)
    emcy_active = drive.last_emcy is not None and drive.last_emcy.active
    if drive.faulted or drive.heartbeat_lost or emcy_active:
        allowed.append(DriveAction.FAULT_RESET)
    return allowed


def drive_out(drive: DriveSnapshot, live: bool, silent_ms: int) -> DriveOut:
    """One drive; `silent_ms` is how long the gateway has not stood behind its board."""
    condition = condition_of(drive, live)
    # Fail closed: without a live board nothing about the drive is current.
    nmt = drive.nmt if live else NmtState.UNKNOWN
    state = drive.state if live else Cia402State.UNKNOWN
    heard = live and drive.heartbeat_age_ms != NEVER_HEARD_MS
    problem = drive.problem() if live else f"drive {drive.name}: drive state unknown"
    return DriveOut(
        name=drive.name,
        node_id=drive.node_id,
        condition=condition,
        condition_text=CONDITION_TEXT[condition],
        abnormal=condition not in NORMAL_CONDITIONS,
        present=drive.present and live,
        nmt=nmt,
        nmt_text=NMT_TEXT[nmt],
        state=state,
        state_text=STATE_TEXT[state],
        statusword=drive.statusword,
        statusword_hex=_hex(drive.statusword, 4),
        heartbeat_fresh=drive.heartbeat_fresh and live,
        heartbeat_age_ms=drive.heartbeat_age_ms + silent_ms if heard else None,
        heartbeat_lost=drive.heartbeat_lost,
        healthy=drive.healthy and live,
        enabled=drive.enabled and live,
        last_emcy=None if drive.last_emcy is None else emcy_out(drive.last_emcy),
        problem=problem,
        detail=drive.detail,
        actions=actions_of(drive, live),
    )


def board_live(board: DriveBoard, now_mono_ns: int, data_age_limit_ms: int) -> bool:
    """Whether the gateway stood behind this board within the data-age limit, at `now`."""
    checked = board.checked_at_mono_ns
    return checked > 0 and now_mono_ns - checked <= data_age_limit_ms * 1_000_000


def drives_from(board: DriveBoard, now_mono_ns: int, data_age_limit_ms: int) -> DrivesOut:
    """The board as the API says it at `now_mono_ns` (CLOCK_MONOTONIC)."""
    live = board_live(board, now_mono_ns, data_age_limit_ms)
    silent_ms = board.silent_ms_at(now_mono_ns)
    detail = board.detail
    if not live and not detail:
        detail = "no current drive state from the CANopen gateway"
    return DrivesOut(
        live=live,
        bus_up=board.bus_up and live,
        source=board.source,
        revision=board.revision,
        age_ms=silent_ms if board.checked_at_mono_ns > 0 else None,
        detail=detail,
        drives=[drive_out(drive, live, silent_ms) for drive in board.drives],
    )
