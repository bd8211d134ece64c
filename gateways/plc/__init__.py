"""The PLC gateway: the only holder of the PLC connection, producer of safety state.

The Modbus and OPC UA drivers live in private modules; this package re-exports their public API.
The process and capability wiring (`_service`, `__main__`) adapts these classes to Cap'n Proto.
"""

from gateways.plc._commands import CommandExecutor, CommandStatistics, Recorder
from gateways.plc._errors import (
    MODBUS_EXCEPTION_TEXT,
    PlcError,
    PlcExceptionResponse,
    PlcImageError,
    PlcLinkError,
    PlcSecurityError,
    PlcStatusRefusal,
    PlcTimeoutError,
)
from gateways.plc._handshake import next_cmd_seq
from gateways.plc._link import LinkStatistics, ModbusPlcLink, PlcLink
from gateways.plc._opcua_link import OpcUaPlcLink
from gateways.plc._opcua_security import OpcUaClientSecurity, PlcUser, read_user_file
from gateways.plc._poller import PlcPoller, PlcView, PollerStatistics
from gateways.plc._registers import (
    REGISTER_MAP,
    ROBOT_STATUS_BITS,
    SAFETY_STATUS_BITS,
    STATUS_BLOCK,
    SUPPORTED_MAP_MAJOR,
    Access,
    BitPoint,
    CommandCode,
    RegisterPoint,
)
from gateways.plc._safety import (
    SAFETY_REQUIREMENTS,
    CounterWatch,
    HeartbeatState,
    SafetyLimits,
    SafetyRequirement,
    derive_cell_status,
    derive_safety,
    image_problems,
    observe_heartbeats,
)

__all__ = [
    "MODBUS_EXCEPTION_TEXT",
    "REGISTER_MAP",
    "ROBOT_STATUS_BITS",
    "SAFETY_REQUIREMENTS",
    "SAFETY_STATUS_BITS",
    "STATUS_BLOCK",
    "SUPPORTED_MAP_MAJOR",
    "Access",
    "BitPoint",
    "CommandCode",
    "CommandExecutor",
    "CommandStatistics",
    "CounterWatch",
    "HeartbeatState",
    "LinkStatistics",
    "ModbusPlcLink",
    "OpcUaClientSecurity",
    "OpcUaPlcLink",
    "PlcError",
    "PlcExceptionResponse",
    "PlcImageError",
    "PlcLink",
    "PlcLinkError",
    "PlcPoller",
    "PlcSecurityError",
    "PlcStatusRefusal",
    "PlcTimeoutError",
    "PlcUser",
    "PlcView",
    "PollerStatistics",
    "Recorder",
    "RegisterPoint",
    "SafetyLimits",
    "SafetyRequirement",
    "derive_cell_status",
    "derive_safety",
    "image_problems",
    "next_cmd_seq",
    "observe_heartbeats",
    "read_user_file",
]
