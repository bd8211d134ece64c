"""The values the simulated cell takes and gives: its inputs, its requests, what a scan publishes.

Frozen dataclasses and enums. `SimulatedCell` (`mockplc._cell`) reads `FieldInputs`,
`SupervisorRequests` and `ImageFaults` at each scan and answers with a `ScanResult`, its
`CellEvent`s and the `CommandRecord` of any command it executed.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field

from mockplc._registers import CommandResult, RobotMode

ESTOP_CIRCUIT_COUNT = 3
GUARD_DOOR_COUNT = 2
ALL_ESTOPS_HEALTHY = (1 << ESTOP_CIRCUIT_COUNT) - 1
ALL_DOORS_CLOSED = (1 << GUARD_DOOR_COUNT) - 1


class OperatingMode(enum.StrEnum):
    """Position of the cell's operating-mode selector switch."""

    AUTO = "auto"
    T1 = "t1"
    T2 = "t2"


class DriveReadiness(enum.StrEnum):
    """What the PLC reads of a CANopen drive's state: enabled, not enabled, or faulted.

    A drive that is missing from the bus reads as a fault, as its contacts would.
    """

    NOT_ENABLED = "not-enabled"
    ENABLED = "enabled"
    FAULT = "fault"


@dataclass(frozen=True, slots=True)
class FieldInputs:
    """The physical inputs the PLC reads each scan: buttons, switches, sensors."""

    estop_circuits_healthy: int = ALL_ESTOPS_HEALTHY
    guard_doors_closed: int = ALL_DOORS_CLOSED
    light_curtain_clear: bool = True
    safety_plc_fault_code: int = 0
    operating_mode: OperatingMode = OperatingMode.AUTO
    # XORed onto PART_SENSORS, so a chattering sensor flickers whatever the cell does.
    part_sensor_flip: int = 0
    # Safety signals toggling right now; the reset button refuses while any of them chatters.
    chattering: tuple[str, ...] = ()
    # The drives as they boot: present, not enabled. The conveyor runs only when enabled.
    conveyor_drive: DriveReadiness = DriveReadiness.NOT_ENABLED
    gripper_drive: DriveReadiness = DriveReadiness.NOT_ENABLED


@dataclass(frozen=True, slots=True)
class ImageFaults:
    """Faults in how the PLC publishes its image, not in the cell itself."""

    freeze_plc_heartbeat: bool = False
    freeze_safety_heartbeat: bool = False
    inverse_mismatch: bool = False
    status_invalid: bool = False
    wrong_map_version: bool = False


@dataclass(frozen=True, slots=True)
class SupervisorRequests:
    """The supervisor's request block (registers 100..104) as the scan reads it."""

    heartbeat: int = 0
    program: int = 0
    command: int = 0
    command_seq: int = 0
    speed_override_pct: int = 100
    # Whether the write that last changed CMD_SEQ also carried CMD / PROG_REQ: a command is
    # only taken from one request, never pieced together from separate writes.
    command_in_seq_write: bool = True
    program_in_seq_write: bool = True


@dataclass(frozen=True, slots=True)
class CellEvent:
    """Something the PLC did that an operator of the mock wants in the log."""

    name: str
    fields: Mapping[str, int | str] = field(default_factory=dict)


class CommandSource(enum.StrEnum):
    """Who gave a command: the supervisor's request block, or the cell's own operator panel."""

    SUPERVISOR = "supervisor"
    LOCAL = "local"


@dataclass(frozen=True, slots=True)
class RunCounters:
    """CYCLE_COUNT, PARTS_GOOD and PARTS_BAD as they read at one moment."""

    cycle_count: int
    parts_good: int
    parts_bad: int


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """One command the PLC executed, accepted or refused, and what it changed."""

    source: CommandSource
    # The CMD code as given; an unknown code is kept as its number.
    command: int
    result: CommandResult
    mode_before: RobotMode
    mode_after: RobotMode
    # The CMD_SEQ value that carried it; None for a local command, which has none.
    seq: int | None = None
    # PROG_REQ for SELECT_PROGRAM, the program started for START (0: none selected).
    program: int | None = None
    # START only: the counters just before it (an accepted START then resets them).
    counters_before: RunCounters | None = None


@dataclass(frozen=True, slots=True)
class ScanResult:
    """What one scan publishes: the status block and the clamped speed override."""

    status: tuple[int, ...]
    speed_override_pct: int
    events: tuple[CellEvent, ...]
    # The command this scan executed on a change of CMD_SEQ, if any.
    commands: tuple[CommandRecord, ...] = ()


@dataclass(frozen=True, slots=True)
class SafetyResetOutcome:
    """Result of pressing the physical safety-reset button."""

    accepted: bool
    was_required: bool
    remaining_causes: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class LocalStartOutcome:
    """Result of a start from the cell's own operator panel: its record and any refusal."""

    record: CommandRecord
    # Why the PLC refused it, in words; empty when the program started.
    refusal: str = ""
    events: tuple[CellEvent, ...] = ()

    @property
    def accepted(self) -> bool:
        """Whether the program started."""
        return self.record.result is CommandResult.OK
