"""Conversions between the job value types and their Cap'n Proto structs, in one place.

Both facades of `cell._jobcaps` use them: the servers read requests and fill answers, the clients
fill requests and read answers. The checks at the end say what a caller could hand a client that
the wire types cannot carry, so the client answers it as a refusal instead of failing to send it.
"""

from __future__ import annotations

from typing import Any

from cell import _wire as wire
from cell._jobtypes import (
    JobOrder,
    JobParameter,
    JobResult,
    JobState,
    JobStatus,
    JobSubstate,
    Refusal,
    StateChange,
    Transition,
    TransitionResult,
)
from cell._types import Actor

_STATE_TO_WIRE = {
    JobState.NOT_ALLOWED_TO_START: "notAllowedToStart",
    JobState.ALLOWED_TO_START: "allowedToStart",
    JobState.RUNNING: "running",
    JobState.INTERRUPTED: "interrupted",
    JobState.ENDED: "ended",
    JobState.ABORTED: "aborted",
}
_SUBSTATE_TO_WIRE = {
    JobSubstate.NONE: "none",
    JobSubstate.WAITING: "waiting",
    JobSubstate.READY: "ready",
    JobSubstate.HELD: "held",
    JobSubstate.SUSPENDED: "suspended",
}
_RESULT_TO_WIRE = {
    JobResult.UNKNOWN: "unknown",
    JobResult.SUCCESSFUL: "successful",
    JobResult.UNSUCCESSFUL: "unsuccessful",
}
_REFUSAL_TO_WIRE = {
    Refusal.NONE: "none",
    Refusal.UNKNOWN_JOB_ORDER_ID: "unknownJobOrderId",
    Refusal.INVALID_STATE: "invalidState",
    Refusal.UNABLE_TO_ACCEPT: "unableToAccept",
    Refusal.INVALID_REQUEST: "invalidRequest",
}
TRANSITION_TO_WIRE = {
    Transition.STORE: "store",
    Transition.STORE_AND_START: "storeAndStart",
    Transition.UPDATE: "update",
    Transition.START: "start",
    Transition.REVOKE_START: "revokeStart",
    Transition.PAUSE: "pause",
    Transition.RESUME: "resume",
    Transition.STOP: "stop",
    Transition.ABORT: "abort",
    Transition.CANCEL: "cancel",
    Transition.CLEAR: "clear",
}
_STATE_FROM_WIRE = {name: value for value, name in _STATE_TO_WIRE.items()}
_SUBSTATE_FROM_WIRE = {name: value for value, name in _SUBSTATE_TO_WIRE.items()}
_RESULT_FROM_WIRE = {name: value for value, name in _RESULT_TO_WIRE.items()}
_REFUSAL_FROM_WIRE = {name: value for value, name in _REFUSAL_TO_WIRE.items()}
TRANSITION_FROM_WIRE = {name: value for value, name in TRANSITION_TO_WIRE.items()}

# The ranges the wire types can carry; the jobs service applies the tighter business limits.
_WIRE_INT_RANGES = {
    "program": (0, 0xFFFF),
    "runs_planned": (0, 0xFFFF_FFFF),
    "priority": (-0x8000, 0x7FFF),
    "start_time_ns": (-(2**63), 2**63 - 1),
    "end_time_ns": (-(2**63), 2**63 - 1),
}
_U32_MAX = 0xFFFF_FFFF


# -- conversions ----------------------------------------------------------------------------


def order_to_wire(order: JobOrder, msg: Any) -> None:
    """Fill a JobOrder struct in place (the values must fit the wire types)."""
    msg.jobOrderId = order.job_order_id
    msg.program = order.program
    msg.runsPlanned = order.runs_planned
    msg.priority = order.priority
    msg.startTimeNs = order.start_time_ns
    msg.endTimeNs = order.end_time_ns
    msg.jobName = order.name
    parameters = msg.init("parameters", len(order.parameters))
    for slot, parameter in zip(parameters, order.parameters, strict=True):
        slot.key = parameter.key
        slot.value = parameter.value
        slot.unitOfMeasure = parameter.unit


def order_from_wire(msg: Any) -> JobOrder:
    """Read a JobOrder struct."""
    return JobOrder(
        job_order_id=str(msg.jobOrderId),
        program=int(msg.program),
        runs_planned=int(msg.runsPlanned),
        priority=int(msg.priority),
        start_time_ns=int(msg.startTimeNs),
        end_time_ns=int(msg.endTimeNs),
        name=str(msg.jobName),
        parameters=tuple(
            JobParameter(key=str(p.key), value=str(p.value), unit=str(p.unitOfMeasure))
            for p in msg.parameters
        ),
    )


def status_to_wire(status: JobStatus, msg: Any) -> None:
    """Fill a JobStatus struct in place."""
    order_to_wire(status.order, msg.order)
    msg.state = _STATE_TO_WIRE[status.state]
    msg.substate = _SUBSTATE_TO_WIRE[status.substate]
    # Counts are clamped, not wrapped: a count that wrapped would tell the MES a lie.
    msg.runsCompleted = min(max(status.runs_completed, 0), _U32_MAX)
    msg.partsGood = min(max(status.parts_good, 0), _U32_MAX)
    msg.partsBad = min(max(status.parts_bad, 0), _U32_MAX)
    msg.result = _RESULT_TO_WIRE[status.result]
    msg.startedAtNs = status.started_at_ns
    msg.endedAtNs = status.ended_at_ns
    msg.approvalId = status.approval_id
    msg.removed = status.removed
    history = msg.init("history", len(status.history))
    for slot, change in zip(history, status.history, strict=True):
        slot.atNs = change.at_ns
        slot.state = _STATE_TO_WIRE[change.state]
        slot.substate = _SUBSTATE_TO_WIRE[change.substate]
        slot.reason = change.reason
        wire.actor_to_wire(change.actor, slot.actor)


def status_from_wire(msg: Any) -> JobStatus:
    """Read a JobStatus struct."""
    return JobStatus(
        order=order_from_wire(msg.order),
        state=_STATE_FROM_WIRE[str(msg.state)],
        substate=_SUBSTATE_FROM_WIRE.get(str(msg.substate), JobSubstate.NONE),
        runs_completed=int(msg.runsCompleted),
        parts_good=int(msg.partsGood),
        parts_bad=int(msg.partsBad),
        result=_RESULT_FROM_WIRE.get(str(msg.result), JobResult.UNKNOWN),
        started_at_ns=int(msg.startedAtNs),
        ended_at_ns=int(msg.endedAtNs),
        approval_id=str(msg.approvalId),
        history=tuple(
            StateChange(
                at_ns=int(change.atNs),
                state=_STATE_FROM_WIRE[str(change.state)],
                substate=_SUBSTATE_FROM_WIRE.get(str(change.substate), JobSubstate.NONE),
                reason=str(change.reason),
                actor=wire.actor_from_wire(change.actor),
            )
            for change in msg.history
        ),
        removed=bool(msg.removed),
    )


def result_to_wire(result: TransitionResult, msg: Any) -> None:
    """Fill a TransitionResult struct in place."""
    msg.refusal = _REFUSAL_TO_WIRE[result.refusal]
    msg.detail = result.detail
    msg.fieldName = result.field_name


def result_from_wire(msg: Any) -> TransitionResult:
    """Read a TransitionResult struct; an unknown refusal reads as a refusal, never as done."""
    return TransitionResult(
        refusal=_REFUSAL_FROM_WIRE.get(str(msg.refusal), Refusal.INVALID_REQUEST),
        detail=str(msg.detail),
        field_name=str(msg.fieldName),
    )


# -- what a caller could hand the client that the wire cannot carry -------------------------


def invalid(detail: str, field_name: str) -> TransitionResult:
    """An Invalid request refusal that names the field at fault."""
    return TransitionResult(Refusal.INVALID_REQUEST, detail, field_name)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def actor_problem(actor: object) -> TransitionResult | None:
    """Why `actor` cannot be sent, or None when it can."""
    if not isinstance(actor, Actor):
        return invalid(f"actor must be an Actor, not {type(actor).__name__}", "actor")
    for name in ("service", "person", "terminal"):
        if not isinstance(getattr(actor, name), str):
            return invalid(f"actor.{name} must be text", f"actor.{name}")
    return None


def order_problem(order: object) -> TransitionResult | None:
    """Why `order` cannot be sent as a JobOrder struct, or None when it can.

    Only what the wire types cannot carry is checked here; the jobs service checks the rest and
    names the field the same way.
    """
    if not isinstance(order, JobOrder):
        return invalid(f"order must be a JobOrder, not {type(order).__name__}", "order")
    for name in ("job_order_id", "name"):
        if not isinstance(getattr(order, name), str):
            return invalid(f"{name} must be text", name)
    for name, (low, high) in _WIRE_INT_RANGES.items():
        value = getattr(order, name)
        if not _is_int(value):
            return invalid(f"{name} must be an integer, not {type(value).__name__}", name)
        if not low <= value <= high:
            return invalid(f"{name} {value} is out of range ({low}..{high})", name)
    if not isinstance(order.parameters, tuple | list):
        return invalid("parameters must be a sequence of JobParameter", "parameters")
    for index, parameter in enumerate(order.parameters):
        where = f"parameters[{index}]"
        if not isinstance(parameter, JobParameter):
            return invalid(f"{where} must be a JobParameter", where)
        for name in ("key", "value", "unit"):
            if not isinstance(getattr(parameter, name), str):
                return invalid(f"{where}.{name} must be text", f"{where}.{name}")
    return None
