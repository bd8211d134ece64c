"""The cell-PLC register map of DESIGN §4.1 as the gateway reads and writes it, as data.

Modbus TCP, unit 1, 0-based holding registers, 16-bit unsigned, 32-bit values high word first.
The gateway reads the whole status block (0..39) in one FC3 request and writes requests
(100..104) in one FC16 request each; nothing outside this module names an address.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

from cell import RobotMode, StopCause

UNIT_ID = 1
U16_MASK = 0xFFFF
# The only major version of the map this gateway understands (MAP_VERSION high byte).
SUPPORTED_MAP_MAJOR = 0x01


class Access(enum.Enum):
    """Who may write a register."""

    READ = "read"
    READ_WRITE = "read_write"


@dataclass(frozen=True, slots=True)
class RegisterPoint:
    """One entry of the register map: where it is, who may write it, what it means."""

    address: int
    name: str
    access: Access
    doc: str
    words: int = 1

    def value(self, image: Sequence[int], base: int = 0) -> int:
        """This point's value out of an image that starts at protocol address `base`."""
        value = 0
        for offset in range(self.words):
            value = (value << 16) | image[self.address - base + offset]
        return value


@dataclass(frozen=True, slots=True)
class BitPoint:
    """One bit of a status word."""

    bit: int
    name: str
    doc: str

    @property
    def mask(self) -> int:
        """The bit as a mask."""
        return 1 << self.bit

    def is_set(self, word: int) -> bool:
        """Whether the bit is set in `word`."""
        return bool(word & self.mask)


@dataclass(frozen=True, slots=True)
class RegisterBlock:
    """A contiguous range of registers moved in one request."""

    start: int
    count: int

    @property
    def end(self) -> int:
        """One past the last address."""
        return self.start + self.count


def _ro(address: int, name: str, doc: str, words: int = 1) -> RegisterPoint:
    return RegisterPoint(address, name, Access.READ, doc, words)


def _rw(address: int, name: str, doc: str) -> RegisterPoint:
    return RegisterPoint(address, name, Access.READ_WRITE, doc)


# Block A: PLC identity and health.
MAP_VERSION = _ro(0, "MAP_VERSION", "0x0100; the gateway refuses an unknown major version")
PLC_STATE = _ro(1, "PLC_STATE", "0 boot, 1 stop, 2 run, 3 fault")
PLC_HEARTBEAT = _ro(2, "PLC_HEARTBEAT", "+1 every PLC scan; stale when it stops changing")
PLC_SCAN_TIME_MS = _ro(3, "PLC_SCAN_TIME_MS", "measured PLC scan time")
PLC_UPTIME_S = _ro(4, "PLC_UPTIME_S", "seconds since boot, u32 high word first", words=2)
COMM_WATCHDOG = _ro(6, "COMM_WATCHDOG", "b0: supervisor heartbeat seen within 500 ms")
# Block B: the non-safe mirror of the safety PLC's diagnostics.
SAFETY_STATUS = _ro(10, "SAFETY_STATUS", "safety status word, see SAFETY_STATUS_BITS")
ESTOP_CIRCUITS = _ro(11, "ESTOP_CIRCUITS", "bit n: e-stop circuit n healthy")
GUARD_DOORS = _ro(12, "GUARD_DOORS", "bit n: guard door n closed")
SAFETY_FAULT_CODE = _ro(13, "SAFETY_FAULT_CODE", "safety PLC fault code, 0 none")
STOP_CAUSE = _ro(
    14, "STOP_CAUSE", "0 none, 1 e-stop, 2 guard, 3 light curtain, 4 safety PLC, 5 comms"
)
SAFETY_EVENT_COUNTER = _ro(15, "SAFETY_EVENT_COUNTER", "+1 on every change of SAFETY_STATUS")
SAFETY_STATUS_INV = _ro(16, "SAFETY_STATUS_INV", "bitwise inverse of SAFETY_STATUS")
SAFETY_PLC_HEARTBEAT = _ro(17, "SAFETY_PLC_HEARTBEAT", "the safety CPU's own life counter")
# Block C: robot and cell status.
ROBOT_MODE = _ro(20, "ROBOT_MODE", "0 disconnected .. 7 manual, see ROBOT_MODES")
ROBOT_STATUS = _ro(21, "ROBOT_STATUS", "robot status word, see ROBOT_STATUS_BITS")
ACTIVE_PROGRAM = _ro(22, "ACTIVE_PROGRAM", "selected or running program, 0 none")
PROG_SEL_ACK = _ro(23, "PROG_SEL_ACK", "echo of the accepted program number")
PROG_SEL_STATUS = _ro(24, "PROG_SEL_STATUS", "0 idle, 1 accepted, 2 invalid, 3 not ready, 4 busy")
CMD_ACK_SEQ = _ro(25, "CMD_ACK_SEQ", "echo of the last processed CMD_SEQ")
CMD_RESULT = _ro(26, "CMD_RESULT", "0 ok, 1 not allowed, 2 safety not ok, 3 invalid")
CYCLE_COUNT = _ro(27, "CYCLE_COUNT", "cycles completed in the current run")
CYCLE_TIME_MS = _ro(28, "CYCLE_TIME_MS", "duration of the last cycle")
ROBOT_FAULT_CODE = _ro(29, "ROBOT_FAULT_CODE", "robot controller fault code, 0 none")
GRIPPER_STATE = _ro(30, "GRIPPER_STATE", "0 unknown, 1 open, 2 closed, 3 holding, 4 fault")
CONVEYOR_STATE = _ro(31, "CONVEYOR_STATE", "0 stopped, 1 running, 2 fault")
PART_SENSORS = _ro(32, "PART_SENSORS", "part sensor bitmap")
PARTS_GOOD = _ro(33, "PARTS_GOOD", "parts finished good in the current run")
PARTS_BAD = _ro(34, "PARTS_BAD", "parts rejected in the current run")
# Block D: supervisor requests, the only writable registers.
SUP_HEARTBEAT = _rw(100, "SUP_HEARTBEAT", "written by the supervisor every cycle")
PROG_REQ = _rw(101, "PROG_REQ", "requested program number, read with CMD=7")
CMD = _rw(102, "CMD", "command code, see CommandCode")
CMD_SEQ = _rw(103, "CMD_SEQ", "the PLC executes CMD when CMD_SEQ changes")
SPEED_OVERRIDE_PCT = _rw(104, "SPEED_OVERRIDE_PCT", "speed override %, clamped by the PLC")

REGISTER_MAP: tuple[RegisterPoint, ...] = (
    MAP_VERSION,
    PLC_STATE,
    PLC_HEARTBEAT,
    PLC_SCAN_TIME_MS,
    PLC_UPTIME_S,
    COMM_WATCHDOG,
    SAFETY_STATUS,
    ESTOP_CIRCUITS,
    GUARD_DOORS,
    SAFETY_FAULT_CODE,
    STOP_CAUSE,
    SAFETY_EVENT_COUNTER,
    SAFETY_STATUS_INV,
    SAFETY_PLC_HEARTBEAT,
    ROBOT_MODE,
    ROBOT_STATUS,
    ACTIVE_PROGRAM,
    PROG_SEL_ACK,
    PROG_SEL_STATUS,
    CMD_ACK_SEQ,
    CMD_RESULT,
    CYCLE_COUNT,
    CYCLE_TIME_MS,
    ROBOT_FAULT_CODE,
    GRIPPER_STATE,
    CONVEYOR_STATE,
    PART_SENSORS,
    PARTS_GOOD,
    PARTS_BAD,
    SUP_HEARTBEAT,
    PROG_REQ,
    CMD,
    CMD_SEQ,
    SPEED_OVERRIDE_PCT,
)
POINTS_BY_NAME: dict[str, RegisterPoint] = {point.name: point for point in REGISTER_MAP}

# Everything the poller needs arrives in one FC3 request of registers 0..39.
STATUS_BLOCK = RegisterBlock(start=0, count=40)
REQUEST_BLOCK = RegisterBlock(start=SUP_HEARTBEAT.address, count=5)

# SAFETY_STATUS bits. Every OK bit is positive logic, so an all-zero image reads as unsafe.
ESTOP_OK = BitPoint(0, "ESTOP_OK", "no e-stop pressed")
GUARD_DOOR_CLOSED = BitPoint(1, "GUARD_DOOR_CLOSED", "every guard door closed")
GUARD_LOCKED = BitPoint(2, "GUARD_LOCKED", "every guard door locked")
LIGHT_CURTAIN_CLEAR = BitPoint(3, "LIGHT_CURTAIN_CLEAR", "light curtain not interrupted")
SAFETY_PLC_OK = BitPoint(4, "SAFETY_PLC_OK", "safety PLC without fault")
SAFETY_RESET_REQUIRED = BitPoint(5, "SAFETY_RESET_REQUIRED", "latched; needs the physical reset")
SAFE_OUTPUTS_ON = BitPoint(6, "SAFE_OUTPUTS_ON", "STO released, drive power on")
MUTING_ACTIVE = BitPoint(7, "MUTING_ACTIVE", "a safety function is muted")
ENABLE_DEVICE_PRESSED = BitPoint(8, "ENABLE_DEVICE_PRESSED", "enabling switch held")
MODE_AUTO = BitPoint(9, "MODE_AUTO", "mode selector in AUTO")
MODE_T1 = BitPoint(10, "MODE_T1", "mode selector in T1 (reduced speed)")
MODE_T2 = BitPoint(11, "MODE_T2", "mode selector in T2 (full speed, manual)")
STATUS_VALID = BitPoint(15, "STATUS_VALID", "set by the PLC each scan when the word is valid")

SAFETY_STATUS_BITS: tuple[BitPoint, ...] = (
    ESTOP_OK,
    GUARD_DOOR_CLOSED,
    GUARD_LOCKED,
    LIGHT_CURTAIN_CLEAR,
    SAFETY_PLC_OK,
    SAFETY_RESET_REQUIRED,
    SAFE_OUTPUTS_ON,
    MUTING_ACTIVE,
    ENABLE_DEVICE_PRESSED,
    MODE_AUTO,
    MODE_T1,
    MODE_T2,
    STATUS_VALID,
)

# ROBOT_STATUS bits.
CMD_ENABLED = BitPoint(0, "CMD_ENABLED", "robot accepts remote commands")
SYS_READY = BitPoint(1, "SYS_READY", "robot ready to run")
PROG_RUNNING = BitPoint(2, "PROG_RUNNING", "a program is running")
PROG_PAUSED = BitPoint(3, "PROG_PAUSED", "the program is paused")
HELD = BitPoint(4, "HELD", "the robot is held")
FAULT = BitPoint(5, "FAULT", "robot fault")
AT_HOME = BitPoint(6, "AT_HOME", "robot at its home position")
TP_ENABLED = BitPoint(7, "TP_ENABLED", "teach pendant in control")
MOTORS_ON = BitPoint(8, "MOTORS_ON", "motors powered")
PROTECTIVE_STOP = BitPoint(9, "PROTECTIVE_STOP", "robot in protective stop")

ROBOT_STATUS_BITS: tuple[BitPoint, ...] = (
    CMD_ENABLED,
    SYS_READY,
    PROG_RUNNING,
    PROG_PAUSED,
    HELD,
    FAULT,
    AT_HOME,
    TP_ENABLED,
    MOTORS_ON,
    PROTECTIVE_STOP,
)

# COMM_WATCHDOG bits.
SUPERVISOR_SEEN = BitPoint(0, "SUPERVISOR_SEEN", "the PLC saw SUP_HEARTBEAT change within 500 ms")

# PLC_STATE values.
PLC_STATE_RUN = 2
PLC_STATES: dict[int, str] = {0: "boot", 1: "stop", 2: "run", 3: "fault"}

ROBOT_MODES: dict[int, RobotMode] = {
    0: RobotMode.DISCONNECTED,
    1: RobotMode.POWER_OFF,
    2: RobotMode.IDLE,
    3: RobotMode.RUNNING,
    4: RobotMode.HELD,
    5: RobotMode.FAULT,
    6: RobotMode.SAFETY_STOP,
    7: RobotMode.MANUAL,
}

STOP_CAUSES: dict[int, StopCause] = {
    0: StopCause.NONE,
    1: StopCause.ESTOP,
    2: StopCause.GUARD,
    3: StopCause.LIGHT_CURTAIN,
    4: StopCause.SAFETY_PLC_FAULT,
    5: StopCause.COMMS,
}


class CommandCode(enum.IntEnum):
    """CMD values; the PLC executes one when CMD_SEQ changes."""

    NONE = 0
    START = 1
    STOP = 2
    HOLD = 3
    RESUME = 4
    FAULT_RESET = 5
    HOME = 6
    SELECT_PROGRAM = 7


class PlcCommandResult(enum.IntEnum):
    """CMD_RESULT values: the PLC's verdict on the command at CMD_ACK_SEQ."""

    OK = 0
    NOT_ALLOWED = 1
    SAFETY_NOT_OK = 2
    INVALID = 3

    @property
    def text(self) -> str:
        """The verdict in words."""
        return _COMMAND_RESULT_TEXT[self]


_COMMAND_RESULT_TEXT = {
    PlcCommandResult.OK: "ok",
    PlcCommandResult.NOT_ALLOWED: "not allowed in the current state",
    PlcCommandResult.SAFETY_NOT_OK: "safety not ok",
    PlcCommandResult.INVALID: "invalid",
}


class ProgSelStatus(enum.IntEnum):
    """PROG_SEL_STATUS values."""

    IDLE = 0
    ACCEPTED = 1
    REJECTED_INVALID = 2
    REJECTED_NOT_READY = 3
    BUSY = 4


def map_version_major(version: int) -> int:
    """The major version of a MAP_VERSION value."""
    return (version >> 8) & 0xFF
