"""Drives hold the cell: the jobs service neither asks for a start nor lets a cycle run on while
a drive has a problem. The rule is the approval service's (`cell.approval`), read off the same
board: a drive missing, silent, faulted or not operational, or a board nobody stands behind
(fail closed). A disabled but healthy drive holds nothing: the PLC coordinates the conveyor.
"""

from __future__ import annotations

from cell import DriveBoard


def drive_problems(board: DriveBoard) -> tuple[str, ...]:
    """Why the drives hold the cell, one sentence each; empty when every drive is healthy."""
    if not board.bus_up:
        why = board.detail or "no drive state from gateways.canopen"
        return (f"the drive state is unknown ({why})",)
    return board.problems()
