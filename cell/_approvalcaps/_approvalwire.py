"""Conversions between the approval value types and the structs of `approval.capnp`.

The facades of ApprovalRequests, ApprovalDesk and CycleLease use them on both sides: the servers
read requests and fill answers, the clients fill requests and read answers.
"""

from __future__ import annotations

from typing import Any

from cell import _wire as wire
from cell._approvaltypes import (
    ApprovalAction,
    ApprovalRecord,
    ApprovalRequest,
    ApprovalState,
    Decision,
    LeaseInfo,
    LeaseState,
    Signature,
)
from cell._types import RobotMode


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.capitalize() for part in rest)


_ACTION_TO_WIRE = {action: _camel(action.value) for action in ApprovalAction}
_STATE_TO_WIRE = {state: _camel(state.value) for state in ApprovalState}
_ROBOT_MODE_TO_WIRE = {mode: _camel(mode.value) for mode in RobotMode}
_ACTION_FROM_WIRE = {name: action for action, name in _ACTION_TO_WIRE.items()}
_STATE_FROM_WIRE = {name: state for state, name in _STATE_TO_WIRE.items()}
_ROBOT_MODE_FROM_WIRE = {name: mode for mode, name in _ROBOT_MODE_TO_WIRE.items()}


def request_to_wire(request: ApprovalRequest, msg: Any) -> None:
    """Fill an ApprovalRequest struct in place."""
    msg.action = _ACTION_TO_WIRE[request.action]
    msg.jobOrderId = request.job_order_id
    msg.program = request.program
    msg.runs = request.runs
    wire.actor_to_wire(request.requester, msg.requester)
    msg.via = request.via
    params = msg.init("parameters", len(request.parameters))
    for slot, (key, value) in zip(params, sorted(request.parameters.items()), strict=True):
        slot.key = key
        slot.value = value


def request_from_wire(msg: Any) -> ApprovalRequest:
    """Read an ApprovalRequest struct."""
    return ApprovalRequest(
        action=_ACTION_FROM_WIRE[str(msg.action)],
        job_order_id=str(msg.jobOrderId),
        program=int(msg.program),
        runs=int(msg.runs),
        requester=wire.actor_from_wire(msg.requester),
        via=str(msg.via),
        parameters={str(p.key): str(p.value) for p in msg.parameters},
    )


def record_to_wire(record: ApprovalRecord, msg: Any) -> None:
    """Fill an ApprovalRecord struct in place."""
    msg.id = record.approval_id
    request_to_wire(record.request, msg.request)
    msg.state = _STATE_TO_WIRE[record.state]
    msg.requestedAtNs = record.requested_at_ns
    msg.expiresAtNs = record.expires_at_ns
    msg.safetyThen = wire.safety_to_wire(record.safety_then)
    msg.robotModeThen = _ROBOT_MODE_TO_WIRE[record.robot_mode_then]
    msg.decidedBy = record.decided_by
    msg.decidedAtNs = record.decided_at_ns
    msg.meaning = record.meaning
    msg.comment = record.comment
    msg.reason = record.reason
    msg.decidedTerminal = record.decided_terminal


def record_from_wire(msg: Any) -> ApprovalRecord:
    """Read an ApprovalRecord struct."""
    return ApprovalRecord(
        approval_id=str(msg.id),
        request=request_from_wire(msg.request),
        state=_STATE_FROM_WIRE[str(msg.state)],
        requested_at_ns=int(msg.requestedAtNs),
        expires_at_ns=int(msg.expiresAtNs),
        safety_then=wire.safety_from_wire(msg.safetyThen),
        decided_by=str(msg.decidedBy),
        decided_at_ns=int(msg.decidedAtNs),
        meaning=str(msg.meaning),
        comment=str(msg.comment),
        reason=str(msg.reason),
        robot_mode_then=_ROBOT_MODE_FROM_WIRE.get(str(msg.robotModeThen), RobotMode.DISCONNECTED),
        decided_terminal=str(msg.decidedTerminal),
    )


def signature_to_wire(signature: Signature, msg: Any) -> None:
    """Fill a Signature struct in place."""
    msg.username = signature.username
    msg.password = signature.password
    msg.meaning = signature.meaning
    msg.comment = signature.comment
    msg.terminal = signature.terminal


def signature_from_wire(msg: Any) -> Signature:
    """Read a Signature struct."""
    return Signature(
        username=str(msg.username),
        password=str(msg.password),
        meaning=str(msg.meaning),
        comment=str(msg.comment),
        terminal=str(msg.terminal),
    )


def decision_to_wire(decision: Decision, msg: Any) -> None:
    """Fill a Decision struct in place."""
    msg.accepted = decision.accepted
    msg.reason = decision.reason
    if decision.record is not None:
        record_to_wire(decision.record, msg.record)


def decision_from_wire(msg: Any) -> Decision:
    """Read a Decision struct."""
    record = record_from_wire(msg.record) if msg._has("record") else None
    return Decision(accepted=bool(msg.accepted), reason=str(msg.reason), record=record)


def lease_info_to_wire(info: LeaseInfo, msg: Any) -> None:
    """Fill a LeaseInfo struct in place."""
    msg.id = info.lease_id
    msg.approvalId = info.approval_id
    msg.program = info.program
    msg.cyclesAllowed = info.cycles_allowed
    msg.expiresAtNs = info.expires_at_ns
    msg.holder = info.holder
    msg.approver = info.approver
    msg.cyclesDone = info.cycles_done
    msg.started = info.started
    msg.held = info.held


def lease_info_from_wire(msg: Any) -> LeaseInfo:
    """Read a LeaseInfo struct."""
    return LeaseInfo(
        lease_id=str(msg.id),
        approval_id=str(msg.approvalId),
        program=int(msg.program),
        cycles_allowed=int(msg.cyclesAllowed),
        expires_at_ns=int(msg.expiresAtNs),
        holder=str(msg.holder),
        approver=str(msg.approver),
        cycles_done=int(msg.cyclesDone),
        started=bool(msg.started),
        held=bool(msg.held),
    )


def lease_state_to_wire(state: LeaseState, msg: Any) -> None:
    """Fill a LeaseState struct in place."""
    msg.alive = state.alive
    msg.reason = state.reason
    msg.cyclesAllowed = state.cycles_allowed
    msg.expiresAtNs = state.expires_at_ns
    msg.cyclesDone = state.cycles_done
    msg.started = state.started
    msg.leaseId = state.lease_id
    msg.approvalId = state.approval_id


def lease_state_from_wire(msg: Any) -> LeaseState:
    """Read a LeaseState struct."""
    return LeaseState(
        alive=bool(msg.alive),
        reason=str(msg.reason),
        cycles_allowed=int(msg.cyclesAllowed),
        expires_at_ns=int(msg.expiresAtNs),
        cycles_done=int(msg.cyclesDone),
        started=bool(msg.started),
        lease_id=str(msg.leaseId),
        approval_id=str(msg.approvalId),
    )
