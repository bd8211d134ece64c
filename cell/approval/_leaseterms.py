"""The terms of a cycle lease: how long it may live, what it knows of its program, who granted
it, and the ways it can end (each with what it means for a STOP and for a refused command)."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

from cell._approvaltypes import ApprovalRecord
from cell._types import CellMode, CommandOutcome


@dataclass(frozen=True, slots=True)
class LeasePolicy:
    """Timing of leases and of the frames they send."""

    keepalive_timeout_s: float = 3.0
    frame_deadline_s: float = 2.0
    # A cycle may take this much longer than the program says (speed override, waits for parts).
    cycle_margin: float = 1.5
    # Added once: selecting, starting, the first part arriving.
    allowance_s: float = 60.0
    trip_grace_s: float = 1.0
    # How long a stop through the gateway may take before its fate is called unknown.
    stop_timeout_s: float = 3.0

    def lifetime_s(self, runs: int, cycle_s: float) -> float:
        """How long a lease for `runs` cycles of `cycle_s` may live, time held not counted."""
        return runs * cycle_s * self.cycle_margin + self.allowance_s


@dataclass(frozen=True, slots=True)
class ProgramTiming:
    """What a lease needs to know of its program."""

    cycle_s: float = 10.0
    # A lease that expires mid-cycle lets the cycle finish (the program can stop cleanly only
    # between cycles); otherwise it stops at once.
    stop_at_cycle_end: bool = False


class LeaseEnd(enum.Enum):
    """Why a lease stopped granting anything."""

    SAFETY_TRIP = "safety_trip"
    MODE_CHANGE = "mode_change"
    EXPIRED = "expired"
    REVOKED = "revoked"
    KEEPALIVE_LOST = "keepalive_lost"
    CYCLE_LIMIT = "cycle_limit"
    ROBOT_FAULT = "robot_fault"
    DRIVE_PROBLEM = "drive_problem"
    STOPPED_OUTSIDE = "stopped_outside"
    FINISHED = "finished"
    COMMAND_FAILED = "command_failed"
    CANCELLED = "cancelled"
    SERVICE_STOPPING = "service_stopping"

    @property
    def always_stops(self) -> bool:
        """Whether a STOP is sent when the lease ends after its run, whatever the status says."""
        return self in _ALWAYS_STOP

    @property
    def plc_stops_by_itself(self) -> bool:
        """Whether the PLC stops the robot on this cause by itself (so a moment is waited)."""
        return self in _PLC_STOPS_BY_ITSELF

    @property
    def refusal(self) -> CommandOutcome:
        """The outcome a dead lease answers commands with."""
        return _REFUSALS.get(self, CommandOutcome.REJECTED_NOT_READY)


# The PLC stops the robot by itself on these: the status gets a moment to show it (when it can
# be trusted) before a STOP is sent.
_PLC_STOPS_BY_ITSELF = frozenset(
    {LeaseEnd.SAFETY_TRIP, LeaseEnd.ROBOT_FAULT, LeaseEnd.STOPPED_OUTSIDE, LeaseEnd.MODE_CHANGE}
)
# The holder asked for the cycle to end, or the count is reached: stopped in any case.
# A command whose fate is unknown (the gateway died mid-call) counts as having moved the robot.
_ALWAYS_STOP = frozenset({LeaseEnd.FINISHED, LeaseEnd.CYCLE_LIMIT, LeaseEnd.COMMAND_FAILED})
# CommandOutcome has no lease-specific member; these are the nearest in meaning.
_REFUSALS = {
    LeaseEnd.SAFETY_TRIP: CommandOutcome.REJECTED_UNSAFE,
    LeaseEnd.MODE_CHANGE: CommandOutcome.REJECTED_WRONG_MODE,
    LeaseEnd.EXPIRED: CommandOutcome.REJECTED_LATE,
}


@dataclass(frozen=True, slots=True)
class LeaseGrantInfo:
    """Who approved a lease and for what; fixed when it is minted."""

    lease_id: str
    record: ApprovalRecord
    approver: str
    approver_terminal: str
    mode_at_approval: CellMode


class ExecutionLog(Protocol):
    """The approval's durable state machine, as a lease drives it."""

    async def begin_execution(self, approval_id: str) -> str:
        """Move approved -> executing durably; "" when done, else why not."""
        ...

    async def end_execution(
        self, approval_id: str, *, started: bool, succeeded: bool, cancelled: bool, reason: str
    ) -> None:
        """Record how the approval ended: executed, failed or cancelled."""
        ...
