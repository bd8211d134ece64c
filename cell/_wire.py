"""Conversions between the frozen value types and Cap'n Proto messages, in one place."""

from __future__ import annotations

from typing import Any

from cell import _schema as schema
from cell._types import (
    Actor,
    CellMode,
    CellStatus,
    CommandFrame,
    CommandOutcome,
    CommandResult,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    StopCause,
)

_MODE_TO_WIRE = {
    CellMode.UNKNOWN: "unknown",
    CellMode.AUTO: "auto",
    CellMode.T1: "t1",
    CellMode.T2: "t2",
}
_STOP_CAUSE_TO_WIRE = {
    StopCause.NONE: "none",
    StopCause.ESTOP: "estop",
    StopCause.GUARD: "guard",
    StopCause.LIGHT_CURTAIN: "lightCurtain",
    StopCause.SAFETY_PLC_FAULT: "safetyPlcFault",
    StopCause.COMMS: "comms",
    StopCause.UNKNOWN: "unknown",
}
_ROBOT_MODE_TO_WIRE = {
    RobotMode.DISCONNECTED: "disconnected",
    RobotMode.POWER_OFF: "powerOff",
    RobotMode.IDLE: "idle",
    RobotMode.RUNNING: "running",
    RobotMode.HELD: "held",
    RobotMode.FAULT: "fault",
    RobotMode.SAFETY_STOP: "safetyStop",
    RobotMode.MANUAL: "manual",
}
_OUTCOME_TO_WIRE = {
    CommandOutcome.ACCEPTED: "accepted",
    CommandOutcome.REJECTED_LATE: "rejectedLate",
    CommandOutcome.REJECTED_REPLAYED: "rejectedReplayed",
    CommandOutcome.REJECTED_STALE_SAFETY: "rejectedStaleSafety",
    CommandOutcome.REJECTED_WRONG_MODE: "rejectedWrongMode",
    CommandOutcome.REJECTED_UNSAFE: "rejectedUnsafe",
    CommandOutcome.REJECTED_NOT_READY: "rejectedNotReady",
    CommandOutcome.REFUSED_BY_PLC: "refusedByPlc",
    CommandOutcome.LINK_DOWN: "linkDown",
    CommandOutcome.ACK_TIMEOUT: "ackTimeout",
    CommandOutcome.INVALID: "invalid",
    CommandOutcome.REJECTED_AUDIT_UNAVAILABLE: "rejectedAuditUnavailable",
}


def _invert(table: dict[Any, str]) -> dict[str, Any]:
    return {wire: value for value, wire in table.items()}


_MODE_FROM_WIRE = _invert(_MODE_TO_WIRE)
_STOP_CAUSE_FROM_WIRE = _invert(_STOP_CAUSE_TO_WIRE)
_ROBOT_MODE_FROM_WIRE = _invert(_ROBOT_MODE_TO_WIRE)
_OUTCOME_FROM_WIRE = _invert(_OUTCOME_TO_WIRE)
_REASONS_BY_NAME = {reason.value: reason for reason in SafetyReason}


def _enum_name(value: Any) -> str:
    # pycapnp hands enum fields back as an enum-field object; its str() is the schema name.
    return str(value)


def safety_to_wire(snapshot: SafetySnapshot) -> Any:
    """Build a SafetySnapshot message."""
    msg = schema.safety.SafetySnapshot.new_message()
    msg.revision = snapshot.revision
    msg.ok = snapshot.ok
    msg.reasons = [reason.value for reason in snapshot.reasons]
    msg.stopCause = _STOP_CAUSE_TO_WIRE[snapshot.stop_cause]
    msg.mode = _MODE_TO_WIRE[snapshot.mode]
    msg.ageMs = max(0, min(snapshot.age_ms, 0xFFFFFFFF))
    msg.source = snapshot.source
    msg.takenAtNs = snapshot.taken_at_ns
    msg.eventCounter = snapshot.event_counter & 0xFFFF
    msg.linkUp = snapshot.link_up
    msg.checkedAtMonoNs = snapshot.checked_at_mono_ns
    msg.detail = snapshot.detail
    return msg


def safety_from_wire(msg: Any) -> SafetySnapshot:
    """Read a SafetySnapshot message; an unknown reason name still reads as not ok."""
    reasons = tuple(
        _REASONS_BY_NAME.get(str(name), SafetyReason.STATUS_INVALID) for name in msg.reasons
    )
    ok = bool(msg.ok) and not reasons
    return SafetySnapshot(
        revision=int(msg.revision),
        ok=ok,
        reasons=reasons,
        stop_cause=_STOP_CAUSE_FROM_WIRE.get(_enum_name(msg.stopCause), StopCause.UNKNOWN),
        mode=_MODE_FROM_WIRE.get(_enum_name(msg.mode), CellMode.UNKNOWN),
        age_ms=int(msg.ageMs),
        source=str(msg.source),
        taken_at_ns=int(msg.takenAtNs),
        event_counter=int(msg.eventCounter),
        link_up=bool(msg.linkUp),
        checked_at_mono_ns=int(msg.checkedAtMonoNs),
        detail=str(msg.detail),
    )


_STATUS_FIELDS = (
    ("revision", "revision"),
    ("link_up", "linkUp"),
    ("link_since_ns", "linkSinceNs"),
    ("plc_state", "plcState"),
    ("cmd_enabled", "cmdEnabled"),
    ("sys_ready", "sysReady"),
    ("program_running", "programRunning"),
    ("program_paused", "programPaused"),
    ("held", "held"),
    ("faulted", "faulted"),
    ("at_home", "atHome"),
    ("motors_on", "motorsOn"),
    ("active_program", "activeProgram"),
    ("cycle_count", "cycleCount"),
    ("cycle_time_ms", "cycleTimeMs"),
    ("robot_fault_code", "robotFaultCode"),
    ("gripper_state", "gripperState"),
    ("conveyor_state", "conveyorState"),
    ("part_sensors", "partSensors"),
    ("parts_good", "partsGood"),
    ("parts_bad", "partsBad"),
    ("comm_watchdog_ok", "commWatchdogOk"),
    ("age_ms", "ageMs"),
    ("prog_sel_status", "progSelStatus"),
    ("taken_at_ns", "takenAtNs"),
    ("read_at_mono_ns", "readAtMonoNs"),
    ("known", "known"),
    ("stop_undelivered", "stopUndelivered"),
)


def status_to_wire(status: CellStatus) -> Any:
    """Build a CellStatusSnapshot message."""
    msg = schema.cell.CellStatusSnapshot.new_message()
    for attr, wire in _STATUS_FIELDS:
        setattr(msg, wire, getattr(status, attr))
    msg.robotMode = _ROBOT_MODE_TO_WIRE[status.robot_mode]
    return msg


def status_from_wire(msg: Any) -> CellStatus:
    """Read a CellStatusSnapshot message."""
    values: dict[str, Any] = {}
    for attr, wire in _STATUS_FIELDS:
        raw = getattr(msg, wire)
        values[attr] = raw if isinstance(raw, bool) else int(raw)
    robot_mode = _ROBOT_MODE_FROM_WIRE.get(_enum_name(msg.robotMode), RobotMode.DISCONNECTED)
    return CellStatus(robot_mode=robot_mode, **values)


def actor_to_wire(actor: Actor, msg: Any) -> None:
    """Fill an Actor struct in place."""
    msg.service = actor.service
    msg.person = actor.person
    msg.terminal = actor.terminal
    msg.session = actor.session


def actor_from_wire(msg: Any) -> Actor:
    """Read an Actor struct."""
    return Actor(
        service=str(msg.service),
        person=str(msg.person),
        terminal=str(msg.terminal),
        session=str(msg.session),
    )


def frame_to_wire(frame: CommandFrame, msg: Any) -> None:
    """Fill a CommandFrame struct in place."""
    msg.seq = frame.seq
    msg.issuedNs = frame.issued_ns
    msg.deadlineNs = frame.deadline_ns
    msg.mode = _MODE_TO_WIRE[frame.mode]
    actor_to_wire(frame.source, msg.source)
    msg.approvalId = frame.approval_id
    msg.safetyRevision = frame.safety_revision
    msg.limits.speedOverridePct = max(0, min(frame.speed_override_pct, 255))


def frame_from_wire(msg: Any) -> CommandFrame:
    """Read a CommandFrame struct."""
    return CommandFrame(
        seq=int(msg.seq),
        issued_ns=int(msg.issuedNs),
        deadline_ns=int(msg.deadlineNs),
        mode=_MODE_FROM_WIRE.get(_enum_name(msg.mode), CellMode.UNKNOWN),
        source=actor_from_wire(msg.source),
        approval_id=str(msg.approvalId),
        safety_revision=int(msg.safetyRevision),
        speed_override_pct=int(msg.limits.speedOverridePct),
    )


def result_to_wire(result: CommandResult, msg: Any) -> None:
    """Fill a CommandResult struct in place."""
    msg.outcome = _OUTCOME_TO_WIRE[result.outcome]
    msg.detail = result.detail
    msg.plcResult = result.plc_result
    msg.modbusExceptionCode = result.modbus_exception_code
    msg.ledgerSeq = result.ledger_seq


def result_from_wire(msg: Any) -> CommandResult:
    """Read a CommandResult struct."""
    return CommandResult(
        outcome=_OUTCOME_FROM_WIRE.get(_enum_name(msg.outcome), CommandOutcome.INVALID),
        detail=str(msg.detail),
        plc_result=int(msg.plcResult),
        modbus_exception_code=int(msg.modbusExceptionCode),
        ledger_seq=int(msg.ledgerSeq),
    )
