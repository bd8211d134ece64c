"""The Cap'n Proto schemas, loaded once per process. Only the wire modules touch them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import capnp

SCHEMA_DIR = Path(__file__).parent / "schema"


def _load(name: str) -> Any:
    # Absolute paths plus the schema folder as import root: loading a file twice under two
    # different paths makes capnp refuse it with "Duplicate ID".
    return capnp.load(str(SCHEMA_DIR / f"{name}.capnp"), imports=[str(SCHEMA_DIR)])


host = _load("host")
common = _load("common")
safety = _load("safety")
cell = _load("cell")
jobs = _load("jobs")
approval = _load("approval")
alarms = _load("alarms")
audit = _load("audit")
identity = _load("identity")
drives = _load("drives")
drills = _load("drills")

# The interface behind each field of host.Capabilities; the authority table uses these names.
CAPABILITY_INTERFACES: dict[str, Any] = {
    "safetyState": safety.SafetyState,
    "cellStatus": cell.CellStatus,
    "cellCommand": cell.CellCommand,
    "stop": cell.Stop,
    "driveStatus": drives.DriveStatus,
    "driveCommand": drives.DriveCommand,
    "approvalDesk": approval.ApprovalDesk,
    "approvalRequests": approval.ApprovalRequests,
    "jobOrders": jobs.JobOrders,
    "jobResults": jobs.JobResults,
    "alarmView": alarms.AlarmView,
    "alarmActions": alarms.AlarmActions,
    "auditWriter": audit.AuditWriter,
    "auditReader": audit.AuditReader,
    "auditMinter": audit.AuditMinter,
    "identity": identity.Identity,
    "supervisorEvents": alarms.SupervisorEvents,
    "userAdmin": identity.UserAdmin,
    "jobOrdersMinter": jobs.JobOrdersMinter,
    "approvalRequestsMinter": approval.ApprovalRequestsMinter,
    "approvalDeskMinter": approval.ApprovalDeskMinter,
    "alarmActionsMinter": alarms.AlarmActionsMinter,
    "stopMinter": cell.StopMinter,
    "certificateSessions": identity.CertificateSessions,
    "drillBench": drills.DrillBench,
}
