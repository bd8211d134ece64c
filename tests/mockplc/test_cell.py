"""The simulated cell and the PLC's interlocks, driven scan by scan with a fake clock."""

from __future__ import annotations

import dataclasses

import pytest

from mockplc import (
    MAP_VERSION_VALUE,
    PROGRAMS,
    Command,
    CommandRecord,
    CommandResult,
    CommandSource,
    ConveyorState,
    DriveReadiness,
    FieldInputs,
    GripperState,
    ImageFaults,
    OperatingMode,
    PartSensor,
    ProgSelStatus,
    Reg,
    RobotMode,
    RobotStatusBit,
    RunCounters,
    SafetyBit,
    SimulatedCell,
    StopCause,
    SupervisorRequests,
)

SCAN_S = 0.01
SAFETY_OK = (
    SafetyBit.ESTOP_OK
    | SafetyBit.GUARD_DOOR_CLOSED
    | SafetyBit.GUARD_LOCKED
    | SafetyBit.LIGHT_CURTAIN_CLEAR
    | SafetyBit.SAFETY_PLC_OK
    | SafetyBit.SAFE_OUTPUTS_ON
)


class CellRig:
    """Drives a SimulatedCell as the scan task would, with a supervisor that beats each scan."""

    def __init__(self, seed: int = 0) -> None:
        self.now_s = 1000.0
        self.cell = SimulatedCell(boot_s=self.now_s, seed=seed)
        self.requests = SupervisorRequests()
        self.inputs = FieldInputs()
        self.image_faults = ImageFaults()
        self.beating = True
        self.status: tuple[int, ...] = ()
        self.speed_pct = 100
        # Every command the scans reported executing, as MockPlc journals them.
        self.executed: list[CommandRecord] = []
        self.scan()

    def scan(self, dt_s: float = SCAN_S) -> tuple[int, ...]:
        self.now_s += dt_s
        if self.beating:
            beat = (self.requests.heartbeat + 1) & 0xFFFF
            self.requests = dataclasses.replace(self.requests, heartbeat=beat)
        result = self.cell.scan(self.now_s, self.requests, self.inputs, self.image_faults)
        self.status, self.speed_pct = result.status, result.speed_override_pct
        self.executed.extend(result.commands)
        return self.status

    def start_locally(self, program: int | None = None) -> tuple[CommandRecord, str]:
        """Press start on the cell's own panel; the status shows it at once, as MockPlc's does."""
        outcome = self.cell.start_locally(self.now_s, program)
        self.status = self.cell.sense(self.now_s, self.inputs, self.image_faults).status
        return outcome.record, outcome.refusal

    def run_for(self, seconds: float, step_s: float = SCAN_S) -> None:
        for _ in range(round(seconds / step_s)):
            self.scan(step_s)

    def command(
        self, command: int, program: int | None = None, *, with_cmd: bool = True
    ) -> CommandResult:
        seq = (self.requests.command_seq + 1) & 0xFFFF
        self.requests = dataclasses.replace(
            self.requests,
            command=command,
            command_seq=seq,
            program=self.requests.program if program is None else program,
            command_in_seq_write=with_cmd,
            program_in_seq_write=program is not None,
        )
        self.scan()
        assert self[Reg.CMD_ACK_SEQ] == seq
        return CommandResult(self[Reg.CMD_RESULT])

    def select_and_start(self, program: int = 1) -> None:
        assert self.command(Command.SELECT_PROGRAM, program) is CommandResult.OK
        assert self.command(Command.START) is CommandResult.OK
        assert self.mode() is RobotMode.RUNNING

    def set_inputs(self, **changes: object) -> None:
        self.inputs = dataclasses.replace(self.inputs, **changes)  # type: ignore[arg-type]
        self.scan()

    def __getitem__(self, reg: int) -> int:
        return self.status[reg]

    def mode(self) -> RobotMode:
        return RobotMode(self[Reg.ROBOT_MODE])

    @property
    def safety(self) -> SafetyBit:
        return SafetyBit(self[Reg.SAFETY_STATUS])

    @property
    def robot(self) -> RobotStatusBit:
        return RobotStatusBit(self[Reg.ROBOT_STATUS])


@pytest.fixture
def rig() -> CellRig:
    return CellRig()


def test_boot_image_is_valid_safe_and_ready(rig: CellRig) -> None:
    assert rig[Reg.MAP_VERSION] == MAP_VERSION_VALUE == 0x0100
    assert rig[Reg.PLC_STATE] == 2
    assert rig.safety & SAFETY_OK == SAFETY_OK
    assert SafetyBit.STATUS_VALID in rig.safety and SafetyBit.MODE_AUTO in rig.safety
    assert SafetyBit.SAFETY_RESET_REQUIRED not in rig.safety
    assert rig[Reg.SAFETY_STATUS_INV] == ~rig[Reg.SAFETY_STATUS] & 0xFFFF
    assert rig[Reg.ESTOP_CIRCUITS] == 0b111 and rig[Reg.GUARD_DOORS] == 0b11
    assert rig.mode() is RobotMode.IDLE
    ready = RobotStatusBit.CMD_ENABLED | RobotStatusBit.SYS_READY | RobotStatusBit.AT_HOME
    assert rig.robot & ready == ready
    assert rig[Reg.COMM_WATCHDOG] == 1


def test_heartbeats_count_scans_and_wrap() -> None:
    rig = CellRig()
    first, first_safety = rig[Reg.PLC_HEARTBEAT], rig[Reg.SAFETY_PLC_HEARTBEAT]
    for _ in range(0x10000):
        rig.scan()
    assert rig[Reg.PLC_HEARTBEAT] == first  # +65536 scans: wrapped exactly once
    assert rig[Reg.SAFETY_PLC_HEARTBEAT] == first_safety
    rig.scan()
    assert rig[Reg.PLC_HEARTBEAT] == (first + 1) & 0xFFFF
    assert rig[Reg.PLC_SCAN_TIME_MS] == 10


def test_uptime_is_u32_high_word_first(rig: CellRig) -> None:
    rig.scan(70_000.0)
    uptime_s = rig[Reg.PLC_UPTIME_S] << 16 | rig[Reg.PLC_UPTIME_S + 1]
    assert uptime_s == 70_000
    assert rig[Reg.PLC_UPTIME_S] == 1


def test_select_start_runs_cycles_and_counts_parts(rig: CellRig) -> None:
    assert rig.command(Command.SELECT_PROGRAM, 1) is CommandResult.OK
    assert rig[Reg.PROG_SEL_STATUS] == ProgSelStatus.ACCEPTED
    assert rig[Reg.PROG_SEL_ACK] == 1 and rig[Reg.ACTIVE_PROGRAM] == 1
    assert rig.command(Command.START) is CommandResult.OK
    assert rig.mode() is RobotMode.RUNNING
    assert RobotStatusBit.PROG_RUNNING in rig.robot
    rig.run_for(10.05)
    assert rig[Reg.CYCLE_COUNT] == 10
    assert rig[Reg.CYCLE_TIME_MS] == PROGRAMS[0].cycle_time_ms
    assert rig[Reg.PARTS_GOOD] + rig[Reg.PARTS_BAD] == 10
    assert rig.mode() is RobotMode.RUNNING  # cycles repeat until STOP


def test_part_yield_is_deterministic_with_some_rejects() -> None:
    def run(seed: int) -> tuple[int, int]:
        rig = CellRig(seed)
        rig.select_and_start(4)  # inspect: 2 parts a cycle, 20 % rejects
        rig.run_for(30 * 1.5 + 0.1, step_s=0.05)
        assert rig[Reg.CYCLE_COUNT] == 30
        return rig[Reg.PARTS_GOOD], rig[Reg.PARTS_BAD]

    good, bad = run(7)
    assert good + bad == 60
    assert 0 < bad < 30
    assert run(7) == (good, bad)


def test_parts_and_cycles_reset_at_start(rig: CellRig) -> None:
    rig.select_and_start(2)
    rig.run_for(4.1, step_s=0.05)
    assert rig[Reg.CYCLE_COUNT] == 2 and rig[Reg.PARTS_GOOD] + rig[Reg.PARTS_BAD] == 8
    assert rig.command(Command.STOP) is CommandResult.OK
    assert rig.mode() is RobotMode.IDLE
    assert rig[Reg.ACTIVE_PROGRAM] == 2  # a normal stop keeps the selection
    assert rig.command(Command.START) is CommandResult.OK
    assert rig[Reg.CYCLE_COUNT] == 0 and rig[Reg.PARTS_GOOD] == rig[Reg.PARTS_BAD] == 0


def test_speed_override_scales_cycles_and_is_clamped(rig: CellRig) -> None:
    rig.requests = dataclasses.replace(rig.requests, speed_override_pct=50)
    rig.select_and_start(1)
    rig.run_for(2.05)
    assert rig[Reg.CYCLE_COUNT] == 1 and rig[Reg.CYCLE_TIME_MS] == 2000
    rig.requests = dataclasses.replace(rig.requests, speed_override_pct=250)
    rig.scan()
    assert rig.speed_pct == 100


def test_unknown_program_is_rejected_invalid(rig: CellRig) -> None:
    assert rig.command(Command.SELECT_PROGRAM, 2) is CommandResult.OK
    assert rig.command(Command.SELECT_PROGRAM, 42) is CommandResult.INVALID
    assert rig[Reg.PROG_SEL_STATUS] == ProgSelStatus.REJECTED_INVALID
    assert rig[Reg.PROG_SEL_ACK] == 2 and rig[Reg.ACTIVE_PROGRAM] == 2


def test_select_while_running_is_busy(rig: CellRig) -> None:
    rig.select_and_start(1)
    assert rig.command(Command.SELECT_PROGRAM, 3) is CommandResult.NOT_ALLOWED
    assert rig[Reg.PROG_SEL_STATUS] == ProgSelStatus.BUSY
    assert rig[Reg.ACTIVE_PROGRAM] == 1 and rig.mode() is RobotMode.RUNNING


def test_start_needs_a_selected_program(rig: CellRig) -> None:
    assert rig.command(Command.START) is CommandResult.NOT_ALLOWED
    assert rig.mode() is RobotMode.IDLE


@pytest.mark.parametrize(
    "unsafe",
    [
        {"estop_circuits_healthy": 0b110},
        {"guard_doors_closed": 0b10},
        {"light_curtain_clear": False},
        {"safety_plc_fault_code": 9},
    ],
)
def test_start_and_select_while_unsafe_are_refused_with_2(
    rig: CellRig, unsafe: dict[str, object]
) -> None:
    rig.set_inputs(**unsafe)
    assert rig.command(Command.SELECT_PROGRAM, 1) is CommandResult.SAFETY_NOT_OK
    assert rig[Reg.PROG_SEL_STATUS] == ProgSelStatus.REJECTED_NOT_READY
    assert rig.command(Command.START) is CommandResult.SAFETY_NOT_OK
    assert rig.mode() is RobotMode.SAFETY_STOP


@pytest.mark.parametrize(
    ("unsafe", "lost_bits", "cause"),
    [
        ({"estop_circuits_healthy": 0b101}, SafetyBit.ESTOP_OK, StopCause.ESTOP),
        (
            {"guard_doors_closed": 0b01},
            SafetyBit.GUARD_DOOR_CLOSED | SafetyBit.GUARD_LOCKED,
            StopCause.GUARD,
        ),
        ({"light_curtain_clear": False}, SafetyBit.LIGHT_CURTAIN_CLEAR, StopCause.LIGHT_CURTAIN),
        ({"safety_plc_fault_code": 17}, SafetyBit.SAFETY_PLC_OK, StopCause.SAFETY_PLC_FAULT),
    ],
)
def test_safety_drop_aborts_program_and_latches_reset_required(
    rig: CellRig, unsafe: dict[str, object], lost_bits: SafetyBit, cause: StopCause
) -> None:
    rig.select_and_start(3)
    events_before = rig[Reg.SAFETY_EVENT_COUNTER]
    rig.set_inputs(**unsafe)
    assert rig.safety & lost_bits == 0
    assert SafetyBit.SAFE_OUTPUTS_ON not in rig.safety
    assert SafetyBit.SAFETY_RESET_REQUIRED in rig.safety
    assert rig[Reg.STOP_CAUSE] == cause
    assert rig[Reg.SAFETY_EVENT_COUNTER] == events_before + 1
    assert rig[Reg.SAFETY_STATUS_INV] == ~rig[Reg.SAFETY_STATUS] & 0xFFFF
    assert rig.mode() is RobotMode.SAFETY_STOP
    assert RobotStatusBit.PROTECTIVE_STOP in rig.robot
    assert rig.robot & (RobotStatusBit.PROG_RUNNING | RobotStatusBit.SYS_READY) == 0
    assert rig[Reg.ACTIVE_PROGRAM] == 0 and rig[Reg.PROG_SEL_ACK] == 0
    if cause is StopCause.SAFETY_PLC_FAULT:
        assert rig[Reg.SAFETY_FAULT_CODE] == 17
    # The cause going away is not enough: the latch waits for the physical reset.
    rig.set_inputs(**{name: getattr(FieldInputs(), name) for name in unsafe})
    rig.run_for(1.0)
    assert SafetyBit.SAFETY_RESET_REQUIRED in rig.safety
    assert rig.mode() is RobotMode.SAFETY_STOP and rig[Reg.STOP_CAUSE] == cause


def test_safety_reset_only_when_the_cause_is_gone(rig: CellRig) -> None:
    rig.select_and_start(1)
    rig.set_inputs(estop_circuits_healthy=0b011)
    refused = rig.cell.press_safety_reset(rig.inputs)
    assert not refused.accepted
    assert refused.remaining_causes == ("e-stop circuit 2 pressed",)
    rig.scan()
    assert SafetyBit.SAFETY_RESET_REQUIRED in rig.safety

    rig.set_inputs(estop_circuits_healthy=0b111)
    accepted = rig.cell.press_safety_reset(rig.inputs)
    assert accepted.accepted and accepted.was_required
    rig.scan()
    assert SafetyBit.SAFETY_RESET_REQUIRED not in rig.safety
    assert rig.safety & SAFETY_OK == SAFETY_OK
    assert rig.mode() is RobotMode.IDLE and rig[Reg.STOP_CAUSE] == StopCause.NONE
    # Back to idle with no program: the supervisor selects and starts again.
    assert rig.command(Command.START) is CommandResult.NOT_ALLOWED
    rig.select_and_start(1)


def test_stop_cause_is_first_out(rig: CellRig) -> None:
    rig.set_inputs(guard_doors_closed=0b10)
    rig.set_inputs(estop_circuits_healthy=0b000)
    assert rig[Reg.STOP_CAUSE] == StopCause.GUARD


def test_fault_reset_never_resets_safety(rig: CellRig) -> None:
    rig.set_inputs(light_curtain_clear=False)
    rig.set_inputs(light_curtain_clear=True)
    assert rig.command(Command.FAULT_RESET) is CommandResult.OK
    assert SafetyBit.SAFETY_RESET_REQUIRED in rig.safety
    assert rig.mode() is RobotMode.SAFETY_STOP


def test_supervisor_heartbeat_loss_stops_the_cycle(rig: CellRig) -> None:
    rig.select_and_start(5)
    rig.beating = False
    rig.run_for(0.45)
    assert rig[Reg.COMM_WATCHDOG] == 1 and rig.mode() is RobotMode.RUNNING
    rig.run_for(0.1)
    assert rig[Reg.COMM_WATCHDOG] == 0
    assert rig.mode() is RobotMode.IDLE
    assert RobotStatusBit.PROG_RUNNING not in rig.robot
    assert RobotStatusBit.CMD_ENABLED in rig.robot
    assert rig[Reg.ACTIVE_PROGRAM] == 0 and rig[Reg.STOP_CAUSE] == StopCause.COMMS
    # Commands that move the robot wait for the supervisor to be seen again.
    assert rig.command(Command.SELECT_PROGRAM, 5) is CommandResult.OK
    assert rig.command(Command.START) is CommandResult.NOT_ALLOWED
    rig.beating = True
    rig.scan()
    assert rig[Reg.COMM_WATCHDOG] == 1
    assert rig.command(Command.START) is CommandResult.OK
    assert rig[Reg.STOP_CAUSE] == StopCause.NONE


def test_start_refused_before_the_supervisor_heartbeat_is_seen() -> None:
    rig = CellRig()
    rig.beating = False
    rig.run_for(0.6)
    assert rig[Reg.COMM_WATCHDOG] == 0
    assert rig.command(Command.SELECT_PROGRAM, 1) is CommandResult.OK
    assert rig.command(Command.START) is CommandResult.NOT_ALLOWED


def test_hold_and_resume(rig: CellRig) -> None:
    assert rig.command(Command.HOLD) is CommandResult.NOT_ALLOWED
    rig.select_and_start(1)
    rig.run_for(0.5)
    assert rig.command(Command.HOLD) is CommandResult.OK
    assert rig.mode() is RobotMode.HELD
    assert RobotStatusBit.HELD in rig.robot and RobotStatusBit.PROG_PAUSED in rig.robot
    assert RobotStatusBit.PROG_RUNNING not in rig.robot
    assert rig.command(Command.HOLD) is CommandResult.OK  # holding twice is harmless
    rig.run_for(3.0)
    assert rig[Reg.CYCLE_COUNT] == 0  # a held cycle does not progress
    assert rig.command(Command.RESUME) is CommandResult.OK
    assert rig.mode() is RobotMode.RUNNING
    assert rig.command(Command.RESUME) is CommandResult.NOT_ALLOWED
    rig.run_for(0.6)
    assert rig[Reg.CYCLE_COUNT] == 1
    assert rig[Reg.CYCLE_TIME_MS] >= 4000  # the hold counts in the cycle time


def test_resume_after_a_safety_trip_is_refused(rig: CellRig) -> None:
    rig.select_and_start(1)
    assert rig.command(Command.HOLD) is CommandResult.OK
    rig.set_inputs(guard_doors_closed=0b00)
    assert rig.command(Command.RESUME) is CommandResult.SAFETY_NOT_OK
    assert rig.mode() is RobotMode.SAFETY_STOP


def test_robot_fault_aborts_and_fault_reset_clears_it(rig: CellRig) -> None:
    rig.select_and_start(1)
    rig.cell.raise_robot_fault(42)
    rig.scan()
    assert rig.mode() is RobotMode.FAULT
    assert RobotStatusBit.FAULT in rig.robot and RobotStatusBit.SYS_READY not in rig.robot
    assert rig[Reg.ROBOT_FAULT_CODE] == 42 and rig[Reg.ACTIVE_PROGRAM] == 0
    assert rig.command(Command.SELECT_PROGRAM, 1) is CommandResult.NOT_ALLOWED
    assert rig.command(Command.START) is CommandResult.NOT_ALLOWED
    assert rig.command(Command.FAULT_RESET) is CommandResult.OK
    assert rig.mode() is RobotMode.IDLE and rig[Reg.ROBOT_FAULT_CODE] == 0
    rig.select_and_start(1)


def test_home_only_when_idle(rig: CellRig) -> None:
    rig.select_and_start(1)
    assert RobotStatusBit.AT_HOME not in rig.robot
    assert rig.command(Command.HOME) is CommandResult.NOT_ALLOWED
    assert rig.command(Command.STOP) is CommandResult.OK
    assert rig.command(Command.HOME) is CommandResult.OK
    assert RobotStatusBit.AT_HOME in rig.robot


def test_stop_is_idempotent(rig: CellRig) -> None:
    assert rig.command(Command.STOP) is CommandResult.OK
    assert rig.command(Command.STOP) is CommandResult.OK
    assert rig.mode() is RobotMode.IDLE


def test_unknown_command_is_invalid(rig: CellRig) -> None:
    assert rig.command(99) is CommandResult.INVALID
    assert rig.mode() is RobotMode.IDLE


def test_command_is_taken_only_from_one_write(rig: CellRig) -> None:
    # CMD_SEQ written without CMD in the same request: the PLC does not piece a command together.
    assert rig.command(Command.SELECT_PROGRAM, 1) is CommandResult.OK
    assert rig.command(Command.START, with_cmd=False) is CommandResult.INVALID
    assert rig.mode() is RobotMode.IDLE
    # SELECT_PROGRAM without PROG_REQ in the same request is invalid too.
    assert rig.command(Command.SELECT_PROGRAM) is CommandResult.INVALID
    assert rig[Reg.PROG_SEL_STATUS] == ProgSelStatus.REJECTED_INVALID


def test_command_runs_once_per_sequence_edge(rig: CellRig) -> None:
    rig.select_and_start(1)
    assert rig.command(Command.STOP) is CommandResult.OK
    rig.requests = dataclasses.replace(rig.requests, command=Command.START)  # no new CMD_SEQ
    rig.run_for(0.5)
    assert rig.mode() is RobotMode.IDLE


def test_manual_mode_disables_remote_commands(rig: CellRig) -> None:
    rig.select_and_start(1)
    rig.set_inputs(operating_mode=OperatingMode.T1)
    assert rig.mode() is RobotMode.MANUAL
    assert SafetyBit.MODE_T1 in rig.safety and SafetyBit.MODE_AUTO not in rig.safety
    assert RobotStatusBit.CMD_ENABLED not in rig.robot
    assert RobotStatusBit.TP_ENABLED in rig.robot
    assert rig[Reg.ACTIVE_PROGRAM] == 0
    assert rig.command(Command.SELECT_PROGRAM, 1) is CommandResult.NOT_ALLOWED
    assert rig[Reg.PROG_SEL_STATUS] == ProgSelStatus.REJECTED_NOT_READY
    rig.set_inputs(operating_mode=OperatingMode.AUTO)
    assert rig.mode() is RobotMode.IDLE
    assert RobotStatusBit.CMD_ENABLED in rig.robot


def test_image_faults(rig: CellRig) -> None:
    rig.image_faults = ImageFaults(inverse_mismatch=True)
    rig.scan()
    assert rig[Reg.SAFETY_STATUS] ^ rig[Reg.SAFETY_STATUS_INV] != 0xFFFF
    events = rig[Reg.SAFETY_EVENT_COUNTER]
    rig.image_faults = ImageFaults(status_invalid=True)
    rig.scan()
    assert SafetyBit.STATUS_VALID not in rig.safety
    assert rig[Reg.SAFETY_EVENT_COUNTER] == events + 1
    rig.image_faults = ImageFaults(wrong_map_version=True)
    rig.scan()
    assert rig[Reg.MAP_VERSION] == 0x0200
    heartbeat, safety_heartbeat = rig[Reg.PLC_HEARTBEAT], rig[Reg.SAFETY_PLC_HEARTBEAT]
    rig.image_faults = ImageFaults(freeze_plc_heartbeat=True)
    rig.run_for(0.1)
    assert rig[Reg.PLC_HEARTBEAT] == heartbeat
    assert rig[Reg.SAFETY_PLC_HEARTBEAT] != safety_heartbeat
    rig.image_faults = ImageFaults(freeze_safety_heartbeat=True)
    safety_heartbeat = rig[Reg.SAFETY_PLC_HEARTBEAT]
    rig.run_for(0.1)
    assert rig[Reg.SAFETY_PLC_HEARTBEAT] == safety_heartbeat
    assert rig[Reg.PLC_HEARTBEAT] != heartbeat


def test_every_change_of_safety_status_counts(rig: CellRig) -> None:
    start = rig[Reg.SAFETY_EVENT_COUNTER]
    for closed in (0b10, 0b11, 0b10, 0b11):
        rig.set_inputs(guard_doors_closed=closed)
    # open (trip), closed (latched), open, closed: four changes of register 10
    assert rig[Reg.SAFETY_EVENT_COUNTER] == start + 4


def test_gripper_conveyor_and_sensors_follow_the_cycle(rig: CellRig) -> None:
    assert rig[Reg.GRIPPER_STATE] == GripperState.OPEN
    assert rig[Reg.CONVEYOR_STATE] == ConveyorState.STOPPED
    rig.inputs = dataclasses.replace(rig.inputs, conveyor_drive=DriveReadiness.ENABLED)
    rig.select_and_start(1)
    seen: set[tuple[int, int, int]] = set()
    for _ in range(100):
        rig.scan()
        seen.add((rig[Reg.GRIPPER_STATE], rig[Reg.CONVEYOR_STATE], rig[Reg.PART_SENSORS]))
    grippers = {gripper for gripper, _, _ in seen}
    assert {GripperState.OPEN, GripperState.CLOSED, GripperState.HOLDING} <= grippers
    assert ConveyorState.RUNNING in {conveyor for _, conveyor, _ in seen}
    assert (GripperState.HOLDING, ConveyorState.STOPPED, PartSensor.GRIPPER) in seen
    assert rig.command(Command.STOP) is CommandResult.OK
    assert rig[Reg.PART_SENSORS] == PartSensor.INFEED  # idle: a part waits at the infeed
    rig.set_inputs(part_sensor_flip=PartSensor.INFEED)  # a chattering sensor reads the opposite
    assert rig[Reg.PART_SENSORS] == 0


def test_the_conveyor_stands_while_its_drive_is_not_enabled_and_the_cycle_runs_on(
    rig: CellRig,
) -> None:
    rig.select_and_start(1)
    conveyor_states, cycles_before = set(), rig[Reg.CYCLE_COUNT]
    for _ in range(round(2.5 / SCAN_S)):
        rig.scan()
        conveyor_states.add(rig[Reg.CONVEYOR_STATE])
    assert conveyor_states == {ConveyorState.STOPPED}
    assert rig[Reg.CYCLE_COUNT] >= cycles_before + 2  # the cycle does not wait for the drives


@pytest.mark.parametrize("running", [False, True])
def test_a_faulted_drive_reads_as_fault_in_its_state_register(rig: CellRig, running: bool) -> None:
    if running:
        rig.select_and_start(1)
    rig.inputs = dataclasses.replace(
        rig.inputs, conveyor_drive=DriveReadiness.FAULT, gripper_drive=DriveReadiness.FAULT
    )
    for _ in range(20):
        rig.scan()
        assert rig[Reg.CONVEYOR_STATE] == ConveyorState.FAULT
        assert rig[Reg.GRIPPER_STATE] == GripperState.FAULT
    rig.inputs = dataclasses.replace(rig.inputs, gripper_drive=DriveReadiness.NOT_ENABLED)
    rig.scan()
    assert rig[Reg.GRIPPER_STATE] != GripperState.FAULT


def test_a_trip_shorter_than_a_scan_still_latches(rig: CellRig) -> None:
    rig.select_and_start(1)
    heartbeat = rig[Reg.PLC_HEARTBEAT]
    pressed = rig.cell.sense(rig.now_s, FieldInputs(estop_circuits_healthy=0b110))
    assert pressed.status[Reg.ROBOT_MODE] == RobotMode.SAFETY_STOP
    assert pressed.status[Reg.PLC_HEARTBEAT] == heartbeat  # not a scan
    assert [event.name for event in pressed.events] == ["safety_trip", "program_aborted"]
    rig.scan()  # released again before the next scan
    assert SafetyBit.SAFETY_RESET_REQUIRED in rig.safety
    assert rig[Reg.STOP_CAUSE] == StopCause.ESTOP


def test_safety_reset_without_a_trip_is_harmless(rig: CellRig) -> None:
    outcome = rig.cell.press_safety_reset(rig.inputs)
    assert outcome.accepted and not outcome.was_required
    rig.scan()
    assert rig.mode() is RobotMode.IDLE


# -- what the scan reports it executed (the journal's source) ------------------------------------


def test_each_command_is_reported_once_with_its_seq_result_and_modes(rig: CellRig) -> None:
    rig.select_and_start(2)
    rig.run_for(0.5)  # scans without a new CMD_SEQ report nothing
    assert rig.command(Command.HOLD) is CommandResult.OK
    select, start, hold = rig.executed
    assert select == CommandRecord(
        CommandSource.SUPERVISOR,
        Command.SELECT_PROGRAM,
        CommandResult.OK,
        RobotMode.IDLE,
        RobotMode.IDLE,
        seq=1,
        program=2,
    )
    assert start == CommandRecord(
        CommandSource.SUPERVISOR,
        Command.START,
        CommandResult.OK,
        RobotMode.IDLE,
        RobotMode.RUNNING,
        seq=2,
        program=2,
        counters_before=RunCounters(0, 0, 0),
    )
    assert (hold.seq, hold.program, hold.counters_before) == (3, None, None)
    assert (hold.mode_before, hold.mode_after) == (RobotMode.RUNNING, RobotMode.HELD)


def test_refused_and_unknown_commands_are_reported_too(rig: CellRig) -> None:
    rig.set_inputs(light_curtain_clear=False)
    assert rig.command(Command.SELECT_PROGRAM, 3) is CommandResult.SAFETY_NOT_OK
    assert rig.command(99) is CommandResult.INVALID
    assert rig.command(Command.START, with_cmd=False) is CommandResult.INVALID
    refused, unknown, pieced = rig.executed
    assert (refused.command, refused.program, refused.result) == (
        Command.SELECT_PROGRAM,
        3,
        CommandResult.SAFETY_NOT_OK,
    )
    assert refused.mode_before is refused.mode_after is RobotMode.SAFETY_STOP
    assert (unknown.command, unknown.program, unknown.result) == (99, None, CommandResult.INVALID)
    assert (pieced.command, pieced.program, pieced.result) == (
        Command.START,
        0,  # no program selected
        CommandResult.INVALID,
    )


def test_each_start_reports_the_counters_the_run_before_it_ended_with(rig: CellRig) -> None:
    rig.select_and_start(4)  # inspect: 1.5 s cycles, 2 parts each
    ended: list[tuple[int, int, int]] = []
    for seconds in (3.05, 4.55, 1.55):
        rig.run_for(seconds, step_s=0.05)
        ended.append((rig[Reg.CYCLE_COUNT], rig[Reg.PARTS_GOOD], rig[Reg.PARTS_BAD]))
        assert rig.command(Command.STOP) is CommandResult.OK
        assert rig.command(Command.START) is CommandResult.OK
    starts = [record for record in rig.executed if record.command == Command.START]
    assert [(c.cycle_count, c.parts_good, c.parts_bad) for c in _counters(starts)] == [
        (0, 0, 0),
        *ended,
    ]
    # A job's total over its runs, as a test of the supervisor would add it up.
    runs = [counters.cycle_count for counters in _counters(starts)]
    assert sum(runs) == 2 + 3 + 1


def _counters(starts: list[CommandRecord]) -> list[RunCounters]:
    counters = [record.counters_before for record in starts]
    assert all(c is not None for c in counters)
    return [c for c in counters if c is not None]


# -- a hand start at the cell's own panel --------------------------------------------------------


def test_local_start_runs_like_a_supervisor_start_without_touching_the_handshake(
    rig: CellRig,
) -> None:
    rig.select_and_start(1)
    rig.run_for(2.05)
    assert rig.command(Command.STOP) is CommandResult.OK
    assert rig.command(Command.SELECT_PROGRAM, 77) is CommandResult.INVALID
    handshake = (rig[Reg.CMD_ACK_SEQ], rig[Reg.CMD_RESULT], rig[Reg.PROG_SEL_STATUS])
    ended = RunCounters(rig[Reg.CYCLE_COUNT], rig[Reg.PARTS_GOOD], rig[Reg.PARTS_BAD])
    assert ended.cycle_count == 2
    record, refusal = rig.start_locally()  # no program given: the one selected now
    assert refusal == ""
    assert record == CommandRecord(
        CommandSource.LOCAL,
        Command.START,
        CommandResult.OK,
        RobotMode.IDLE,
        RobotMode.RUNNING,
        seq=None,
        program=1,
        counters_before=ended,
    )
    assert rig.mode() is RobotMode.RUNNING and RobotStatusBit.PROG_RUNNING in rig.robot
    assert rig[Reg.CYCLE_COUNT] == 0 and rig[Reg.PARTS_GOOD] == rig[Reg.PARTS_BAD] == 0
    assert (rig[Reg.CMD_ACK_SEQ], rig[Reg.CMD_RESULT], rig[Reg.PROG_SEL_STATUS]) == handshake
    rig.run_for(3.05)
    assert rig[Reg.CYCLE_COUNT] == 3
    assert rig.command(Command.STOP) is CommandResult.OK  # the supervisor can still stop it
    assert rig.mode() is RobotMode.IDLE
    # The scans report the supervisor's five commands and nothing for the hand start.
    sent = (
        Command.SELECT_PROGRAM,
        Command.START,
        Command.STOP,
        Command.SELECT_PROGRAM,
        Command.STOP,
    )
    assert [(r.source, r.command) for r in rig.executed] == [
        (CommandSource.SUPERVISOR, command) for command in sent
    ]


def test_local_start_selects_the_program_it_is_given_else_1(rig: CellRig) -> None:
    record, _ = rig.start_locally(3)
    assert record.program == 3
    assert rig[Reg.ACTIVE_PROGRAM] == 3 and rig[Reg.PROG_SEL_ACK] == 3
    assert rig.command(Command.STOP) is CommandResult.OK
    rig.set_inputs(guard_doors_closed=0b10)  # a trip clears the selection
    rig.set_inputs(guard_doors_closed=0b11)
    assert rig.cell.press_safety_reset(rig.inputs).accepted
    rig.scan()
    assert rig[Reg.ACTIVE_PROGRAM] == 0
    record, _ = rig.start_locally()
    assert record.program == 1 and rig[Reg.ACTIVE_PROGRAM] == 1


def test_local_start_needs_no_supervisor(rig: CellRig) -> None:
    rig.beating = False
    rig.run_for(0.6)
    assert rig[Reg.COMM_WATCHDOG] == 0
    record, _ = rig.start_locally(2)
    assert record.result is CommandResult.OK and rig.mode() is RobotMode.RUNNING
    rig.run_for(2.05)
    assert rig[Reg.CYCLE_COUNT] == 1


@pytest.mark.parametrize(
    ("prepare", "result", "reason"),
    [
        (
            lambda rig: rig.set_inputs(estop_circuits_healthy=0b110),
            CommandResult.SAFETY_NOT_OK,
            "safety not OK: e-stop circuit 0 pressed",
        ),
        (
            lambda rig: (
                rig.set_inputs(light_curtain_clear=False),
                rig.set_inputs(light_curtain_clear=True),
            ),
            CommandResult.SAFETY_NOT_OK,
            "safety stop latched, press safety-reset first",
        ),
        (
            lambda rig: rig.set_inputs(operating_mode=OperatingMode.T2),
            CommandResult.NOT_ALLOWED,
            "mode selector in t2, not auto",
        ),
        (
            lambda rig: rig.cell.raise_robot_fault(42),
            CommandResult.NOT_ALLOWED,
            "robot fault 42",
        ),
        (
            lambda rig: rig.select_and_start(5),
            CommandResult.NOT_ALLOWED,
            "program 5 is already running",
        ),
        (
            lambda rig: (rig.select_and_start(5), rig.command(Command.HOLD)),
            CommandResult.NOT_ALLOWED,
            "program 5 is held",
        ),
    ],
)
def test_local_start_is_refused_by_the_plc_interlocks(
    rig: CellRig, prepare: object, result: CommandResult, reason: str
) -> None:
    assert callable(prepare)
    prepare(rig)
    rig.scan()
    before = rig.status
    record, refusal = rig.start_locally(2)
    assert (record.result, refusal) == (result, reason)
    assert record.source is CommandSource.LOCAL and record.program == 2
    assert record.mode_before is record.mode_after is RobotMode(before[Reg.ROBOT_MODE])
    # Nothing moved: same mode, same program, same counters.
    for reg in (Reg.ROBOT_MODE, Reg.ACTIVE_PROGRAM, Reg.PROG_SEL_ACK, Reg.CYCLE_COUNT):
        assert rig[reg] == before[reg]
