"""Drives hold the cell: the jobs service neither asks for a start nor lets a cycle run on while
a drive has a problem. The rule is the approval service's (`cell.approval`), read off the same
board: a drive missing, silent, faulted or not operational, or a board nobody stands behind
(fail closed). A disabled but healthy drive holds nothing: the PLC coordinates the conveyor.
`trip_of` says what suspends a running job: a safety trip first, then a drive problem.
"""

from __future__ import annotations

from dataclasses import dataclass

from cell import DriveBoard, SafetySnapshot
from jobs._model import InterruptCause


def drive_problems(board: DriveBoard) -> tuple[str, ...]:
    """Why the drives hold the cell, one sentence each; empty when every drive is healthy."""
    if not board.bus_up:
        why = board.detail or "no drive state from gateways.canopen"
        return (f"the drive state is unknown ({why})",)
    return board.problems()


@dataclass(frozen=True, slots=True)
class Trip:
    """Why the running job is suspended now, in words."""

    cause: InterruptCause
    said: str
    # The PLC stops the robot itself on a safety trip; on a drive problem it does not: we do.
    stop_cell: bool


def trip_of(safety: SafetySnapshot, drives: DriveBoard | None) -> Trip | None:
    """A safety trip, or a drive problem (None for a cell without drives), or nothing."""
    if not safety.ok:
        reasons = ", ".join(reason.text for reason in safety.reasons) or "safety not ok"
        return Trip(InterruptCause.SAFETY_TRIP, f"safety trip: {reasons}", stop_cell=False)
    problems = drive_problems(drives) if drives is not None else ()
    if problems:
        return Trip(InterruptCause.DRIVE_PROBLEM, "; ".join(problems), stop_cell=True)
    return None
