"""Whether the cell may be set moving, or its robot fault reset, now: pure judgements on the
latest safety snapshot, cell status, active alarms and drive board.

Each answers "" when the cell may, or a sentence naming the first condition that is not met. The
same checks run when a request is asked for, when it is signed and when its lease runs, so a
state that changed in between is caught at the last moment.
"""

from __future__ import annotations

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import ApprovalAction
from cell._drivetypes import DriveBoard
from cell._types import CellMode, CellStatus, SafetySnapshot


def positively_stopped(safety: SafetySnapshot, status: CellStatus, since_ns: int = 0) -> bool:
    """Whether the PLC's data, fresh and trusted, shows the robot running no program, in a
    status read at or after `since_ns` (CLOCK_MONOTONIC)."""
    return (
        safety.data_trusted
        and status.known
        and status.link_up
        and not status.moving
        and status.read_at_mono_ns >= since_ns
    )


def alarm_precondition(alarms: ActiveAlarms | None, forgiven: frozenset[str] = frozenset()) -> str:
    """Why the alarms forbid setting the cell moving now, or "" when they do not.

    A latched alarm holds the cell until a person resets it (DESIGN §7, §8), whatever the PLC
    says: an e-stop released and reset at the cell still needs its alarm reset in the console,
    as the record that someone looked. Unknown (the alarms service not reachable) holds too.
    The alarms keyed in `forgiven` do not hold (a drive's own alarms, for its fault reset).
    """
    if alarms is None:
        return "the alarm state is unknown (the alarms service cannot be reached)"
    latched = [alarm for alarm in alarms if alarm.latched and alarm.key not in forgiven]
    if not latched:
        return ""
    named = "; ".join(f"{alarm.text} ({alarm.key})" for alarm in latched)
    return f"a latched alarm is not reset: {named}; reset it on the Alarms page first"


def drive_problems(board: DriveBoard) -> tuple[str, ...]:
    """Why the drives hold the cell, one sentence each; empty when every drive is healthy.

    A board the service cannot trust (the gateway silent, the bus down) holds it too: its
    drives read as unknown, and the reason says so rather than call each one missing. A drive
    that is healthy but disabled holds nothing: the PLC coordinates the conveyor.
    """
    if not board.bus_up:
        why = board.detail or "no drive state from gateways.canopen"
        return (f"the drive state is unknown ({why})",)
    return board.problems()


def drives_precondition(board: DriveBoard | None) -> str:
    """Why the drives forbid setting the cell moving now, or "" (None: the cell has none)."""
    if board is None:
        return ""
    problems = drive_problems(board)
    if not problems:
        return ""
    return "the drives hold the cell: " + "; ".join(problems)


def cell_precondition(
    safety: SafetySnapshot,
    status: CellStatus,
    alarms: ActiveAlarms | None = (),
    drives: DriveBoard | None = None,
) -> str:
    """Why the cell may not be set moving now (at request, signing and run), or "" when it
    may (`drives` None: the cell has no drives)."""
    if not safety.ok:
        reasons = "; ".join(reason.text for reason in safety.reasons) or "unknown"
        return f"safety is not ok ({reasons})"
    if safety.mode is not CellMode.AUTO:
        return f"the cell is in {safety.mode.value}, not auto"
    if not status.link_up:
        return "no cell status from the PLC"
    if not status.cmd_enabled:
        return "remote commands are not enabled at the robot (CMD_ENABLED)"
    if status.faulted:
        return f"the robot is faulted (code {status.robot_fault_code})"
    return drives_precondition(drives) or alarm_precondition(alarms)


def fault_reset_precondition(
    safety: SafetySnapshot, status: CellStatus, alarms: ActiveAlarms | None = ()
) -> str:
    """Why a robot fault may not be reset now, or "": a fault to reset, on a safe cell in auto.

    A fault reset clears the robot controller's fault only; it never touches the safety PLC,
    whose latch only the physical reset button at the cell clears.
    """
    if not safety.ok:
        reasons = "; ".join(reason.text for reason in safety.reasons) or "unknown"
        return f"safety is not ok ({reasons})"
    if safety.mode is not CellMode.AUTO:
        return f"the cell is in {safety.mode.value}, not auto"
    if not status.link_up or not status.known:
        return "no trusted cell status from the PLC"
    if not status.faulted:
        return "the robot reports no fault to reset"
    if status.moving:
        return f"the robot is {status.robot_mode.value}"
    return alarm_precondition(alarms)


def request_precondition(
    action: ApprovalAction,
    safety: SafetySnapshot,
    status: CellStatus,
    alarms: ActiveAlarms | None,
    drives: DriveBoard | None = None,
) -> str:
    """Why the cell cannot take a request for `action` now, or "" (checked again at
    signing and at execution). A run is asked for only once safety is ok (the jobs
    service waits for that), so only the drives and the alarms are checked here for one."""
    if action is ApprovalAction.FAULT_RESET:
        return fault_reset_precondition(safety, status, alarms)
    return drives_precondition(drives) or alarm_precondition(alarms)


def signing_precondition(
    action: ApprovalAction,
    safety: SafetySnapshot,
    status: CellStatus,
    alarms: ActiveAlarms | None,
    drives: DriveBoard | None = None,
) -> str:
    """Why the cell is not ready for `action` now (at signing), or ""."""
    if action is not ApprovalAction.FAULT_RESET:
        return cell_precondition(safety, status, alarms, drives)
    return fault_reset_precondition(safety, status, alarms)
