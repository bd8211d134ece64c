"""The CANopen gateway: the only holder of the CAN bus, supervisor of the CiA 402 drives.

`DriveSupervisor` follows the drives (NMT, heartbeat consumer, EMCY, the 402 state) and
publishes their board; `DriveCommandExecutor` carries out the drive commands behind approval.
The process and capability wiring (`_service`, `__main__`) adapts them to Cap'n Proto.
"""

from gateways.canopen._bus import BusConfig, BusDown, CanBus, SdoNoAnswer, SdoRefused
from gateways.canopen._checks import CellView, DriveFrameChecks, Verdict
from gateways.canopen._commands import CommandStatistics, DriveCommandExecutor
from gateways.canopen._emcy import EMCY_CODES, emcy_text, error_register_words
from gateways.canopen._frames import Malformed, MalformedLog, classify
from gateways.canopen._nodes import DriveIdentity, DriveTracker
from gateways.canopen._supervisor import BusStatistics, DriveSupervisor

__all__ = [
    "EMCY_CODES",
    "BusConfig",
    "BusDown",
    "BusStatistics",
    "CanBus",
    "CellView",
    "CommandStatistics",
    "DriveCommandExecutor",
    "DriveFrameChecks",
    "DriveIdentity",
    "DriveSupervisor",
    "DriveTracker",
    "Malformed",
    "MalformedLog",
    "SdoNoAnswer",
    "SdoRefused",
    "Verdict",
    "classify",
    "emcy_text",
    "error_register_words",
]
