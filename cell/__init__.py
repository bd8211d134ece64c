"""The cell supervisor's core: value types, clock, capability runtime and the launcher's table.

Every other package depends on this one; this one depends on none of them.
"""

from cell import _schema as schema
from cell._caps import (
    AuditWriterClient,
    CellCommandClient,
    CellCommandServer,
    CellStatusClient,
    CellStatusServer,
    CommandHandler,
    FeedSubscription,
    SafetyStateClient,
    SafetyStateServer,
    StopClient,
    StopServer,
)
from cell._clock import Clock, FakeClock, SystemClock
from cell._config import ConfigError, Settings, load_settings
from cell._errors import CapabilityError, CapabilityRevoked, RemoteFailure, ServiceUnavailable
from cell._feed import Feed
from cell._mirror import mirror_safety, mirror_status, unknown_safety
from cell._runtime import Exports, Grants, ServiceContext, run_service
from cell._types import (
    Actor,
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    StopCause,
)

__all__ = [
    "Actor",
    "AuditEntryDraft",
    "AuditWriterClient",
    "CapabilityError",
    "CapabilityRevoked",
    "CellCommandClient",
    "CellCommandServer",
    "CellMode",
    "CellStatus",
    "CellStatusClient",
    "CellStatusServer",
    "Clock",
    "CommandFrame",
    "CommandHandler",
    "CommandKind",
    "CommandOutcome",
    "CommandResult",
    "ConfigError",
    "Exports",
    "FakeClock",
    "Feed",
    "FeedSubscription",
    "Grants",
    "RemoteFailure",
    "RobotMode",
    "SafetyReason",
    "SafetySnapshot",
    "SafetyStateClient",
    "SafetyStateServer",
    "ServiceContext",
    "ServiceUnavailable",
    "Settings",
    "StopCause",
    "StopClient",
    "StopServer",
    "SystemClock",
    "load_settings",
    "mirror_safety",
    "mirror_status",
    "run_service",
    "schema",
    "unknown_safety",
]
