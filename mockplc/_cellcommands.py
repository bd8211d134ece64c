"""The supervisor's commands as the simulated PLC executes them, on the state of the cell.

One command is taken on each change of CMD_SEQ (`SimulatedCell.scan`), and only from one write:
a CMD that did not arrive with its CMD_SEQ is refused as invalid. Stop is never refused; a
command that could move the robot is checked first against safety, the mode selector, a robot
fault and the supervisor's heartbeat.
"""

from __future__ import annotations

from mockplc._cellstate import CellState, Run
from mockplc._celltypes import CellEvent, CommandRecord, CommandSource, SupervisorRequests
from mockplc._registers import Command, CommandResult, ProgSelStatus, StopCause


class CommandDispatch(CellState):
    """The command side of `SimulatedCell`."""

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
                if self._run is not Run.IDLE:
                    self._run = Run.IDLE
                    self._motion_s = 0.0
                return CommandResult.OK
            case Command.HOLD:
                if self._run is Run.RUNNING:
                    self._run = Run.HELD
                    return CommandResult.OK
                return CommandResult.OK if self._run is Run.HELD else CommandResult.NOT_ALLOWED
            case Command.RESUME:
                if not self._safe:
                    return CommandResult.SAFETY_NOT_OK
                if self._run is not Run.HELD or not self._may_move():
                    return CommandResult.NOT_ALLOWED
                self._run = Run.RUNNING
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
                if self._run is not Run.IDLE or not self._may_move():
                    return CommandResult.NOT_ALLOWED
                self._at_home = True
                return CommandResult.OK

    def _select(self, requests: SupervisorRequests) -> CommandResult:
        if not requests.program_in_seq_write or requests.program not in self._programs:
            self._sel_status = ProgSelStatus.REJECTED_INVALID
            return CommandResult.INVALID
        if self._run is not Run.IDLE:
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
        if self._run is not Run.IDLE or not self._selected or not self._may_move():
            return CommandResult.NOT_ALLOWED
        self._begin_run(now_s)
        return CommandResult.OK

    def _begin_run(self, now_s: float) -> None:
        self._run = Run.RUNNING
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
