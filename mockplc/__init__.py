"""Mock cell PLC: real Modbus TCP and OPC UA servers over a simulated robot cell, with faults.

Implements the register map and handshake of DESIGN §4.1 and, over a socketcand endpoint, two
simulated CiA 402 drives on CANopen (DESIGN §4.2). Imports nothing of the supervisor.
"""

from mockplc._canbus import CanFace
from mockplc._canjournal import CanJournalEntry, FrameKind
from mockplc._cell import SimulatedCell
from mockplc._celltypes import (
    CommandRecord,
    CommandSource,
    DriveReadiness,
    FieldInputs,
    ImageFaults,
    LocalStartOutcome,
    OperatingMode,
    RunCounters,
    SafetyResetOutcome,
    ScanResult,
    SupervisorRequests,
)
from mockplc._control import (
    ControlPathError,
    ControlUnavailableError,
    default_control_path,
    request_control,
)
from mockplc._docs import (
    render_drive_table,
    render_fault_table,
    render_object_table,
    render_opcua_table,
    render_program_table,
    render_reference,
    render_register_table,
)
from mockplc._drive402 import STATUSWORDS, State402
from mockplc._drives import (
    DRIVE_NAMES,
    DRIVES,
    EDS_PATH,
    DriveSnapshot,
    DriveSpec,
    NmtState,
    error_register_for,
)
from mockplc._faultargs import fault_spec, parse_fault_args
from mockplc._faulttable import FAULT_SPECS
from mockplc._faulttypes import FaultError, FaultKind, FaultParam, FaultSpec
from mockplc._journal import JOURNAL_CAPACITY, CommandJournal, JournalEntry
from mockplc._plc import MockPlc
from mockplc._plctypes import ControlReply, MockPlcConfig, MockPlcStatistics
from mockplc._programs import PROGRAMS, ProgramSpec
from mockplc._registers import (
    MAP_VERSION_VALUE,
    REGISTER_COUNT,
    REGISTER_MAP,
    UNIT_ID,
    Command,
    CommandResult,
    ConveyorState,
    GripperState,
    PartSensor,
    PlcState,
    ProgSelStatus,
    Reg,
    RegisterPoint,
    RobotMode,
    RobotStatusBit,
    SafetyBit,
    StopCause,
)
from mockplc._socketcand import DEFAULT_BUS_NAME, DEFAULT_CAN_PORT, SocketcandServer

__all__ = [
    "DEFAULT_BUS_NAME",
    "DEFAULT_CAN_PORT",
    "DRIVES",
    "DRIVE_NAMES",
    "EDS_PATH",
    "FAULT_SPECS",
    "JOURNAL_CAPACITY",
    "MAP_VERSION_VALUE",
    "PROGRAMS",
    "REGISTER_COUNT",
    "REGISTER_MAP",
    "STATUSWORDS",
    "UNIT_ID",
    "CanFace",
    "CanJournalEntry",
    "Command",
    "CommandJournal",
    "CommandRecord",
    "CommandResult",
    "CommandSource",
    "ControlPathError",
    "ControlReply",
    "ControlUnavailableError",
    "ConveyorState",
    "DriveReadiness",
    "DriveSnapshot",
    "DriveSpec",
    "FaultError",
    "FaultKind",
    "FaultParam",
    "FaultSpec",
    "FieldInputs",
    "FrameKind",
    "GripperState",
    "ImageFaults",
    "JournalEntry",
    "LocalStartOutcome",
    "MockPlc",
    "MockPlcConfig",
    "MockPlcStatistics",
    "NmtState",
    "OperatingMode",
    "PartSensor",
    "PlcState",
    "ProgSelStatus",
    "ProgramSpec",
    "Reg",
    "RegisterPoint",
    "RobotMode",
    "RobotStatusBit",
    "RunCounters",
    "SafetyBit",
    "SafetyResetOutcome",
    "ScanResult",
    "SimulatedCell",
    "SocketcandServer",
    "State402",
    "StopCause",
    "SupervisorRequests",
    "default_control_path",
    "error_register_for",
    "fault_spec",
    "parse_fault_args",
    "render_drive_table",
    "render_fault_table",
    "render_object_table",
    "render_opcua_table",
    "render_program_table",
    "render_reference",
    "render_register_table",
    "request_control",
]
