"""Words for the cell's enum values, shared by the server-rendered page and its script."""

from __future__ import annotations

from typing import TypedDict

from cell._types import CellMode, RobotMode, SafetyReason, StopCause

CELL_MODE_TEXT: dict[CellMode, str] = {
    CellMode.UNKNOWN: "Unknown",
    CellMode.AUTO: "Automatic",
    CellMode.T1: "T1 (manual, reduced speed)",
    CellMode.T2: "T2 (manual, high speed)",
}

ROBOT_MODE_TEXT: dict[RobotMode, str] = {
    RobotMode.DISCONNECTED: "Disconnected",
    RobotMode.POWER_OFF: "Power off",
    RobotMode.IDLE: "Idle",
    RobotMode.RUNNING: "Running",
    RobotMode.HELD: "Held",
    RobotMode.FAULT: "Fault",
    RobotMode.SAFETY_STOP: "Safety stop",
    RobotMode.MANUAL: "Manual / teach",
}

STOP_CAUSE_TEXT: dict[StopCause, str] = {
    StopCause.NONE: "None",
    StopCause.ESTOP: "Emergency stop",
    StopCause.GUARD: "Guard",
    StopCause.LIGHT_CURTAIN: "Light curtain",
    StopCause.SAFETY_PLC_FAULT: "Safety PLC fault",
    StopCause.COMMS: "Communication",
    StopCause.UNKNOWN: "Unknown",
}

# ISA-101 reports by exception: only these values get the abnormal marker on the page.
ABNORMAL_CELL_MODES = frozenset({CellMode.UNKNOWN})
ABNORMAL_ROBOT_MODES = frozenset({RobotMode.DISCONNECTED, RobotMode.FAULT, RobotMode.SAFETY_STOP})
ABNORMAL_STOP_CAUSES = frozenset(set(StopCause) - {StopCause.NONE})


class PageLabels(TypedDict):
    """The words and abnormal sets the page's script needs, as JSON-ready lists and maps."""

    mode: dict[str, str]
    robot_mode: dict[str, str]
    stop_cause: dict[str, str]
    reason: dict[str, str]
    abnormal_mode: list[str]
    abnormal_robot_mode: list[str]
    abnormal_stop_cause: list[str]


def page_labels() -> PageLabels:
    """Everything the script needs to render a status event in the same words as the server."""
    return PageLabels(
        mode={m.value: text for m, text in CELL_MODE_TEXT.items()},
        robot_mode={m.value: text for m, text in ROBOT_MODE_TEXT.items()},
        stop_cause={c.value: text for c, text in STOP_CAUSE_TEXT.items()},
        reason={r.value: r.text for r in SafetyReason},
        abnormal_mode=sorted(m.value for m in ABNORMAL_CELL_MODES),
        abnormal_robot_mode=sorted(m.value for m in ABNORMAL_ROBOT_MODES),
        abnormal_stop_cause=sorted(c.value for c in ABNORMAL_STOP_CAUSES),
    )
