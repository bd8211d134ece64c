"""Typed facades over the JobOrders and JobResults capabilities, both sides.

Servers adapt a plain job-order handler (the jobs service's logic) to the capabilities; clients
wrap a capability and return the frozen values of `cell._jobtypes`. Expected outcomes (a refused
transition, an unknown id) are return values; only a broken capability raises, as a
`CapabilityError`. The conversions to and from the wire are in `cell._jobwire`.
"""

from __future__ import annotations

import builtins
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._binding import HolderBinding, Recorder, minter_server
from cell._caps import FeedSubscription, SubscriptionServer, TaskSpawner
from cell._drivetypes import DriveAction
from cell._errors import rpc_call
from cell._feed import Feed
from cell._jobtypes import JobOrder, JobStatus, Transition, TransitionResult
from cell._jobwire import (
    TRANSITION_FROM_WIRE,
    TRANSITION_TO_WIRE,
    actor_problem,
    invalid,
    order_from_wire,
    order_problem,
    order_to_wire,
    result_from_wire,
    result_to_wire,
    status_from_wire,
    status_to_wire,
)
from cell._types import Actor

log = logging.getLogger(__name__)

# A drive's name as `[canopen] nodes` gives it; longer is refused before it is looked up.
MAX_DRIVE_NAME = 64
_DRIVE_ACTIONS = {action.value: action for action in DriveAction}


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

    async def request_drive_action(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """Ask for a drive command behind approval; the result and the approval id."""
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


PersonResolver = Callable[[Actor, str], Awaitable[Actor | str]]
"""Resolves who is behind a call from the identity session it carries (`Actor.session`): the
actor with the session's person, or why not (the resolver records a refusal itself)."""


class JobOrdersServer(schema.jobs.JobOrders.Server):  # type: ignore[misc]
    """Serves a JobOrdersHandler as the JobOrders capability of one holder (`binding`).

    Every call that names an actor is bound first: its service is the holder's, and a call that
    names another service is refused (and ledgered) before the handler sees it. With `resolve`
    the person comes from the call's identity session, never from `Actor.person`."""

    def __init__(
        self,
        handler: JobOrdersHandler,
        tasks: TaskSpawner,
        binding: HolderBinding,
        resolve: PersonResolver | None = None,
    ) -> None:
        self._handler = handler
        self._tasks = tasks
        self._binding = binding
        self._resolve = resolve

    async def _bound(self, actor: Any, method: str) -> Actor | TransitionResult:
        bound = await self._binding.bind(wire.actor_from_wire(actor), method)
        if isinstance(bound, str):
            return invalid(bound, "actor.service")
        if self._resolve is None:
            return bound
        resolved = await self._resolve(bound, method)
        return invalid(resolved, "actor.session") if isinstance(resolved, str) else resolved

    async def submit(self, actor: Any, order: Any, start: bool, _context: Any, **_: Any) -> None:
        """Store or StoreAndStart."""
        who = await self._bound(actor, "submit")
        if isinstance(who, Actor):
            result = await self._handler.submit(who, order_from_wire(order), bool(start))
        else:
            result = who
        result_to_wire(result, _context.results.init("result"))

    async def update(self, actor: Any, order: Any, _context: Any, **_: Any) -> None:
        """Update a job order."""
        who = await self._bound(actor, "update")
        if isinstance(who, Actor):
            result = await self._handler.update(who, order_from_wire(order))
        else:
            result = who
        result_to_wire(result, _context.results.init("result"))

    async def control(
        self, actor: Any, jobOrderId: str, transition: Any, reason: str, _context: Any, **_: Any
    ) -> None:
        """Any other transition."""
        kind = TRANSITION_FROM_WIRE.get(str(transition))
        who = await self._bound(actor, "control")
        if not isinstance(who, Actor):
            result = who
        elif kind is None:
            result = invalid(f"unknown transition {transition!s}", "transition")
        else:
            result = await self._handler.control(who, str(jobOrderId), kind, str(reason))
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
        who = await self._bound(actor, "cellStopped")
        if isinstance(who, Actor):
            result = await self._handler.cell_stopped(who, str(reason)[:200])
        else:
            result = who
        result_to_wire(result, _context.results.init("result"))

    async def requestFaultReset(self, actor: Any, _context: Any, **_: Any) -> None:
        """Ask for a robot fault reset behind approval."""
        who = await self._bound(actor, "requestFaultReset")
        approval_id = ""
        if isinstance(who, Actor):
            result, approval_id = await self._handler.request_fault_reset(who)
        else:
            result = who
        result_to_wire(result, _context.results.init("result"))
        _context.results.approvalId = approval_id

    async def requestDriveAction(
        self, actor: Any, action: str, drive: str, _context: Any, **_: Any
    ) -> None:
        """Ask for a drive command behind approval."""
        who = await self._bound(actor, "requestDriveAction")
        approval_id = ""
        kind = _DRIVE_ACTIONS.get(str(action))
        if not isinstance(who, Actor):
            result = who
        elif kind is None:
            shown = ", ".join(a.value for a in DriveAction)
            result = invalid(
                f"unknown drive action {str(action)[:40]!r} (one of {shown})", "action"
            )
        else:
            result, approval_id = await self._handler.request_drive_action(who, kind, str(drive))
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


def job_orders_minter(
    handler: JobOrdersHandler,
    tasks: TaskSpawner,
    record: Recorder,
    resolve: PersonResolver | None = None,
) -> Any:
    """The JobOrdersMinter the jobs service exports: one JobOrders bound to each holder, whose
    calls name their person through `resolve` (the jobs service's identity check)."""
    return minter_server(
        schema.jobs.JobOrdersMinter,
        lambda holder: JobOrdersServer(
            handler, tasks, HolderBinding("jobOrders", holder, record), resolve
        ),
    )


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
            return invalid("transition must be a Transition", "transition")
        if not isinstance(job_order_id, str):
            return invalid("job_order_id must be text", "job_order_id")
        if not isinstance(reason, str):
            return invalid("reason must be text", "reason")
        request = self._cap.control_request()
        wire.actor_to_wire(actor, request.actor)
        request.jobOrderId = job_order_id
        request.transition = TRANSITION_TO_WIRE[transition]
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
    async def request_drive_action(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """Ask for a drive command (enable, disable, fault reset of the drive named `drive`)
        behind approval; the result and the approval id ("" when refused)."""
        problem = actor_problem(actor)
        if problem is not None:
            return problem, ""
        if not isinstance(action, DriveAction):
            return invalid("action must be a DriveAction", "action"), ""
        if not isinstance(drive, str) or not 0 < len(drive) <= MAX_DRIVE_NAME:
            return invalid(
                f"drive must be a drive's name, 1..{MAX_DRIVE_NAME} characters", "drive"
            ), ""
        request = self._cap.requestDriveAction_request()
        wire.actor_to_wire(actor, request.actor)
        request.action = action.value
        request.drive = drive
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
