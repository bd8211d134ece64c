"""The simulated robot cell and the PLC logic around it.

Pure: no I/O and no clock of its own. Each call to `SimulatedCell.scan` is one PLC scan at the
monotonic time it is given, so tests drive it with a fake clock and never sleep.

The cell's state and its constructor are `mockplc._cellstate`, its command execution
`mockplc._cellcommands`, its register image `mockplc._cellimage`; the values it takes and gives
are `mockplc._celltypes` and its programs `mockplc._programs`. The values and the program table
the rest of the mock uses are re-exported here.
"""

from __future__ import annotations

from mockplc._cellcommands import CommandDispatch
from mockplc._cellimage import ImageRendering
from mockplc._cellstate import U16, Run
from mockplc._celltypes import ALL_DOORS_CLOSED as ALL_DOORS_CLOSED
from mockplc._celltypes import ALL_ESTOPS_HEALTHY as ALL_ESTOPS_HEALTHY
from mockplc._celltypes import ESTOP_CIRCUIT_COUNT as ESTOP_CIRCUIT_COUNT
from mockplc._celltypes import GUARD_DOOR_COUNT as GUARD_DOOR_COUNT
from mockplc._celltypes import CellEvent as CellEvent
from mockplc._celltypes import CommandRecord as CommandRecord
from mockplc._celltypes import (
    CommandSource,
    LocalStartOutcome,
    SafetyResetOutcome,
    ScanResult,
)
from mockplc._celltypes import FieldInputs as FieldInputs
from mockplc._celltypes import ImageFaults as ImageFaults
from mockplc._celltypes import OperatingMode as OperatingMode
from mockplc._celltypes import SupervisorRequests as SupervisorRequests
from mockplc._programs import PROGRAMS as PROGRAMS
from mockplc._programs import ProgramSpec
from mockplc._registers import Command, CommandResult, ProgSelStatus, StopCause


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


class SimulatedCell(CommandDispatch, ImageRendering):
    """The robot cell behind the mock PLC, with the PLC's own interlocks.

    Built as `CellState` is: `boot_s` (monotonic), the `seed` of the reject draws, the
    `programs` it knows and the supervisor heartbeat timeout `comm_timeout_s`.
    """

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
            self._scan_time_ms = min(round((now_s - self._last_scan_s) * 1000), U16)
        self._last_scan_s = now_s
        if not faults.freeze_plc_heartbeat:
            self._plc_heartbeat = (self._plc_heartbeat + 1) & U16
        if not faults.freeze_safety_heartbeat:
            self._safety_heartbeat = (self._safety_heartbeat + 1) & U16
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
        self._robot_fault_code = code & U16 or 1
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
        if self._run is Run.RUNNING:
            return CommandResult.NOT_ALLOWED, f"program {self._selected} is already running"
        if self._run is Run.HELD:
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
        if self._run is not Run.IDLE:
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
        self._run = Run.IDLE
        self._motion_s = 0.0
        # After an abort the supervisor has to select and start again.
        self._selected = 0
        self._sel_ack = 0
        self._sel_status = ProgSelStatus.IDLE
        if had_program:
            events.append(CellEvent("program_aborted", {"program": had_program, "reason": reason}))

    def _advance(self, now_s: float, speed_pct: int, events: list[CellEvent]) -> None:
        if self._run is not Run.RUNNING:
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
            self._cycle_time_ms = min(round((completed_s - self._cycle_started_s) * 1000), U16)
            self._cycle_started_s = completed_s
            self._complete_cycle(program, events)

    def _complete_cycle(self, program: ProgramSpec, events: list[CellEvent]) -> None:
        bad = sum(self._rng.random() < program.reject_rate for _ in range(program.parts_per_cycle))
        good = program.parts_per_cycle - bad
        self._cycle_count = (self._cycle_count + 1) & U16
        self._parts_good = (self._parts_good + good) & U16
        self._parts_bad = (self._parts_bad + bad) & U16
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
