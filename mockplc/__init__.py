"""Mock cell PLC: real Modbus TCP and OPC UA servers over a simulated robot cell, with faults.

Implements the register map and handshake of DESIGN §4.1. Imports nothing of the supervisor.
"""

from mockplc._cell import SimulatedCell
from mockplc._celltypes import (
    CommandRecord,
    CommandSource,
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
    render_fault_table,
    render_opcua_table,
    render_program_table,
    render_reference,
    render_register_table,
)
from mockplc._faults import FAULT_SPECS, FaultError, FaultKind, FaultParam, FaultSpec
from mockplc._journal import JOURNAL_CAPACITY, CommandJournal, JournalEntry
from mockplc._plc import ControlReply, MockPlc, MockPlcConfig, MockPlcStatistics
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

__all__ = [
    "FAULT_SPECS",
    "JOURNAL_CAPACITY",
    "MAP_VERSION_VALUE",
    "PROGRAMS",
    "REGISTER_COUNT",
    "REGISTER_MAP",
    "UNIT_ID",
    "Command",
    "CommandJournal",
    "CommandRecord",
    "CommandResult",
    "CommandSource",
    "ControlPathError",
    "ControlReply",
    "ControlUnavailableError",
    "ConveyorState",
    "FaultError",
    "FaultKind",
    "FaultParam",
    "FaultSpec",
    "FieldInputs",
    "GripperState",
    "ImageFaults",
    "JournalEntry",
    "LocalStartOutcome",
    "MockPlc",
    "MockPlcConfig",
    "MockPlcStatistics",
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
    "StopCause",
    "SupervisorRequests",
    "default_control_path",
    "render_fault_table",
    "render_opcua_table",
    "render_program_table",
    "render_reference",
    "render_register_table",
    "request_control",
]
