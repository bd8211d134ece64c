"""Typed facades over the JobOrders and JobResults capabilities, both sides.

Servers adapt a plain job-order handler (the jobs service's logic) to the capabilities; clients
wrap a capability and return the frozen values of `cell._jobtypes`. Expected outcomes (a refused
transition, an unknown id) are return values; only a broken capability raises, as a
`CapabilityError`.
"""

from __future__ import annotations

import builtins
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._caps import FeedSubscription, SubscriptionServer, TaskSpawner
from cell._errors import rpc_call
from cell._feed import Feed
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

log = logging.getLogger(__name__)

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
_TRANSITION_TO_WIRE = {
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
_TRANSITION_FROM_WIRE = {name: value for value, name in _TRANSITION_TO_WIRE.items()}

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


def _invalid(detail: str, field_name: str) -> TransitionResult:
    return TransitionResult(Refusal.INVALID_REQUEST, detail, field_name)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def actor_problem(actor: object) -> TransitionResult | None:
    """Why `actor` cannot be sent, or None when it can."""
    if not isinstance(actor, Actor):
        return _invalid(f"actor must be an Actor, not {type(actor).__name__}", "actor")
    for name in ("service", "person", "terminal"):
        if not isinstance(getattr(actor, name), str):
            return _invalid(f"actor.{name} must be text", f"actor.{name}")
    return None


def order_problem(order: object) -> TransitionResult | None:
    """Why `order` cannot be sent as a JobOrder struct, or None when it can.

    Only what the wire types cannot carry is checked here; the jobs service checks the rest and
    names the field the same way.
    """
    if not isinstance(order, JobOrder):
        return _invalid(f"order must be a JobOrder, not {type(order).__name__}", "order")
    for name in ("job_order_id", "name"):
        if not isinstance(getattr(order, name), str):
            return _invalid(f"{name} must be text", name)
    for name, (low, high) in _WIRE_INT_RANGES.items():
        value = getattr(order, name)
        if not _is_int(value):
            return _invalid(f"{name} must be an integer, not {type(value).__name__}", name)
        if not low <= value <= high:
            return _invalid(f"{name} {value} is out of range ({low}..{high})", name)
    if not isinstance(order.parameters, tuple | builtins.list):
        return _invalid("parameters must be a sequence of JobParameter", "parameters")
    for index, parameter in enumerate(order.parameters):
        where = f"parameters[{index}]"
        if not isinstance(parameter, JobParameter):
            return _invalid(f"{where} must be a JobParameter", where)
        for name in ("key", "value", "unit"):
            if not isinstance(getattr(parameter, name), str):
                return _invalid(f"{where}.{name} must be text", f"{where}.{name}")
    return None


# -- server side ----------------------------------------------------------------------------


class JobOrdersHandler(Protocol):
    """What a JobOrders server delegates to (the jobs service's job order control)."""

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store or StoreAndStart."""
        ...

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Replace a job order that has not started."""
        ...

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str
    ) -> TransitionResult:
        """Any other transition."""
        ...

    def jobs(self) -> builtins.list[JobStatus]:
        """The job order list."""
        ...

    def job(self, job_order_id: str) -> JobStatus | None:
        """One job of the list, or None when there is none by that id."""
        ...

    def follow(self) -> AsyncIterator[JobStatus]:
        """Every later change, in order; ends (raises) when the follower falls too far behind."""
        ...

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """The cell was stopped from outside (the console's cell Stop); say so in the job."""
        ...

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Ask for a robot fault reset behind approval; the result and the approval id."""
        ...


class JobResultsHandler(Protocol):
    """What a JobResults server delegates to."""

    def results(self, job_order_id: str) -> JobStatus | None:
        """One job's results, cleared ones included, or None for an unknown id."""
        ...

    def ended(self, since_ns: int) -> builtins.list[JobStatus]:
        """Jobs that went Ended or Aborted at or after `since_ns`, oldest first."""
        ...


async def _push_changes(
    follow: AsyncIterator[JobStatus], push: Callable[[JobStatus], Awaitable[None]]
) -> None:
    try:
        async for job in follow:
            await push(job)
    except Exception as err:  # a dead sink or a follower cut off ends its own subscription
        log.info("job subscription ended: %s", str(err).splitlines()[0][:200] if str(err) else err)
    finally:
        # Close the follower now, not when it is garbage collected: until then it keeps
        # collecting changes for a subscriber that is gone.
        close = getattr(follow, "aclose", None)
        if close is not None:
            await close()


class JobOrdersServer(schema.jobs.JobOrders.Server):  # type: ignore[misc]
    """Serves a JobOrdersHandler as the JobOrders capability."""

    def __init__(self, handler: JobOrdersHandler, tasks: TaskSpawner) -> None:
        self._handler = handler
        self._tasks = tasks

    async def submit(self, actor: Any, order: Any, start: bool, _context: Any, **_: Any) -> None:
        """Store or StoreAndStart."""
        result = await self._handler.submit(
            wire.actor_from_wire(actor), order_from_wire(order), bool(start)
        )
        result_to_wire(result, _context.results.init("result"))

    async def update(self, actor: Any, order: Any, _context: Any, **_: Any) -> None:
        """Update a job order."""
        result = await self._handler.update(wire.actor_from_wire(actor), order_from_wire(order))
        result_to_wire(result, _context.results.init("result"))

    async def control(
        self, actor: Any, jobOrderId: str, transition: Any, reason: str, _context: Any, **_: Any
    ) -> None:
        """Any other transition."""
        kind = _TRANSITION_FROM_WIRE.get(str(transition))
        if kind is None:
            result = _invalid(f"unknown transition {transition!s}", "transition")
        else:
            result = await self._handler.control(
                wire.actor_from_wire(actor), str(jobOrderId), kind, str(reason)
            )
        result_to_wire(result, _context.results.init("result"))

    async def list(self, _context: Any, **_: Any) -> None:
        """The job order list."""
        jobs = self._handler.jobs()
        out = _context.results.init("jobs", len(jobs))
        for slot, job in zip(out, jobs, strict=True):
            status_to_wire(job, slot)

    async def get(self, jobOrderId: str, _context: Any, **_: Any) -> None:
        """One job of the list."""
        job = self._handler.job(str(jobOrderId))
        _context.results.found = job is not None
        if job is not None:
            status_to_wire(job, _context.results.init("job"))

    async def cellStopped(self, actor: Any, reason: str, _context: Any, **_: Any) -> None:
        """The cell was stopped from outside the jobs service."""
        result = await self._handler.cell_stopped(wire.actor_from_wire(actor), str(reason)[:200])
        result_to_wire(result, _context.results.init("result"))

    async def requestFaultReset(self, actor: Any, _context: Any, **_: Any) -> None:
        """Ask for a robot fault reset behind approval."""
        result, approval_id = await self._handler.request_fault_reset(wire.actor_from_wire(actor))
        result_to_wire(result, _context.results.init("result"))
        _context.results.approvalId = approval_id

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        """Push every later change to the sink until cancelled."""

        async def push(job: JobStatus) -> None:
            msg = schema.jobs.JobStatus.new_message()
            status_to_wire(job, msg)
            await sink.push(msg)

        task = self._tasks.create_task(_push_changes(self._handler.follow(), push))
        _context.results.subscription = SubscriptionServer(task)


class JobResultsServer(schema.jobs.JobResults.Server):  # type: ignore[misc]
    """Serves a JobResultsHandler as the read-only JobResults capability."""

    def __init__(self, handler: JobResultsHandler) -> None:
        self._handler = handler

    async def results(self, jobOrderId: str, _context: Any, **_: Any) -> None:
        """One job's results."""
        job = self._handler.results(str(jobOrderId)) if str(jobOrderId) else None
        _context.results.found = job is not None
        if job is not None:
            status_to_wire(job, _context.results.init("job"))

    async def ended(self, sinceNs: int, _context: Any, **_: Any) -> None:
        """Jobs ended or aborted since a time."""
        jobs = self._handler.ended(int(sinceNs))
        out = _context.results.init("jobs", len(jobs))
        for slot, job in zip(out, jobs, strict=True):
            status_to_wire(job, slot)


# -- client side ----------------------------------------------------------------------------


class _JobSink(schema.jobs.JobSink.Server):  # type: ignore[misc]
    def __init__(self, on_change: Callable[[JobStatus], Awaitable[None]]) -> None:
        self._on_change = on_change

    async def push(self, job: Any, **_: Any) -> None:
        await self._on_change(status_from_wire(job))


class JobOrdersClient:
    """Job orders as seen through a JobOrders capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store (start=False) or StoreAndStart (start=True) a job order."""
        problem = actor_problem(actor) or order_problem(order)
        if problem is not None:
            return problem
        request = self._cap.submit_request()
        wire.actor_to_wire(actor, request.actor)
        order_to_wire(order, request.order)
        request.start = bool(start)
        response = await request.send()
        return result_from_wire(response.result)

    @rpc_call
    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Replace a job order that has not started (found by its id)."""
        problem = actor_problem(actor) or order_problem(order)
        if problem is not None:
            return problem
        request = self._cap.update_request()
        wire.actor_to_wire(actor, request.actor)
        order_to_wire(order, request.order)
        response = await request.send()
        return result_from_wire(response.result)

    @rpc_call
    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str = ""
    ) -> TransitionResult:
        """Start, RevokeStart, Pause, Resume, Stop, Abort, Cancel or Clear a job order."""
        problem = actor_problem(actor)
        if problem is not None:
            return problem
        if not isinstance(transition, Transition):
            return _invalid("transition must be a Transition", "transition")
        if not isinstance(job_order_id, str):
            return _invalid("job_order_id must be text", "job_order_id")
        if not isinstance(reason, str):
            return _invalid("reason must be text", "reason")
        request = self._cap.control_request()
        wire.actor_to_wire(actor, request.actor)
        request.jobOrderId = job_order_id
        request.transition = _TRANSITION_TO_WIRE[transition]
        request.reason = reason
        response = await request.send()
        return result_from_wire(response.result)

    @rpc_call
    async def list(self) -> builtins.list[JobStatus]:
        """The job order list, in the order the jobs were stored."""
        response = await self._cap.list()
        return [status_from_wire(job) for job in response.jobs]

    @rpc_call
    async def get(self, job_order_id: str) -> JobStatus | None:
        """One job of the list, or None when the list has none by that id."""
        response = await self._cap.get(job_order_id)
        return status_from_wire(response.job) if response.found else None

    @rpc_call
    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """Tell the jobs service that the cell was stopped from outside it."""
        problem = actor_problem(actor)
        if problem is not None:
            return problem
        request = self._cap.cellStopped_request()
        wire.actor_to_wire(actor, request.actor)
        request.reason = reason[:200]
        response = await request.send()
        return result_from_wire(response.result)

    @rpc_call
    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Ask for a robot fault reset behind approval; the result and the approval id."""
        problem = actor_problem(actor)
        if problem is not None:
            return problem, ""
        request = self._cap.requestFaultReset_request()
        wire.actor_to_wire(actor, request.actor)
        response = await request.send()
        return result_from_wire(response.result), str(response.approvalId)

    @rpc_call
    async def subscribe(
        self, on_change: Callable[[JobStatus], Awaitable[None]]
    ) -> FeedSubscription:
        """Call `on_change` with every later change, in order (for MES events: lossless)."""
        sink = _JobSink(on_change)
        response = await self._cap.subscribe(sink)
        return FeedSubscription(response.subscription, sink)

    async def mirror_into(self, feed: Feed[JobStatus | None]) -> FeedSubscription:
        """Publish every later change into `feed` (a follower that lags sees only the newest)."""
        return await self.subscribe(feed.publish)


class JobResultsClient:
    """Job results as seen through a JobResults capability."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def results(self, job_order_id: str) -> JobStatus | None:
        """One job's results (cleared jobs included), or None for an unknown id."""
        response = await self._cap.results(job_order_id)
        return status_from_wire(response.job) if response.found else None

    @rpc_call
    async def ended(self, since_ns: int) -> builtins.list[JobStatus]:
        """Jobs that went Ended or Aborted at or after `since_ns` (wall-clock ns), oldest first."""
        response = await self._cap.ended(since_ns)
        return [status_from_wire(job) for job in response.jobs]
