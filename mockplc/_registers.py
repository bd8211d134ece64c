"""The cell-PLC register map of DESIGN §4.1, as data.

Modbus TCP, unit 1, 0-based holding registers, 16-bit unsigned, 32-bit values high word first.
Every other module (the server's write check, the status snapshot, the docs table) reads this
table instead of repeating addresses.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

UNIT_ID = 1
MAP_VERSION_VALUE = 0x0100
# One shared address space; FC3 and FC4 both read it.
REGISTER_COUNT = 120
# Everything below this address is PLC status: clients may never write it.
STATUS_BLOCK_END = 40


class PlcState(enum.IntEnum):
    """PLC_STATE values."""

    BOOT = 0
    STOP = 1
    RUN = 2
    FAULT = 3


class CommWatchdogBit(enum.IntFlag):
    """COMM_WATCHDOG bits."""

    SUPERVISOR_SEEN = 1 << 0


class SafetyBit(enum.IntFlag):
    """SAFETY_STATUS bits; every OK bit is positive logic, so an all-zero image is unsafe."""

    ESTOP_OK = 1 << 0
    GUARD_DOOR_CLOSED = 1 << 1
    GUARD_LOCKED = 1 << 2
    LIGHT_CURTAIN_CLEAR = 1 << 3
    SAFETY_PLC_OK = 1 << 4
    SAFETY_RESET_REQUIRED = 1 << 5
    SAFE_OUTPUTS_ON = 1 << 6
    MUTING_ACTIVE = 1 << 7
    ENABLE_DEVICE_PRESSED = 1 << 8
    MODE_AUTO = 1 << 9
    MODE_T1 = 1 << 10
    MODE_T2 = 1 << 11
    STATUS_VALID = 1 << 15


class StopCause(enum.IntEnum):
    """STOP_CAUSE values."""

    NONE = 0
    ESTOP = 1
    GUARD = 2
    LIGHT_CURTAIN = 3
    SAFETY_PLC_FAULT = 4
    COMMS = 5


class RobotMode(enum.IntEnum):
    """ROBOT_MODE values."""

    DISCONNECTED = 0
    POWER_OFF = 1
    IDLE = 2
    RUNNING = 3
    HELD = 4
    FAULT = 5
    SAFETY_STOP = 6
    MANUAL = 7


class RobotStatusBit(enum.IntFlag):
    """ROBOT_STATUS bits."""

    CMD_ENABLED = 1 << 0
    SYS_READY = 1 << 1
    PROG_RUNNING = 1 << 2
    PROG_PAUSED = 1 << 3
    HELD = 1 << 4
    FAULT = 1 << 5
    AT_HOME = 1 << 6
    TP_ENABLED = 1 << 7
    MOTORS_ON = 1 << 8
    PROTECTIVE_STOP = 1 << 9


class ProgSelStatus(enum.IntEnum):
    """PROG_SEL_STATUS values."""

    IDLE = 0
    ACCEPTED = 1
    REJECTED_INVALID = 2
    REJECTED_NOT_READY = 3
    BUSY = 4


class CommandResult(enum.IntEnum):
    """CMD_RESULT values."""

    OK = 0
    NOT_ALLOWED = 1
    SAFETY_NOT_OK = 2
    INVALID = 3


class Command(enum.IntEnum):
    """CMD values, executed on a change of CMD_SEQ."""

    NONE = 0
    START = 1
    STOP = 2
    HOLD = 3
    RESUME = 4
    FAULT_RESET = 5
    HOME = 6
    SELECT_PROGRAM = 7


class GripperState(enum.IntEnum):
    """GRIPPER_STATE values."""

    UNKNOWN = 0
    OPEN = 1
    CLOSED = 2
    HOLDING = 3
    FAULT = 4


class ConveyorState(enum.IntEnum):
    """CONVEYOR_STATE values."""

    STOPPED = 0
    RUNNING = 1
    FAULT = 2


class PartSensor(enum.IntFlag):
    """PART_SENSORS bits."""

    INFEED = 1 << 0
    GRIPPER = 1 << 1
    OUTFEED = 1 << 2
    REJECT_CHUTE = 1 << 3


class Reg(enum.IntEnum):
    """Register addresses (0-based protocol addresses)."""

    MAP_VERSION = 0
    PLC_STATE = 1
    PLC_HEARTBEAT = 2
    PLC_SCAN_TIME_MS = 3
    PLC_UPTIME_S = 4  # u32: high word here, low word at 5
    COMM_WATCHDOG = 6
    SAFETY_STATUS = 10
    ESTOP_CIRCUITS = 11
    GUARD_DOORS = 12
    SAFETY_FAULT_CODE = 13
    STOP_CAUSE = 14
    SAFETY_EVENT_COUNTER = 15
    SAFETY_STATUS_INV = 16
    SAFETY_PLC_HEARTBEAT = 17
    ROBOT_MODE = 20
    ROBOT_STATUS = 21
    ACTIVE_PROGRAM = 22
    PROG_SEL_ACK = 23
    PROG_SEL_STATUS = 24
    CMD_ACK_SEQ = 25
    CMD_RESULT = 26
    CYCLE_COUNT = 27
    CYCLE_TIME_MS = 28
    ROBOT_FAULT_CODE = 29
    GRIPPER_STATE = 30
    CONVEYOR_STATE = 31
    PART_SENSORS = 32
    PARTS_GOOD = 33
    PARTS_BAD = 34
    SUP_HEARTBEAT = 100
    PROG_REQ = 101
    CMD = 102
    CMD_SEQ = 103
    SPEED_OVERRIDE_PCT = 104


@dataclass(frozen=True, slots=True)
class RegisterPoint:
    """One entry of the register map: where it is, who may write it, what it means."""

    address: int
    name: str
    writable: bool
    doc: str
    words: int = 1

    @property
    def addresses(self) -> range:
        """Every protocol address this point occupies."""
        return range(self.address, self.address + self.words)

    @property
    def value_type(self) -> str:
        """The register's type as an integrator reads it."""
        return "u32" if self.words == 2 else "u16"


def _values_doc(values: type[enum.IntEnum]) -> str:
    return ", ".join(f"{m.value} {m.name.lower().replace('_', ' ')}" for m in values)


def _bits_doc(bits: type[enum.IntFlag]) -> str:
    return ", ".join(f"b{m.value.bit_length() - 1} {m.name}" for m in bits if m.name)


def _point(reg: Reg, doc: str, *, writable: bool = False, words: int = 1) -> RegisterPoint:
    return RegisterPoint(address=reg.value, name=reg.name, writable=writable, doc=doc, words=words)


REGISTER_MAP: tuple[RegisterPoint, ...] = (
    _point(Reg.MAP_VERSION, "0x0100; a client refuses an unknown major version"),
    _point(Reg.PLC_STATE, _values_doc(PlcState)),
    _point(Reg.PLC_HEARTBEAT, "+1 every PLC scan (10 ms), wraps at 16 bits"),
    _point(Reg.PLC_SCAN_TIME_MS, "measured time between the last two scans"),
    _point(Reg.PLC_UPTIME_S, "seconds since the PLC booted, high word first", words=2),
    _point(
        Reg.COMM_WATCHDOG,
        "b0 SUP_HEARTBEAT changed within the last 500 ms; when it drops the PLC stops the "
        "running cycle itself",
    ),
    _point(Reg.SAFETY_STATUS, _bits_doc(SafetyBit)),
    _point(Reg.ESTOP_CIRCUITS, "bit n: e-stop circuit n healthy (3 circuits)"),
    _point(Reg.GUARD_DOORS, "bit n: guard door n closed (2 doors)"),
    _point(Reg.SAFETY_FAULT_CODE, "safety PLC fault code, 0 none"),
    _point(
        Reg.STOP_CAUSE,
        _values_doc(StopCause) + "; first-out cause of the latched safety stop (cleared by the "
        "physical safety reset), or 5 after the PLC stopped a cycle on supervisor heartbeat loss "
        "(cleared by the next START)",
    ),
    _point(Reg.SAFETY_EVENT_COUNTER, "+1 on every change of SAFETY_STATUS, wraps at 16 bits"),
    _point(Reg.SAFETY_STATUS_INV, "bitwise inverse of SAFETY_STATUS; a mismatch means corrupt"),
    _point(Reg.SAFETY_PLC_HEARTBEAT, "the safety CPU's own life counter, +1 every scan"),
    _point(Reg.ROBOT_MODE, _values_doc(RobotMode)),
    _point(Reg.ROBOT_STATUS, _bits_doc(RobotStatusBit)),
    _point(Reg.ACTIVE_PROGRAM, "selected or running program number, 0 none"),
    _point(Reg.PROG_SEL_ACK, "echo of the accepted program number, 0 none"),
    _point(Reg.PROG_SEL_STATUS, _values_doc(ProgSelStatus)),
    _point(Reg.CMD_ACK_SEQ, "echo of the last processed CMD_SEQ"),
    _point(Reg.CMD_RESULT, _values_doc(CommandResult) + "; result of the command at CMD_ACK_SEQ"),
    _point(Reg.CYCLE_COUNT, "cycles completed in the current program run (reset at START)"),
    _point(Reg.CYCLE_TIME_MS, "duration of the last completed cycle, holds included"),
    _point(Reg.ROBOT_FAULT_CODE, "robot controller fault code, 0 none"),
    _point(Reg.GRIPPER_STATE, _values_doc(GripperState)),
    _point(Reg.CONVEYOR_STATE, _values_doc(ConveyorState)),
    _point(Reg.PART_SENSORS, _bits_doc(PartSensor)),
    _point(Reg.PARTS_GOOD, "parts finished good in the current program run (reset at START)"),
    _point(Reg.PARTS_BAD, "parts rejected in the current program run (reset at START)"),
    _point(
        Reg.SUP_HEARTBEAT,
        "written by the supervisor every cycle; any change counts",
        writable=True,
    ),
    _point(Reg.PROG_REQ, "requested program number, read with CMD=7", writable=True),
    _point(Reg.CMD, _values_doc(Command), writable=True),
    _point(
        Reg.CMD_SEQ,
        "the PLC executes CMD when CMD_SEQ changes (an edge on the sequence number); CMD (and "
        "PROG_REQ for SELECT_PROGRAM) must arrive in the same write request",
        writable=True,
    ),
    _point(
        Reg.SPEED_OVERRIDE_PCT,
        "speed override in percent; the PLC clamps it to 0..100 and writes the clamped value "
        "back; 100 at boot",
        writable=True,
    ),
)

POINTS_BY_NAME: dict[str, RegisterPoint] = {point.name: point for point in REGISTER_MAP}
WRITABLE_ADDRESSES: frozenset[int] = frozenset(
    address for point in REGISTER_MAP if point.writable for address in point.addresses
)


def decode_points(registers: list[int] | tuple[int, ...]) -> dict[str, int]:
    """Read every point of the map out of a full register image (u32 points combined)."""
    decoded: dict[str, int] = {}
    for point in REGISTER_MAP:
        value = 0
        for address in point.addresses:
            value = (value << 16) | registers[address]
        decoded[point.name] = value
    return decoded
