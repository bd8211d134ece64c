"""The simulated robot cell and the PLC logic around it.

Pure: no I/O and no clock of its own. Each call to `SimulatedCell.scan` is one PLC scan at the
monotonic time it is given, so tests drive it with a fake clock and never sleep.
"""

from __future__ import annotations

import enum
import random
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from mockplc._registers import (
    MAP_VERSION_VALUE,
    STATUS_BLOCK_END,
    Command,
    CommandResult,
    CommWatchdogBit,
    ConveyorState,
    GripperState,
    PartSensor,
    PlcState,
    ProgSelStatus,
    Reg,
    RobotMode,
    RobotStatusBit,
    SafetyBit,
    StopCause,
)

ESTOP_CIRCUIT_COUNT = 3
GUARD_DOOR_COUNT = 2
ALL_ESTOPS_HEALTHY = (1 << ESTOP_CIRCUIT_COUNT) - 1
ALL_DOORS_CLOSED = (1 << GUARD_DOOR_COUNT) - 1
COMM_TIMEOUT_S = 0.5
# What `corrupt-image version` shows: a major version no client of this map may accept.
WRONG_MAP_VERSION = 0x0200
_U16 = 0xFFFF


@dataclass(frozen=True, slots=True)
class ProgramSpec:
    """One robot program: how long a cycle takes and what it yields."""

    number: int
    name: str
    cycle_time_ms: int
    parts_per_cycle: int
    reject_rate: float
    doc: str


PROGRAMS: tuple[ProgramSpec, ...] = (
    ProgramSpec(1, "pick-and-place", 1000, 1, 0.05, "infeed conveyor to fixture"),
    ProgramSpec(2, "palletize", 2000, 4, 0.02, "four parts onto a pallet layer"),
    ProgramSpec(3, "machine-tend", 3000, 1, 0.10, "load and unload a machine"),
    ProgramSpec(4, "inspect", 1500, 2, 0.20, "vision check of two parts, rejects to the chute"),
    ProgramSpec(5, "deburr", 5000, 1, 0.08, "deburring path on one part"),
    ProgramSpec(6, "long-weld", 30000, 1, 0.0, "one long seam, 30 s"),
)


class OperatingMode(enum.StrEnum):
    """Position of the cell's operating-mode selector switch."""

    AUTO = "auto"
    T1 = "t1"
    T2 = "t2"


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


def _pack(bits: Iterable[tuple[enum.IntFlag, bool]]) -> int:
    """A register value from (bit, set) pairs."""
    word = 0
    for bit, on in bits:
        if on:
            word |= int(bit)
    return word


class _Run(enum.Enum):
    IDLE = enum.auto()
    RUNNING = enum.auto()
    HELD = enum.auto()


def safety_causes(inputs: FieldInputs) -> list[tuple[StopCause, str]]:
    """Every safety condition that is not met, in first-out priority order."""
    causes: list[tuple[StopCause, str]] = []
    for circuit in range(ESTOP_CIRCUIT_COUNT):
        if not inputs.estop_circuits_healthy >> circuit & 1:
            causes.append((StopCause.ESTOP, f"e-stop circuit {circuit} pressed"))
    for door in range(GUARD_DOOR_COUNT):
        if not inputs.guard_doors_closed >> door & 1:
            causes.append((StopCause.GUARD, f"guard door {door} open"))
    if not inputs.light_curtain_clear:
        causes.append((StopCause.LIGHT_CURTAIN, "light curtain interrupted"))
    if inputs.safety_plc_fault_code:
        causes.append(
            (StopCause.SAFETY_PLC_FAULT, f"safety PLC fault {inputs.safety_plc_fault_code}")
        )
    return causes


class SimulatedCell:
    """The robot cell behind the mock PLC, with the PLC's own interlocks."""

    def __init__(
        self,
        *,
        boot_s: float,
        seed: int = 0,
        programs: Sequence[ProgramSpec] = PROGRAMS,
        comm_timeout_s: float = COMM_TIMEOUT_S,
    ) -> None:
        self._boot_s = boot_s
        self._programs = {program.number: program for program in programs}
        self._comm_timeout_s = comm_timeout_s
        self._rng = random.Random(seed)
        self._last_scan_s: float | None = None
        self._speed_pct = 100
        self._scan_time_ms = 0
        self._plc_heartbeat = 0
        self._safety_heartbeat = 0
        self._last_safety_word: int | None = None
        self._safety_event_counter = 0
        # The register holds 0 at boot, so the first supervisor write of any other value counts.
        self._last_sup_heartbeat = 0
        self._sup_heartbeat_seen_s: float | None = None
        self._comm_ok = False
        self._reset_required = False
        self._stop_cause = StopCause.NONE
        self._operating_mode = OperatingMode.AUTO
        self._inputs = FieldInputs()
        self._causes: list[tuple[StopCause, str]] = []
        self._run = _Run.IDLE
        self._selected = 0
        self._sel_ack = 0
        self._sel_status = ProgSelStatus.IDLE
        self._last_seq = 0
        self._cmd_result = CommandResult.OK
        self._robot_fault_code = 0
        self._at_home = True
        self._cycle_count = 0
        self._cycle_time_ms = 0
        self._parts_good = 0
        self._parts_bad = 0
        self._motion_s = 0.0
        self._progress_updated_s = boot_s
        self._cycle_started_s = boot_s
        self._last_cycle_rejected = False

    @property
    def robot_fault_code(self) -> int:
        """The latched robot fault code, 0 when the robot has no fault."""
        return self._robot_fault_code

    @property
    def safety_reset_required(self) -> bool:
        """Whether the safety stop is latched and waits for the physical reset."""
        return self._reset_required

    def scan(
        self,
        now_s: float,
        requests: SupervisorRequests,
        inputs: FieldInputs,
        image_faults: ImageFaults | None = None,
    ) -> ScanResult:
        """Run one PLC scan at monotonic time `now_s` and return the published status."""
        events: list[CellEvent] = []
        faults = image_faults or ImageFaults()
        if self._last_scan_s is not None:
            self._scan_time_ms = min(round((now_s - self._last_scan_s) * 1000), _U16)
        self._last_scan_s = now_s
        if not faults.freeze_plc_heartbeat:
            self._plc_heartbeat = (self._plc_heartbeat + 1) & _U16
        if not faults.freeze_safety_heartbeat:
            self._safety_heartbeat = (self._safety_heartbeat + 1) & _U16
        self._inputs = inputs
        self._causes = safety_causes(inputs)
        self._watch_supervisor(now_s, requests.heartbeat, events)
        self._apply_interlocks(inputs, events)
        speed_pct = self._speed_pct = min(requests.speed_override_pct, 100)
        commands: tuple[CommandRecord, ...] = ()
        if requests.command_seq != self._last_seq:
            commands = (self._execute(now_s, requests, events),)
        self._advance(now_s, speed_pct, events)
        return ScanResult(self._render(now_s, faults), speed_pct, tuple(events), commands)

    def sense(
        self, now_s: float, inputs: FieldInputs, image_faults: ImageFaults | None = None
    ) -> ScanResult:
        """Take new inputs between scans: a trip latches at once, however short it was.

        Counters and the cycle do not move; the returned status shows the change right away.
        """
        events: list[CellEvent] = []
        self._inputs = inputs
        self._causes = safety_causes(inputs)
        self._apply_interlocks(inputs, events)
        status = self._render(now_s, image_faults or ImageFaults())
        return ScanResult(status, self._speed_pct, tuple(events))

    def press_safety_reset(self, inputs: FieldInputs) -> SafetyResetOutcome:
        """Press the physical reset button: unlatch the safety stop if no cause remains."""
        remaining = tuple(text for _, text in safety_causes(inputs)) + tuple(
            f"{signal} chattering" for signal in inputs.chattering
        )
        if remaining:
            return SafetyResetOutcome(False, self._reset_required, remaining)
        was_required = self._reset_required
        if was_required:
            self._reset_required = False
            self._stop_cause = StopCause.NONE
        return SafetyResetOutcome(True, was_required)

    def raise_robot_fault(self, code: int) -> tuple[CellEvent, ...]:
        """Latch a robot controller fault; a running program is aborted."""
        self._robot_fault_code = code & _U16 or 1
        events = [CellEvent("robot_fault", {"code": self._robot_fault_code})]
        self._abort("robot fault", events)
        return tuple(events)

    def clear_robot_fault(self) -> None:
        """Clear the robot fault as the pendant's reset would."""
        self._robot_fault_code = 0

    def start_locally(self, now_s: float, program: int | None = None) -> LocalStartOutcome:
        """Select and start a program from the cell's own panel, bypassing the supervisor.

        `program` None means the one selected now, else 1. Only the PLC's own interlocks apply
        (safe, AUTO, no robot fault, robot idle); the supervisor's request block, CMD_ACK_SEQ,
        CMD_RESULT and PROG_SEL_STATUS stay as they are, so nothing reads as a supervisor command.
        """
        number = program if program is not None else self._selected or 1
        mode_before, counters = self._robot_mode(), self._counters()
        result, refusal = self._local_start_check(number)
        events: list[CellEvent] = []
        if result is CommandResult.OK:
            self._selected = self._sel_ack = number
            self._begin_run(now_s)
            events.append(CellEvent("local_start", {"program": number}))
        else:
            events.append(CellEvent("local_start_refused", {"program": number, "reason": refusal}))
        record = CommandRecord(
            CommandSource.LOCAL,
            Command.START,
            result,
            mode_before,
            self._robot_mode(),
            program=number,
            counters_before=counters,
        )
        return LocalStartOutcome(record, refusal, tuple(events))

    def _local_start_check(self, program: int) -> tuple[CommandResult, str]:
        if program not in self._programs:
            return CommandResult.INVALID, f"no program {program}"
        if self._causes:
            causes = "; ".join(text for _, text in self._causes)
            return CommandResult.SAFETY_NOT_OK, f"safety not OK: {causes}"
        if self._reset_required:
            return CommandResult.SAFETY_NOT_OK, "safety stop latched, press safety-reset first"
        if not self._auto:
            return CommandResult.NOT_ALLOWED, f"mode selector in {self._operating_mode}, not auto"
        if self._robot_fault_code:
            return CommandResult.NOT_ALLOWED, f"robot fault {self._robot_fault_code}"
        if self._run is _Run.RUNNING:
            return CommandResult.NOT_ALLOWED, f"program {self._selected} is already running"
        if self._run is _Run.HELD:
            return CommandResult.NOT_ALLOWED, f"program {self._selected} is held"
        return CommandResult.OK, ""

    # -- scan steps ------------------------------------------------------------------------

    def _watch_supervisor(self, now_s: float, heartbeat: int, events: list[CellEvent]) -> None:
        if heartbeat != self._last_sup_heartbeat:
            self._last_sup_heartbeat = heartbeat
            self._sup_heartbeat_seen_s = now_s
        seen = self._sup_heartbeat_seen_s
        comm_ok = seen is not None and now_s - seen < self._comm_timeout_s
        if comm_ok == self._comm_ok:
            return
        self._comm_ok = comm_ok
        if comm_ok:
            events.append(CellEvent("comm_watchdog_restored"))
            return
        events.append(CellEvent("comm_watchdog_lost"))
        if self._run is not _Run.IDLE:
            # The PLC stops the cycle itself: a dead supervisor must not leave the robot running.
            self._abort("supervisor heartbeat lost", events)
            if not self._reset_required:
                self._stop_cause = StopCause.COMMS

    def _apply_interlocks(self, inputs: FieldInputs, events: list[CellEvent]) -> None:
        causes = self._causes
        if causes and not self._reset_required:
            self._reset_required = True
            self._stop_cause = causes[0][0]
            events.append(
                CellEvent(
                    "safety_trip",
                    {
                        "stop_cause": self._stop_cause.name,
                        "causes": "; ".join(t for _, t in causes),
                    },
                )
            )
            self._abort("safety stop", events)
        if inputs.operating_mode is not self._operating_mode:
            events.append(
                CellEvent(
                    "mode_changed",
                    {"from": self._operating_mode.value, "to": inputs.operating_mode.value},
                )
            )
            self._operating_mode = inputs.operating_mode
            self._abort("operating mode changed", events)

    def _abort(self, reason: str, events: list[CellEvent]) -> None:
        had_program = self._selected
        self._run = _Run.IDLE
        self._motion_s = 0.0
        # After an abort the supervisor has to select and start again.
        self._selected = 0
        self._sel_ack = 0
        self._sel_status = ProgSelStatus.IDLE
        if had_program:
            events.append(CellEvent("program_aborted", {"program": had_program, "reason": reason}))

    @property
    def _safe(self) -> bool:
        return not self._reset_required and not self._causes

    @property
    def _auto(self) -> bool:
        return self._operating_mode is OperatingMode.AUTO

    def _execute(
        self, now_s: float, requests: SupervisorRequests, events: list[CellEvent]
    ) -> CommandRecord:
        self._last_seq = requests.command_seq
        mode_before, counters = self._robot_mode(), self._counters()
        program: int | None = None
        try:
            command = Command(requests.command)
        except ValueError:
            result = CommandResult.INVALID
        else:
            if command is Command.SELECT_PROGRAM:
                program = requests.program
            elif command is Command.START:
                program = self._selected
            if requests.command_in_seq_write:
                result = self._dispatch(command, requests, now_s)
            else:
                result = CommandResult.INVALID
        self._cmd_result = result
        events.append(
            CellEvent(
                "command",
                {"cmd": requests.command, "seq": requests.command_seq, "result": result.name},
            )
        )
        return CommandRecord(
            CommandSource.SUPERVISOR,
            requests.command,
            result,
            mode_before,
            self._robot_mode(),
            seq=requests.command_seq,
            program=program,
            counters_before=counters if requests.command == Command.START else None,
        )

    def _counters(self) -> RunCounters:
        return RunCounters(self._cycle_count, self._parts_good, self._parts_bad)

    def _dispatch(
        self, command: Command, requests: SupervisorRequests, now_s: float
    ) -> CommandResult:
        match command:
            case Command.NONE:
                return CommandResult.OK
            case Command.SELECT_PROGRAM:
                return self._select(requests)
            case Command.START:
                return self._start(now_s)
            case Command.STOP:
                # Stopping is never refused and is idempotent; the selection stays for a restart.
                if self._run is not _Run.IDLE:
                    self._run = _Run.IDLE
                    self._motion_s = 0.0
                return CommandResult.OK
            case Command.HOLD:
                if self._run is _Run.RUNNING:
                    self._run = _Run.HELD
                    return CommandResult.OK
                return CommandResult.OK if self._run is _Run.HELD else CommandResult.NOT_ALLOWED
            case Command.RESUME:
                if not self._safe:
                    return CommandResult.SAFETY_NOT_OK
                if self._run is not _Run.HELD or not self._may_move():
                    return CommandResult.NOT_ALLOWED
                self._run = _Run.RUNNING
                self._progress_updated_s = now_s
                return CommandResult.OK
            case Command.FAULT_RESET:
                # Robot faults only: the safety latch is cleared by the physical button alone.
                if not self._auto:
                    return CommandResult.NOT_ALLOWED
                self._robot_fault_code = 0
                return CommandResult.OK
            case Command.HOME:
                if not self._safe:
                    return CommandResult.SAFETY_NOT_OK
                if self._run is not _Run.IDLE or not self._may_move():
                    return CommandResult.NOT_ALLOWED
                self._at_home = True
                return CommandResult.OK

    def _may_move(self) -> bool:
        return self._auto and not self._robot_fault_code and self._comm_ok

    def _select(self, requests: SupervisorRequests) -> CommandResult:
        if not requests.program_in_seq_write or requests.program not in self._programs:
            self._sel_status = ProgSelStatus.REJECTED_INVALID
            return CommandResult.INVALID
        if self._run is not _Run.IDLE:
            self._sel_status = ProgSelStatus.BUSY
            return CommandResult.NOT_ALLOWED
        if not self._safe:
            self._sel_status = ProgSelStatus.REJECTED_NOT_READY
            return CommandResult.SAFETY_NOT_OK
        if not self._auto or self._robot_fault_code:
            self._sel_status = ProgSelStatus.REJECTED_NOT_READY
            return CommandResult.NOT_ALLOWED
        self._selected = requests.program
        self._sel_ack = requests.program
        self._sel_status = ProgSelStatus.ACCEPTED
        return CommandResult.OK

    def _start(self, now_s: float) -> CommandResult:
        if not self._safe:
            return CommandResult.SAFETY_NOT_OK
        if self._run is not _Run.IDLE or not self._selected or not self._may_move():
            return CommandResult.NOT_ALLOWED
        self._begin_run(now_s)
        return CommandResult.OK

    def _begin_run(self, now_s: float) -> None:
        self._run = _Run.RUNNING
        self._cycle_count = 0
        self._cycle_time_ms = 0
        self._parts_good = 0
        self._parts_bad = 0
        self._motion_s = 0.0
        self._progress_updated_s = now_s
        self._cycle_started_s = now_s
        self._last_cycle_rejected = False
        self._at_home = False
        if self._stop_cause is StopCause.COMMS:
            self._stop_cause = StopCause.NONE

    def _advance(self, now_s: float, speed_pct: int, events: list[CellEvent]) -> None:
        if self._run is not _Run.RUNNING:
            return
        program = self._programs[self._selected]
        elapsed_s = max(0.0, now_s - self._progress_updated_s)
        self._progress_updated_s = now_s
        speed = speed_pct / 100
        if speed <= 0:
            return
        # Motion time at full speed, not a fraction, so cycle ends are exact on a coarse clock.
        self._motion_s += elapsed_s * speed
        cycle_s = program.cycle_time_ms / 1000
        while self._motion_s >= cycle_s:
            self._motion_s -= cycle_s
            completed_s = now_s - self._motion_s / speed
            self._cycle_time_ms = min(round((completed_s - self._cycle_started_s) * 1000), _U16)
            self._cycle_started_s = completed_s
            self._complete_cycle(program, events)

    def _complete_cycle(self, program: ProgramSpec, events: list[CellEvent]) -> None:
        bad = sum(self._rng.random() < program.reject_rate for _ in range(program.parts_per_cycle))
        good = program.parts_per_cycle - bad
        self._cycle_count = (self._cycle_count + 1) & _U16
        self._parts_good = (self._parts_good + good) & _U16
        self._parts_bad = (self._parts_bad + bad) & _U16
        self._last_cycle_rejected = bad > 0
        events.append(
            CellEvent(
                "cycle_completed",
                {
                    "program": program.number,
                    "cycle": self._cycle_count,
                    "cycle_time_ms": self._cycle_time_ms,
                    "good": good,
                    "bad": bad,
                },
            )
        )

    # -- publishing ------------------------------------------------------------------------

    def _safety_word(self, faults: ImageFaults) -> int:
        inputs, mode = self._inputs, self._operating_mode
        doors_closed = inputs.guard_doors_closed & ALL_DOORS_CLOSED == ALL_DOORS_CLOSED
        return _pack(
            (
                (SafetyBit.ESTOP_OK, inputs.estop_circuits_healthy == ALL_ESTOPS_HEALTHY),
                (SafetyBit.GUARD_DOOR_CLOSED, doors_closed),
                (SafetyBit.GUARD_LOCKED, doors_closed),  # locks only engage on closed doors
                (SafetyBit.LIGHT_CURTAIN_CLEAR, inputs.light_curtain_clear),
                (SafetyBit.SAFETY_PLC_OK, not inputs.safety_plc_fault_code),
                (SafetyBit.SAFETY_RESET_REQUIRED, self._reset_required),
                (SafetyBit.SAFE_OUTPUTS_ON, self._safe),
                (SafetyBit.MODE_AUTO, mode is OperatingMode.AUTO),
                (SafetyBit.MODE_T1, mode is OperatingMode.T1),
                (SafetyBit.MODE_T2, mode is OperatingMode.T2),
                (SafetyBit.STATUS_VALID, not faults.status_invalid),
            )
        )

    def _robot_mode(self) -> RobotMode:
        if not self._safe:
            return RobotMode.SAFETY_STOP
        if self._robot_fault_code:
            return RobotMode.FAULT
        if not self._auto:
            return RobotMode.MANUAL
        if self._run is _Run.RUNNING:
            return RobotMode.RUNNING
        if self._run is _Run.HELD:
            return RobotMode.HELD
        return RobotMode.IDLE

    def _robot_status(self) -> int:
        safe, fault = self._safe, bool(self._robot_fault_code)
        return _pack(
            (
                (RobotStatusBit.CMD_ENABLED, self._auto),
                (RobotStatusBit.SYS_READY, safe and not fault),
                (RobotStatusBit.PROG_RUNNING, self._run is _Run.RUNNING),
                (RobotStatusBit.PROG_PAUSED, self._run is _Run.HELD),
                (RobotStatusBit.HELD, self._run is _Run.HELD),
                (RobotStatusBit.FAULT, fault),
                (RobotStatusBit.AT_HOME, self._at_home),
                (RobotStatusBit.TP_ENABLED, not self._auto),
                (RobotStatusBit.MOTORS_ON, safe and not fault),
                (RobotStatusBit.PROTECTIVE_STOP, not safe),
            )
        )

    def _process_outputs(self) -> tuple[GripperState, ConveyorState, PartSensor]:
        if self._run is _Run.IDLE:
            return GripperState.OPEN, ConveyorState.STOPPED, PartSensor.INFEED
        moving = self._run is _Run.RUNNING
        progress = self._motion_s / (self._programs[self._selected].cycle_time_ms / 1000)
        if progress < 0.15:
            chute = PartSensor.REJECT_CHUTE if self._last_cycle_rejected else PartSensor(0)
            conveyor = ConveyorState.RUNNING if moving else ConveyorState.STOPPED
            return GripperState.OPEN, conveyor, chute
        if progress < 0.25:
            return GripperState.OPEN, ConveyorState.STOPPED, PartSensor.INFEED
        if progress < 0.3:
            return GripperState.CLOSED, ConveyorState.STOPPED, PartSensor.INFEED
        if progress < 0.8:
            return GripperState.HOLDING, ConveyorState.STOPPED, PartSensor.GRIPPER
        return GripperState.OPEN, ConveyorState.STOPPED, PartSensor.OUTFEED

    def _render(self, now_s: float, faults: ImageFaults) -> tuple[int, ...]:
        status = [0] * STATUS_BLOCK_END
        uptime_s = max(0, int(now_s - self._boot_s)) & 0xFFFFFFFF
        status[Reg.MAP_VERSION] = (
            WRONG_MAP_VERSION if faults.wrong_map_version else MAP_VERSION_VALUE
        )
        status[Reg.PLC_STATE] = PlcState.RUN
        status[Reg.PLC_HEARTBEAT] = self._plc_heartbeat
        status[Reg.PLC_SCAN_TIME_MS] = self._scan_time_ms
        status[Reg.PLC_UPTIME_S] = uptime_s >> 16
        status[Reg.PLC_UPTIME_S + 1] = uptime_s & _U16
        status[Reg.COMM_WATCHDOG] = CommWatchdogBit.SUPERVISOR_SEEN if self._comm_ok else 0

        word = self._safety_word(faults)
        if self._last_safety_word is not None and word != self._last_safety_word:
            self._safety_event_counter = (self._safety_event_counter + 1) & _U16
        self._last_safety_word = word
        inverse = ~word & _U16
        if faults.inverse_mismatch:
            inverse ^= 0x0001  # one flipped bit: a check must compare every bit to see it
        status[Reg.SAFETY_STATUS] = word
        status[Reg.ESTOP_CIRCUITS] = self._inputs.estop_circuits_healthy & ALL_ESTOPS_HEALTHY
        status[Reg.GUARD_DOORS] = self._inputs.guard_doors_closed & ALL_DOORS_CLOSED
        status[Reg.SAFETY_FAULT_CODE] = self._inputs.safety_plc_fault_code & _U16
        status[Reg.STOP_CAUSE] = self._stop_cause
        status[Reg.SAFETY_EVENT_COUNTER] = self._safety_event_counter
        status[Reg.SAFETY_STATUS_INV] = inverse
        status[Reg.SAFETY_PLC_HEARTBEAT] = self._safety_heartbeat

        gripper, conveyor, sensors = self._process_outputs()
        status[Reg.ROBOT_MODE] = self._robot_mode()
        status[Reg.ROBOT_STATUS] = self._robot_status()
        status[Reg.ACTIVE_PROGRAM] = self._selected
        status[Reg.PROG_SEL_ACK] = self._sel_ack
        status[Reg.PROG_SEL_STATUS] = self._sel_status
        status[Reg.CMD_ACK_SEQ] = self._last_seq
        status[Reg.CMD_RESULT] = self._cmd_result
        status[Reg.CYCLE_COUNT] = self._cycle_count
        status[Reg.CYCLE_TIME_MS] = self._cycle_time_ms
        status[Reg.ROBOT_FAULT_CODE] = self._robot_fault_code
        status[Reg.GRIPPER_STATE] = gripper
        status[Reg.CONVEYOR_STATE] = conveyor
        status[Reg.PART_SENSORS] = (sensors ^ self._inputs.part_sensor_flip) & _U16
        status[Reg.PARTS_GOOD] = self._parts_good
        status[Reg.PARTS_BAD] = self._parts_bad
        return tuple(map(int, status))
