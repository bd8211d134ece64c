"""The checks a drive command must pass when it is about to run, never when it was queued.

The frame rules are the PLC gateway's (gateways/plc/_framechecks.py, which this gateway may not
import): a malformed frame, a passed deadline, a seq not above the last from its source, a
decision made on safety older than its last degradation or newer than ever published, a wrong
mode. Then the cell now: safety ok and fresh, the robot not moving (enable and fault reset),
and the drive in a state that allows the action. Disable skips all of them but the drive's
name: switching off is always allowed; what the checks would have said is only noted.
Each check is pure on the times and values handed in.
"""

from __future__ import annotations

from dataclasses import dataclass

from cell import (
    CellMode,
    CellStatus,
    CommandFrame,
    CommandOutcome,
    DriveAction,
    DriveSnapshot,
    NmtState,
    RobotMode,
    SafetySnapshot,
)

_MOVING_MODES = frozenset({RobotMode.RUNNING, RobotMode.HELD})


@dataclass(frozen=True, slots=True)
class Verdict:
    """A command's outcome before (or instead of) anything sent to the drive."""

    outcome: CommandOutcome
    detail: str


@dataclass(frozen=True, slots=True)
class CellView:
    """The cell as the gateway holds it at one moment: safety (with the revision of its last
    degradation) and the cell status."""

    safety: SafetySnapshot
    degraded_at_revision: int
    status: CellStatus


class DriveFrameChecks:
    """The frame, cell and drive checks; they remember the last frame seq of each source."""

    def __init__(self, data_age_limit_ms: int) -> None:
        self._data_age_limit_ms = data_age_limit_ms
        self._last_frame_seq: dict[str, int] = {}

    def check_frame(self, frame: CommandFrame, now_ns: int) -> Verdict | None:
        """Malformed, late or replayed frames; the seq is consumed once it passes this."""
        if frame.seq <= 0:
            return Verdict(CommandOutcome.INVALID, f"Frame seq must be positive, got {frame.seq}.")
        if not frame.source.service:
            return Verdict(CommandOutcome.INVALID, "The frame names no source service.")
        if now_ns > frame.deadline_ns:
            late_ms = (now_ns - frame.deadline_ns) / 1e6
            return Verdict(
                CommandOutcome.REJECTED_LATE,
                f"The frame's deadline passed {late_ms:.1f} ms ago; nothing was sent.",
            )
        if frame.issued_ns > now_ns:
            return Verdict(
                CommandOutcome.REJECTED_LATE,
                "The frame claims to be issued in the future; nothing was sent.",
            )
        last_seq = self._last_frame_seq.get(frame.source.service)
        if last_seq is not None and frame.seq <= last_seq:
            return Verdict(
                CommandOutcome.REJECTED_REPLAYED,
                f"Frame seq {frame.seq} from {frame.source.service} is not above the last seen "
                f"({last_seq}); nothing was sent.",
            )
        self._last_frame_seq[frame.source.service] = frame.seq
        return None

    def check_cell(
        self, action: DriveAction, frame: CommandFrame, cell: CellView, now_ns: int
    ) -> Verdict | None:
        """Safety ok and fresh now, for the frame's mode; the robot still (enable, reset)."""
        safety = cell.safety
        if frame.safety_revision < cell.degraded_at_revision:
            return Verdict(
                CommandOutcome.REJECTED_STALE_SAFETY,
                f"The decision was made on safety revision {frame.safety_revision}, but safety "
                f"degraded at revision {cell.degraded_at_revision}; nothing was sent.",
            )
        if frame.safety_revision > safety.revision:
            return Verdict(
                CommandOutcome.REJECTED_STALE_SAFETY,
                f"Safety revision {frame.safety_revision} was never published (current "
                f"{safety.revision}); nothing was sent.",
            )
        if safety.mode is not CellMode.UNKNOWN and frame.mode is not safety.mode:
            return Verdict(
                CommandOutcome.REJECTED_WRONG_MODE,
                f"The frame expects mode {frame.mode.value}, the cell is in {safety.mode.value}; "
                "nothing was sent.",
            )
        age_ms = safety.age_ms_at(now_ns)
        if safety.checked_at_mono_ns <= 0 or age_ms > self._data_age_limit_ms:
            return Verdict(
                CommandOutcome.REJECTED_UNSAFE,
                f"The newest safety data is {age_ms} ms old; nothing was sent.",
            )
        if not safety.ok:
            reasons = "; ".join(reason.text for reason in safety.reasons) or "unknown"
            if safety.detail:
                reasons += f": {safety.detail}"
            return Verdict(
                CommandOutcome.REJECTED_UNSAFE,
                f"Safety is not ok ({reasons}); nothing was sent.",
            )
        if action is not DriveAction.DISABLE:
            moving = _motion(cell.status)
            if moving:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"The cell may be moving ({moving}); nothing was sent.",
                )
        return None

    def check_drive(
        self, action: DriveAction, drive: DriveSnapshot, bus_up: bool, now_ns: int
    ) -> Verdict | None:
        """The drive is there and in a state that allows the action."""
        if not bus_up:
            return Verdict(CommandOutcome.LINK_DOWN, "The CAN bus is down; nothing was sent.")
        if not drive.present:
            return Verdict(
                CommandOutcome.LINK_DOWN,
                f"Drive {drive.name} (node {drive.node_id}) is missing; nothing was sent.",
            )
        if action is DriveAction.ENABLE:
            if drive.heartbeat_lost or not drive.heartbeat_fresh:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {drive.name}'s heartbeat is lost; a fault reset comes first; "
                    "nothing was sent.",
                )
            if drive.faulted:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {drive.name} is in {drive.state.value}; a fault reset comes first; "
                    "nothing was sent.",
                )
            if drive.nmt is not NmtState.OPERATIONAL:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {drive.name} is NMT {drive.nmt.value}, not operational; nothing "
                    "was sent.",
                )
        if action is DriveAction.FAULT_RESET:
            if not drive.faulted and not drive.heartbeat_lost:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {drive.name} has no fault and no lost heartbeat to reset (it is "
                    f"{drive.state.value}); nothing was sent.",
                )
            if not drive.heartbeat_fresh:
                return Verdict(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"Drive {drive.name}'s heartbeat is still missing; nothing was sent.",
                )
        return None

    def disable_notes(self, frame: CommandFrame, cell: CellView, now_ns: int) -> dict[str, object]:
        """What the checks would have said of a disable; recorded, never a reason to refuse."""
        notes: dict[str, object] = {}
        if now_ns > frame.deadline_ns:
            notes["frame_late_ms"] = round((now_ns - frame.deadline_ns) / 1e6, 1)
        last_seq = self._last_frame_seq.get(frame.source.service)
        if last_seq is not None and frame.seq <= last_seq:
            notes["frame_seq_reused"] = True
        elif frame.source.service and frame.seq > 0:
            self._last_frame_seq[frame.source.service] = frame.seq
        if not cell.safety.ok:
            notes["safety_ok"] = False
        return notes


def _motion(status: CellStatus) -> str:
    """Why the cell cannot be proven still; "" when the robot is known not to run."""
    if not status.link_up or status.revision == 0:
        return "the cell status is unknown"
    if status.robot_mode in _MOVING_MODES or status.program_running:
        return f"robot is {status.robot_mode.value}"
    return ""
