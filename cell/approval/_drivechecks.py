"""Whether one drive may be enabled, disabled or fault-reset now: pure judgements on the drive
board, the safety snapshot, the cell status and the active alarms.

Each answers "" when it may, or a sentence naming the first condition that is not met. The same
checks run when a drive action is asked for, when it is signed and just before its command goes
to `gateways.canopen`, which checks its frame once more.
"""

from __future__ import annotations

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import ApprovalAction
from cell._drivetypes import DriveAction, DriveBoard
from cell._types import CellMode, CellStatus, SafetySnapshot
from cell.approval._preconditions import alarm_precondition

DRIVE_COMMAND = {
    ApprovalAction.DRIVE_ENABLE: DriveAction.ENABLE,
    ApprovalAction.DRIVE_DISABLE: DriveAction.DISABLE,
    ApprovalAction.DRIVE_FAULT_RESET: DriveAction.FAULT_RESET,
}
_WORDS = {
    ApprovalAction.DRIVE_ENABLE: "enabled",
    ApprovalAction.DRIVE_DISABLE: "disabled",
    ApprovalAction.DRIVE_FAULT_RESET: "fault-reset",
}


def own_alarm_keys(drive: str) -> frozenset[str]:
    """The alarms of one drive: what a fault reset of that drive is for."""
    return frozenset(f"drive.{drive}.{kind}" for kind in ("heartbeat", "fault", "emcy"))


def drive_action_precondition(
    action: ApprovalAction,
    drive: str,
    *,
    board: DriveBoard | None,
    safety: SafetySnapshot,
    status: CellStatus,
    alarms: ActiveAlarms | None,
    cycle_running: bool,
) -> str:
    """Why `drive` may not be commanded `action` now, or "".

    Every drive action needs a known drive on a board the service trusts. A disable needs
    nothing more than the drive being there: switching a drive off is never held up, least of
    all by an unsafe cell (a non-safe signal may switch things off, never on). Enable and fault
    reset also need safety ok, the cell in auto and not running a cycle, and no latched alarm
    (a fault reset forgives the drive's own alarms: clearing their cause is what it is for);
    enable needs a healthy drive, fault reset a faulted drive or one whose heartbeat was lost.
    """
    if board is None:
        return "this cell has no drives configured"
    snapshot = board.drive(drive)
    if snapshot is None:
        known = ", ".join(d.name for d in board.drives) or "none"
        return f"{drive!r} is not one of the cell's drives ({known})"
    if not board.bus_up:
        why = board.detail or "no drive state from gateways.canopen"
        return f"the drive state is unknown ({why})"
    if action is ApprovalAction.DRIVE_DISABLE:
        if not snapshot.present:
            return f"drive {drive} (node {snapshot.node_id}) is missing"
        return ""
    if not safety.ok:
        reasons = "; ".join(reason.text for reason in safety.reasons) or "unknown"
        return f"safety is not ok ({reasons})"
    if safety.mode is not CellMode.AUTO:
        return f"the cell is in {safety.mode.value}, not auto"
    if not status.link_up or not status.known:
        return "no trusted cell status from the PLC"
    if cycle_running or status.moving:
        shown = status.robot_mode.value if status.moving else "running a cycle"
        return f"the cell is {shown}: drive {drive} is {_WORDS[action]} only while it stands still"
    if action is ApprovalAction.DRIVE_ENABLE:
        problem = snapshot.problem()
        if problem:
            return f"{problem}; it cannot be enabled"
        return alarm_precondition(alarms)
    lost = snapshot.heartbeat_lost or not snapshot.heartbeat_fresh
    if not snapshot.faulted and not lost:
        return f"drive {drive} reports no fault and its heartbeat is not lost: nothing to reset"
    return alarm_precondition(alarms, forgiven=own_alarm_keys(drive))
