"""The OPC UA server for the plant MES: Machinery Job Management on ISA-95 Job Control V2.

The methods of JobOrderControl and JobOrderResults check their own arguments (asyncua checks
nothing: notes §4.2), map onto the JobOrders and JobResults capabilities and answer with what
the jobs service answered: each Call runs in its connection's own lane (gateways/mes/_callgate.py)
while the connection's other requests go on, so a call waits for the jobs service up to the
client's own request timeout (`answer_wait_s`: the Call's TimeoutHint less a margin, capped; a
default when the hint is 0), not a fixed few milliseconds. A call that outlives that is
answered UNCERTAIN with bit 4 while it goes on in the background (its outcome logged and shown
in JobOrderList and the status events): a Store or StoreAndStart stored after all is withdrawn
(Cancel, as the same actor, with the reason recorded) so the MES never has a job it was told
was refused; any other transition adds bit 33 (it may still take effect). Who may call what is
the security side's (gateways/mes/_users.py: `may_call`, the caller from `current_user`), and
the caller is the actor the jobs service records. StoreAndStart and Start make the jobs service
ask for an operator's approval; nothing here moves the cell, and this process never talks to
the PLC: the vendor Stop goes through the `stop` capability.

JobOrderList, JobOrderResponseList and the ISA95JobOrderStatusEventType events (one per new
entry of a job's history, its removal by Cancel or Clear included) come from the JobOrders
subscription, reconciled with a listing whenever it ends (gateways/mes/_jobfeed.py); the events
are emitted from the Server object (asyncua does not propagate events to it: notes §3.3), their
Time the moment of the change in the jobs service.
Alarm conditions (events from the Server object too, Acknowledge, ConditionRefresh) are
gateways/mes/_conditions.py's, given the `alarms` port.

This module holds the server's life (model, start, stop), the binding of the methods with their
access and argument checks (gateways/mes/_arguments.py), and the bounded calls every handler
goes through. The handlers are `MesServer`'s own, written beside it: JobOrderControl and
JobOrderResults in gateways/mes/_jobmethods.py, the vendor Stop and RequestFaultReset in
gateways/mes/_vendormethods.py; the cell-state loop is gateways/mes/_cellstate.py's, the drive
components' gateways/mes/_drives.py's.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from asyncua import Node, Server, ua

from cell import JOB_ORDER_LIMITS, Actor, Clock, DriveBoard, Feed, JobStatus, Settings
from gateways.mes import _isa95 as isa95
from gateways.mes._addressspace import (
    RECEIVER_METHODS,
    STATUS_EVENT_TYPE,
    MesNodes,
    build_address_space,
)
from gateways.mes._arguments import _expected_inputs, check_arguments
from gateways.mes._callgate import CallGate, has_invalid_utf8, request_timeout_hint_s
from gateways.mes._cellstate import _CellStateWriter
from gateways.mes._conditions import AlarmsPort, ConditionManager
from gateways.mes._drives import DriveWriter, build_drive_components
from gateways.mes._jobevents import END_STATE, END_STATE_NUMBER
from gateways.mes._jobfeed import JobEvent, JobFeed
from gateways.mes._jobmethods import _TRANSITIONS, JobsPort, _JobOrderMethods
from gateways.mes._jobstate import _JobStateWriter
from gateways.mes._nodesets import import_nodesets
from gateways.mes._security import configure_security
from gateways.mes._securityledger import Recorder
from gateways.mes._transport import transport_limits
from gateways.mes._users import IdentityPort, current_user, may_call
from gateways.mes._vendormethods import StopPort, _VendorMethods

log = logging.getLogger(__name__)

T = TypeVar("T")
SERVICE = "gateways.mes"
# How long a method waits for the jobs service: the client's TimeoutHint less a margin (a
# quarter of it, at most ANSWER_MARGIN_MAX_S) so the answer is on the wire before the client
# gives up; ANSWER_WAIT_DEFAULT_S when the client sent no hint, never beyond ANSWER_WAIT_MAX_S.
ANSWER_WAIT_DEFAULT_S = 5.0
ANSWER_WAIT_MAX_S = 30.0
ANSWER_MARGIN_MAX_S = 1.0
# A call that outlived its wait is given this long in the background, then cancelled.
LATE_ANSWER_S = 10.0
# Calls still waiting in the background beyond which new ones are refused at once.
LATE_CALLS_MAX = 32


# -- the server -----------------------------------------------------------------------------


def _invalid_utf8(inputs: tuple[ua.Variant, ...]) -> ua.CallMethodResult | None:
    """BadInvalidArgument, naming the arguments, when a string argument was not valid UTF-8."""
    results = [
        ua.StatusCode(ua.StatusCodes.BadInvalidArgument) if has_invalid_utf8(v) else ua.StatusCode()
        for v in inputs
    ]
    if all(r.is_good() for r in results):
        return None
    return ua.CallMethodResult(
        StatusCode=ua.StatusCode(ua.StatusCodes.BadInvalidArgument), InputArgumentResults=results
    )


@dataclass(frozen=True, slots=True)
class MesModel:
    """The information model, built and not yet served: an initialised asyncua server with the
    companion NodeSets imported and the cell's machine in it (no method bound, not listening)."""

    server: Server
    nodes: MesNodes


async def load_model(settings: Settings, nodeset_folder: Path) -> MesModel:
    """Build the information model (about 1.5 s of CPU: asyncua's standard address space, then
    the NodeSets); it needs no other service, so the process does it before it connects."""
    return await _build_model(Server(), settings, nodeset_folder)


async def _build_model(server: Server, settings: Settings, nodeset_folder: Path) -> MesModel:
    server.iserver.max_session_timeout_ms = settings.opcua_session_timeout_s * 1000
    server.iserver.bind_condition_methods = True  # before init(): ConditionRefresh
    await server.init()
    server.set_server_name(f"{settings.cell_name} cell supervisor")
    server.set_endpoint(endpoint_of(settings))
    await import_nodesets(server, nodeset_folder)
    nodes = await build_address_space(server, settings)
    drives = await build_drive_components(server, nodes.cell, nodes.ns, settings)
    return MesModel(server, dataclasses.replace(nodes, drives=drives))


def answer_wait_s(timeout_hint_s: float) -> float:
    """How long a method waits for the jobs service, for a Call with this TimeoutHint."""
    if timeout_hint_s <= 0:
        return ANSWER_WAIT_DEFAULT_S
    margin = min(ANSWER_MARGIN_MAX_S, timeout_hint_s / 4)
    return min(ANSWER_WAIT_MAX_S, timeout_hint_s - margin)


def endpoint_of(settings: Settings) -> str:
    """The endpoint URL the server listens on."""
    return f"opc.tcp://{settings.opcua_host}:{settings.opcua_port}/"


class MesServer(_JobOrderMethods, _VendorMethods, _CellStateWriter, _JobStateWriter):
    """The OPC UA server: the address space, its methods and the loops that keep it current.

    Given a `model` (from `load_model`) it serves that; otherwise `start` builds one from the
    NodeSets in `nodeset_folder`.
    """

    def __init__(
        self,
        settings: Settings,
        jobs: JobsPort,
        stop: StopPort,
        clock: Clock,
        nodeset_folder: Path,
        identity: IdentityPort,
        record: Recorder | None = None,
        alarms: AlarmsPort | None = None,
        model: MesModel | None = None,
    ) -> None:
        self._settings = settings
        self._jobs = jobs
        self._stop = stop
        self._clock = clock
        self._nodeset_folder = nodeset_folder
        self._identity = identity
        self._record = record
        self._model = model
        self._server = model.server if model is not None else Server()
        self._nodes: MesNodes | None = None
        self._late: set[asyncio.Task[Any]] = set()
        self._gate = CallGate()
        self._shown: dict[tuple[str, int], tuple[JobStatus, Any, Any]] = {}
        self._feed = JobFeed(jobs, self, clock)
        self._event: Any = None
        self._alarms = alarms
        self._conditions: ConditionManager | None = None
        self.endpoint = endpoint_of(settings)

    @property
    def opcua(self) -> Server:
        """The asyncua server underneath, for the diagnostics that read its sessions."""
        return self._server

    @property
    def nodes(self) -> MesNodes:
        """The built address space (after `start`)."""
        if self._nodes is None:
            raise RuntimeError("the MES server has not been started")
        return self._nodes

    async def start(self) -> None:
        """Bind the methods, arm events, conditions and security, and listen on the configured
        address (building the model first unless it was given)."""
        model = self._model or await _build_model(
            self._server, self._settings, self._nodeset_folder
        )
        self._model = None  # served once: a second start would bind everything twice
        server = self._server
        self._nodes = model.nodes
        await self._bind_methods(self._nodes)
        self._event = await server.get_event_generator(
            ua.NodeId(STATUS_EVENT_TYPE, self._nodes.ns.isa95), server.nodes.server
        )
        for field in ("JobOrder", "JobState", "JobResponse"):
            self._event.event.data_types[field] = ua.VariantType.ExtensionObject
        self._event.event.SourceNode = self._nodes.job_order_control.nodeid
        self._event.event.SourceName = "JobOrderControl"
        self._event.event.Severity = 100
        if self._alarms is not None:
            self._conditions = ConditionManager(
                server,
                self._nodes.cell,
                self._nodes.ns.vendor,
                self._settings.cell_name,
                self._alarms,
                self._clock,
            )
            await self._conditions.start()
        await configure_security(
            server, self._settings, self._identity, record=self._record, clock=self._clock
        )
        sizing = transport_limits(self._nodes.ns.isa95)
        server.limits = sizing.limits
        log.info(
            "OPC UA transport: messages up to %d MiB in %d chunks of %d bytes "
            "(JobOrderList of %d job orders at the field limits: %.1f MiB)",
            sizing.limits.max_message_size // (1024 * 1024),
            sizing.limits.max_chunk_count,
            sizing.limits.max_send_buffer,
            JOB_ORDER_LIMITS.job_orders_max,
            sizing.job_order_list_bytes / (1024 * 1024),
        )
        self._gate.install_on(server.iserver)
        await server.start()

    async def stop(self) -> None:
        """Stop listening; cancel the calls still waiting in the background."""
        for task in list(self._late):
            task.cancel()
        await self._gate.aclose()
        if self._conditions is not None:
            self._conditions.stop()
        with contextlib.suppress(Exception):
            await self._server.stop()

    async def follow_drives(self, drives: Feed[DriveBoard]) -> None:
        """Keep the drive components in step with the mirrored drive board."""
        writer = DriveWriter(
            self.nodes.drives, self._clock, self._settings.canopen_data_age_limit_ms
        )
        await writer.follow(drives)

    async def follow_alarms(self) -> None:
        """Keep the alarm conditions in step with the alarm service (none without `alarms`)."""
        if self._conditions is not None:
            await self._conditions.follow()

    # -- binding ----------------------------------------------------------------------------

    async def _bind_methods(self, nodes: MesNodes) -> None:
        control, results = nodes.job_order_control, nodes.job_order_results
        handlers: dict[str, Callable[..., Awaitable[Any]]] = {
            "Store": lambda order, comment: self._submit(order, comment, start=False),
            "StoreAndStart": lambda order, comment: self._submit(order, comment, start=True),
            "Update": self._update,
        }
        for name in RECEIVER_METHODS:
            if name not in handlers:
                handlers[name] = self._control_handler(_TRANSITIONS[name])
            await self._link(nodes.receiver_methods[name], control, name, handlers[name])
        await self._link(
            nodes.result_methods["RequestJobResponseByJobOrderID"],
            results,
            "RequestJobResponseByJobOrderID",
            self._response_by_id,
        )
        await self._link(
            nodes.result_methods["RequestJobResponseByJobOrderState"],
            results,
            "RequestJobResponseByJobOrderState",
            self._responses_by_state,
        )
        await self._link(
            nodes.supervisor_nodes.stop, nodes.supervisor, "SupervisorStop", self._cell_stop
        )
        await self._link(
            nodes.supervisor_nodes.request_fault_reset,
            nodes.supervisor,
            "RequestFaultReset",
            self._request_fault_reset,
        )

    async def _link(
        self, method: Node, owner: Node, name: str, handler: Callable[..., Awaitable[Any]]
    ) -> None:
        expected = await _expected_inputs(method)
        owner_id = owner.nodeid
        rule_name = "Stop" if name == "SupervisorStop" else name

        async def call(parent: ua.NodeId, *inputs: ua.Variant) -> Any:
            if parent != owner_id:
                return ua.StatusCode(ua.StatusCodes.BadMethodInvalid)
            user = current_user()
            if not may_call(user, rule_name):
                log.warning(
                    "%s refused for %s: the role may not call it (BadUserAccessDenied)",
                    name,
                    user.name if user is not None else "no user",
                    extra={"method": name, "status": "BadUserAccessDenied"},
                )
                return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)
            wrong = check_arguments(inputs, expected) or _invalid_utf8(inputs)
            if wrong is not None:
                log.warning(
                    "%s refused for %s: arguments do not fit (%s)",
                    name,
                    user.name if user is not None else "no user",
                    wrong.StatusCode.name,
                    extra={"method": name, "status": wrong.StatusCode.name},
                )
                return wrong
            return await handler(*(v.Value for v in inputs))

        self._server.link_method(method, call)

    # -- who asks ---------------------------------------------------------------------------

    def _actor(self) -> Actor:
        user = current_user()
        if user is None:  # not a client's call; may_call has refused those already
            return Actor(service=SERVICE, person="unknown", terminal="opcua")
        # The identity session goes with it: jobs resolves the person from it, not from the name.
        return Actor(
            service=SERVICE,
            person=user.name,
            terminal=(user.terminal or "opcua")[:128],
            session=user.identity_token,
        )

    # -- bounded calls ----------------------------------------------------------------------

    async def _bounded(
        self,
        what: str,
        call: Coroutine[Any, Any, T],
        undo: Callable[[T], Awaitable[None]] | None = None,
    ) -> T:
        """`call`'s answer if it comes within `answer_wait_s` of the Call's TimeoutHint;
        TimeoutError otherwise, the call going on in the background (bounded by LATE_ANSWER_S,
        outcome logged, and given to `undo` when it comes: the caller was told it failed)."""
        if len(self._late) >= LATE_CALLS_MAX:
            call.close()
            raise TimeoutError(f"{len(self._late)} calls to the jobs service still unanswered")
        wait_s = answer_wait_s(request_timeout_hint_s())
        task = asyncio.ensure_future(call)
        timer = asyncio.ensure_future(self._clock.sleep(wait_s))
        try:
            await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if task.done():
            return task.result()
        log.warning(
            "%s: no answer within %.2f s (the client's request timeout less a margin); "
            "answered UNCERTAIN, still waiting in the background",
            what,
            wait_s,
            extra={"call": what},
        )
        watcher = asyncio.ensure_future(self._late_answer(what, task, undo))
        self._late.add(watcher)
        watcher.add_done_callback(self._late.discard)
        raise TimeoutError(what)

    async def _late_answer(
        self,
        what: str,
        task: asyncio.Future[Any],
        undo: Callable[[Any], Awaitable[None]] | None = None,
    ) -> None:
        """Wait up to LATE_ANSWER_S for a call already answered UNCERTAIN; log its outcome and
        hand it to `undo`."""
        timer = asyncio.ensure_future(self._clock.sleep(LATE_ANSWER_S))
        try:
            await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
            if not task.done():
                task.cancel()  # given up, or this service stops
        if not task.done():
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            log.warning("%s: given up after %.0f s", what, LATE_ANSWER_S, extra={"call": what})
        elif task.cancelled():
            log.warning("%s: cancelled before it was answered", what, extra={"call": what})
        elif task.exception() is not None:
            log.warning("%s: failed late: %s", what, task.exception(), extra={"call": what})
        else:
            log.info("%s: answered late: %s", what, task.result(), extra={"call": what})
            if undo is not None:
                try:
                    await undo(task.result())
                except Exception:
                    log.exception("%s: undoing the late answer failed", what)

    # -- the job feed's output ---------------------------------------------------------------

    @property
    def job_feed(self) -> JobFeed:
        """What follows the jobs service for the lists and the status events."""
        return self._feed

    async def follow_jobs(self) -> None:
        """Keep JobOrderList, JobOrderResponseList and the status events in step with the jobs
        service, for the service's life."""
        await self._feed.run()

    async def show_jobs(self, jobs: list[JobStatus]) -> None:
        """Write JobOrderList and JobOrderResponseList (the job feed calls this). A job's
        entries are built once per change of it, not on every write of the lists: with a
        thousand jobs the lists are rewritten on each change of any one of them."""
        nodes = self.nodes
        isa95_ns = nodes.ns.isa95
        shown: dict[tuple[str, int], tuple[JobStatus, Any, Any]] = {}
        listed: list[Any] = []
        responses: list[Any] = []
        for job in jobs:
            key = (job.order.job_order_id, len(job.history))
            cached = self._shown.get(key)
            if cached is None or cached[0] != job:
                response = (
                    isa95.response_to_isa95(job, isa95_ns) if isa95.has_response(job) else None
                )
                cached = (job, isa95.job_to_isa95(job, isa95_ns), response)
            shown[key] = cached
            listed.append(cached[1])
            if cached[2] is not None:
                responses.append(cached[2])
        self._shown = shown
        await nodes.job_order_list.write_value(ua.Variant(listed, ua.VariantType.ExtensionObject))
        await nodes.job_order_response_list.write_value(
            ua.Variant(responses, ua.VariantType.ExtensionObject)
        )

    async def emit_job_event(self, event: JobEvent) -> None:
        """Emit one ISA95JobOrderStatusEventType from the Server object (the job feed calls
        this); its Time is when the change happened in the jobs service, its Severity the
        event's, its JobState what the entry led to (EndState for a removal), and the
        JobResponse's JobState the same (OPC 10031-4 §6.2.6: they shall be identical)."""
        isa95_ns = self.nodes.ns.isa95
        job = event.job
        fields = self._event.event
        if event.removed:
            state_type = isa95.structure("ISA95StateDataType")
            job_state = [
                state_type(
                    BrowsePath=ua.RelativePath(),
                    StateText=ua.LocalizedText(END_STATE),
                    StateNumber=END_STATE_NUMBER,
                )
            ]
        else:
            job_state = isa95.state_to_isa95(event.state, event.substate, isa95_ns)
        response = isa95.response_to_isa95(job, isa95_ns) if isa95.has_response(job) else None
        if response is not None:
            response.JobState = job_state
        fields.JobOrder = isa95.order_to_isa95(job.order)
        fields.JobState = job_state
        fields.JobResponse = response
        fields.Severity = event.severity
        await self._event.trigger(time_attr=isa95.event_time(event.at_ns), message=event.message)
