"""The checks a command frame must pass when it is about to run, never when it was queued.

A frame that is malformed, late, replayed, made on safety older than the last degradation, for
the wrong mode, while unsafe, while the robot is not ready or while the link is down gets its
own outcome (a `_Verdict`), and the command executor writes nothing. A stop skips these checks;
what they would have said about its frame is only noted (`stop_frame_notes`).
"""

from __future__ import annotations

from cell import CellMode, Clock, CommandFrame, CommandKind, CommandOutcome, RobotMode
from gateways.plc._commandrecords import _Verdict
from gateways.plc._link import PlcLink
from gateways.plc._poller import PlcView
from gateways.plc._registers import U16_MASK

_NEEDS_READY_ROBOT = frozenset({CommandKind.SELECT_PROGRAM, CommandKind.START})
_BUSY_MODES = frozenset({RobotMode.RUNNING, RobotMode.HELD})


class _FrameChecks:
    """The frame and state checks of the command executor; they remember the last frame seq
    seen from each source service."""

    def __init__(self, link: PlcLink, clock: Clock, data_age_limit_ms: int) -> None:
        self._link = link
        self._clock = clock
        self._data_age_limit_ms = data_age_limit_ms
        self._last_frame_seq: dict[str, int] = {}

    def check_frame(
        self, kind: CommandKind, frame: CommandFrame, program: int | None, now_ns: int
    ) -> _Verdict | None:
        """Malformed, late or replayed frames; the seq is consumed once it passes this."""
        invalid = _malformed(kind, frame, program)
        if invalid:
            return _Verdict(CommandOutcome.INVALID, invalid)
        if now_ns > frame.deadline_ns:
            late_ms = (now_ns - frame.deadline_ns) / 1e6
            return _Verdict(
                CommandOutcome.REJECTED_LATE,
                f"The frame's deadline passed {late_ms:.1f} ms ago; nothing was written.",
            )
        if frame.issued_ns > now_ns:
            return _Verdict(
                CommandOutcome.REJECTED_LATE,
                "The frame claims to be issued in the future; nothing was written.",
            )
        last_seq = self._last_frame_seq.get(frame.source.service)
        if last_seq is not None and frame.seq <= last_seq:
            return _Verdict(
                CommandOutcome.REJECTED_REPLAYED,
                f"Frame seq {frame.seq} from {frame.source.service} is not above the last seen "
                f"({last_seq}); nothing was written.",
            )
        self._last_frame_seq[frame.source.service] = frame.seq
        return None

    def check_state(
        self, kind: CommandKind, frame: CommandFrame, view: PlcView, now_ns: int
    ) -> _Verdict | None:
        """Checks against the cell's state now: safety, mode, readiness and the link."""
        safety = view.safety
        if kind is not CommandKind.STOP:
            if frame.safety_revision < view.degraded_at_revision:
                return _Verdict(
                    CommandOutcome.REJECTED_STALE_SAFETY,
                    f"The decision was made on safety revision {frame.safety_revision}, but "
                    f"safety degraded at revision {view.degraded_at_revision}; nothing was "
                    "written.",
                )
            if frame.safety_revision > safety.revision:
                return _Verdict(
                    CommandOutcome.REJECTED_STALE_SAFETY,
                    f"Safety revision {frame.safety_revision} was never published by this "
                    f"gateway (current {safety.revision}); nothing was written.",
                )
            # An unknown mode is not a mismatch: it makes the snapshot not ok, reported below.
            if safety.mode is not CellMode.UNKNOWN and frame.mode is not safety.mode:
                return _Verdict(
                    CommandOutcome.REJECTED_WRONG_MODE,
                    f"The frame expects mode {frame.mode.value}, the cell is in "
                    f"{safety.mode.value}; nothing was written.",
                )
            if not safety.link_up:
                failure = view.read_failure or "no status read has succeeded"
                return _Verdict(
                    CommandOutcome.LINK_DOWN,
                    f"No working link to the PLC ({failure}); nothing was written.",
                    modbus_exception_code=view.read_exception_code,
                )
            age_ms = (now_ns - view.polled_at_ns) // 1_000_000
            if view.polled_at_ns == 0 or age_ms > self._data_age_limit_ms:
                return _Verdict(
                    CommandOutcome.REJECTED_UNSAFE,
                    f"The newest safety data is {age_ms} ms old; nothing was written.",
                )
            if not safety.ok:
                reasons = "; ".join(reason.text for reason in safety.reasons)
                if safety.detail:
                    reasons += f": {safety.detail}"
                return _Verdict(
                    CommandOutcome.REJECTED_UNSAFE,
                    f"Safety is not ok ({reasons}); nothing was written.",
                    modbus_exception_code=view.read_exception_code,
                )
            if kind in _NEEDS_READY_ROBOT:
                missing = _not_ready(view)
                if missing:
                    return _Verdict(
                        CommandOutcome.REJECTED_NOT_READY,
                        f"The robot is not ready ({missing}); nothing was written.",
                    )
        if not self._link.is_up:
            return _Verdict(
                CommandOutcome.LINK_DOWN, "The link to the PLC is down; nothing was written."
            )
        return None

    def recheck(
        self,
        kind: CommandKind,
        frame: CommandFrame,
        view: PlcView,
        now_ns: int,
        stop_requested: bool,
    ) -> _Verdict | None:
        """The checks again once the dispatch record is written: what might have changed."""
        if now_ns > frame.deadline_ns:
            return _Verdict(
                CommandOutcome.REJECTED_LATE,
                "The deadline passed while the command was being recorded; nothing was written.",
            )
        if stop_requested:
            return _Verdict(
                CommandOutcome.REJECTED_NOT_READY,
                "A stop was requested while the command was being prepared; nothing was written.",
            )
        return self.check_state(kind, frame, view, now_ns)

    def stop_frame_notes(self, frame: CommandFrame) -> dict[str, object]:
        """What the frame checks would have said; recorded, never a reason to withhold a stop."""
        notes: dict[str, object] = {}
        now_ns = self._clock.monotonic_ns()
        if now_ns > frame.deadline_ns:
            notes["frame_late_ms"] = round((now_ns - frame.deadline_ns) / 1e6, 1)
        last_seq = self._last_frame_seq.get(frame.source.service)
        if last_seq is not None and frame.seq <= last_seq:
            notes["frame_seq_reused"] = True
        else:
            self._last_frame_seq[frame.source.service] = frame.seq
        return notes


def _malformed(kind: CommandKind, frame: CommandFrame, program: int | None) -> str:
    if frame.seq <= 0:
        return f"Frame seq must be positive, got {frame.seq}."
    if not frame.source.service:
        return "The frame names no source service."
    if kind is CommandKind.SELECT_PROGRAM and (program is None or not 0 < program <= U16_MASK):
        return f"Program selection needs a program number 1..{U16_MASK}, got {program}."
    if kind is not CommandKind.SELECT_PROGRAM and program is not None:
        return f"Only program selection takes a program number, {kind.value} got {program}."
    if not 0 <= frame.speed_override_pct <= 100:
        return f"Speed override must be 0..100 %, got {frame.speed_override_pct}."
    return ""


def _not_ready(view: PlcView) -> str:
    status = view.status
    missing = []
    if not status.cmd_enabled:
        missing.append("remote commands not enabled")
    if not status.sys_ready:
        missing.append("robot system not ready")
    if status.robot_mode in _BUSY_MODES or status.program_running or status.program_paused:
        missing.append(f"robot is {status.robot_mode.value}")
    return ", ".join(missing)
