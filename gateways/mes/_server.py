"""The OPC UA server for the plant MES: Machinery Job Management on ISA-95 Job Control V2.

The methods of JobOrderControl and JobOrderResults check their own arguments (asyncua checks
nothing: notes §4.2), map onto the JobOrders and JobResults capabilities and answer within
milliseconds: asyncua serves one request at a time per connection (notes §4.6), so every call to
the jobs service is bounded by `CALL_TIMEOUT_S`, and a call that outlives it is answered
UNCERTAIN with ReturnStatus bits 4 and 33 while it goes on in the background (its outcome is
logged and shows in JobOrderList and the status events). Who may call what is the security
side's (gateways/mes/_security.py: `may_call`, the caller from `current_user`), and the caller
is the actor the jobs service records. StoreAndStart and Start make the jobs service ask for an
operator's approval; nothing here moves the cell, and this process never
talks to the PLC: the vendor Stop goes through the `stop` capability.

JobOrderList, JobOrderResponseList and the ISA95JobOrderStatusEventType events (one per new
entry of a job's history, its removal by Cancel or Clear included) come from the JobOrders
subscription, reconciled with a listing whenever it ends (gateways/mes/_jobfeed.py); the events
are emitted from the Server object (asyncua does not propagate events to it: notes §3.3), their
Time the moment of the change in the jobs service.
Alarm conditions (events from the Server object too, Acknowledge, ConditionRefresh) are
gateways/mes/_conditions.py's, given the `alarms` port.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

from asyncua import Node, Server, ua

from cell import (
    Actor,
    CapabilityError,
    CellMode,
    CellStatus,
    Clock,
    CommandResult,
    Feed,
    JobOrder,
    JobStatus,
    RobotMode,
    SafetySnapshot,
    Settings,
    Transition,
    TransitionResult,
)
from gateways.mes import _isa95 as isa95
from gateways.mes._addressspace import (
    RECEIVER_METHODS,
    STATUS_EVENT_TYPE,
    MesNodes,
    build_address_space,
    set_state,
)
from gateways.mes._conditions import AlarmsPort, ConditionManager
from gateways.mes._jobfeed import JobEvent, JobFeed, JobFeedPort
from gateways.mes._nodesets import import_nodesets
from gateways.mes._security import (
    IdentityPort,
    Recorder,
    configure_security,
    current_user,
    may_call,
)

log = logging.getLogger(__name__)

T = TypeVar("T")
SERVICE = "gateways.mes"
# A method answers within this long even when the jobs service is stuck; a read queued behind
# it on the same connection waits no longer than this (the must-hold is 100 ms).
CALL_TIMEOUT_S = 0.05
# A call that outlived CALL_TIMEOUT_S is given this long in the background, then cancelled.
LATE_ANSWER_S = 10.0
# Calls still waiting in the background beyond which new ones are refused at once.
LATE_CALLS_MAX = 32
STOP_TIMEOUT_S = 0.08
# The vendor object's data age is written at least this often when nothing else changes.
CELL_REFRESH_S = 1.0

_TRANSITIONS = {
    "Start": Transition.START,
    "RevokeStart": Transition.REVOKE_START,
    "Pause": Transition.PAUSE,
    "Resume": Transition.RESUME,
    "Stop": Transition.STOP,
    "Abort": Transition.ABORT,
    "Cancel": Transition.CANCEL,
    "Clear": Transition.CLEAR,
}


class JobsPort(JobFeedPort, Protocol):
    """The jobs service as the MES server uses it (JobOrders and JobResults; its list and
    subscription are the job feed's)."""

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store or StoreAndStart."""
        ...

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Update."""
        ...

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str
    ) -> TransitionResult:
        """Any other transition."""
        ...

    async def results(self, job_order_id: str) -> JobStatus | None:
        """One job's results, cleared ones included."""
        ...

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Ask for a robot fault reset behind approval; the result and the approval id."""
        ...


class StopPort(Protocol):
    """The `stop` capability."""

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Ask for a normal cycle stop."""
        ...


# -- helpers --------------------------------------------------------------------------------


def _uncertain(*outputs: ua.Variant) -> ua.CallMethodResult:
    return ua.CallMethodResult(
        StatusCode=ua.StatusCode(ua.StatusCodes.Uncertain), OutputArguments=list(outputs)
    )


def _status(bits: int) -> ua.Variant:
    return ua.Variant(bits, ua.VariantType.UInt64)


def _answer(bits: int, *outputs: ua.Variant) -> list[ua.Variant] | ua.CallMethodResult:
    """GOOD with ReturnStatus bit 0, or UNCERTAIN with the bits (never BAD: Annex B.2)."""
    if bits == isa95.RS_OK:
        return [*outputs, _status(bits)]
    return _uncertain(*outputs, _status(bits))


@dataclass(frozen=True, slots=True)
class _Expected:
    """One input argument as the method node declares it."""

    name: str
    data_type: ua.NodeId
    value_rank: int
    structure: type | None


async def _expected_inputs(method: Node) -> list[_Expected]:
    try:
        arguments = await (await method.get_child("0:InputArguments")).read_value()
    except ua.UaError:
        return []
    return [
        _Expected(a.Name, a.DataType, a.ValueRank, ua.extension_objects_by_datatype.get(a.DataType))
        for a in arguments
    ]


def check_arguments(
    inputs: tuple[ua.Variant, ...], expected: list[_Expected]
) -> ua.CallMethodResult | None:
    """The Call service's answer to wrong arguments (Annex B.1), or None when they fit."""
    if len(inputs) < len(expected):
        return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadArgumentsMissing))
    if len(inputs) > len(expected):
        return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadTooManyArguments))
    results: list[ua.StatusCode] = []
    for variant, want in zip(inputs, expected, strict=True):
        results.append(ua.StatusCode() if _fits(variant, want) else _mismatch())
    if any(not r.is_good() for r in results):
        return ua.CallMethodResult(
            StatusCode=ua.StatusCode(ua.StatusCodes.BadInvalidArgument),
            InputArgumentResults=results,
        )
    return None


def _mismatch() -> ua.StatusCode:
    return ua.StatusCode(ua.StatusCodes.BadTypeMismatch)


def _fits(variant: ua.Variant, want: _Expected) -> bool:
    value = variant.Value
    if want.value_rank >= 1:
        if value is not None and not isinstance(value, list):
            return False
        values = value or []
    else:
        if isinstance(value, list) or (value is None and want.structure is not None):
            return False
        values = [value]
    if want.structure is not None:
        return all(isinstance(v, want.structure) for v in values)
    if want.data_type.NamespaceIndex == 0:
        if variant.VariantType == ua.VariantType.Null and want.value_rank >= 1:
            return True  # a null array is an empty array
        return bool(variant.VariantType == ua.datatype_to_varianttype(want.data_type))
    return True


# -- the server -----------------------------------------------------------------------------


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
    return MesModel(server, await build_address_space(server, settings))


def endpoint_of(settings: Settings) -> str:
    """The endpoint URL the server listens on."""
    return f"opc.tcp://{settings.opcua_host}:{settings.opcua_port}/"


class MesServer:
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
        await server.start()

    async def stop(self) -> None:
        """Stop listening; cancel the calls still waiting in the background."""
        for task in list(self._late):
            task.cancel()
        if self._conditions is not None:
            self._conditions.stop()
        with contextlib.suppress(Exception):
            await self._server.stop()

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
            if not may_call(current_user(), rule_name):
                return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)
            wrong = check_arguments(inputs, expected)
            if wrong is not None:
                return wrong
            return await handler(*(v.Value for v in inputs))

        self._server.link_method(method, call)

    # -- who asks ---------------------------------------------------------------------------

    def _actor(self) -> Actor:
        user = current_user()
        if user is None:  # not a client's call; may_call has refused those already
            return Actor(service=SERVICE, person="unknown", terminal="opcua")
        return Actor(service=SERVICE, person=user.name, terminal=(user.terminal or "opcua")[:128])

    # -- bounded calls ----------------------------------------------------------------------

    async def _bounded(self, what: str, call: Coroutine[Any, Any, T]) -> T:
        """`call`'s answer if it comes within CALL_TIMEOUT_S; TimeoutError otherwise, the call
        going on in the background (bounded by LATE_ANSWER_S, outcome logged)."""
        if len(self._late) >= LATE_CALLS_MAX:
            call.close()
            raise TimeoutError(f"{len(self._late)} calls to the jobs service still unanswered")
        task = asyncio.ensure_future(call)
        timer = asyncio.ensure_future(self._clock.sleep(CALL_TIMEOUT_S))
        try:
            await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if task.done():
            return task.result()
        log.warning(
            "%s: no answer within %.0f ms; answered UNCERTAIN, still waiting in the background",
            what,
            CALL_TIMEOUT_S * 1000,
            extra={"call": what},
        )
        watcher = asyncio.ensure_future(self._late_answer(what, task))
        self._late.add(watcher)
        watcher.add_done_callback(self._late.discard)
        raise TimeoutError(what)

    async def _late_answer(self, what: str, task: asyncio.Future[Any]) -> None:
        """Wait up to LATE_ANSWER_S for a call already answered UNCERTAIN; log its outcome."""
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

    async def _transition(self, what: str, call: Coroutine[Any, Any, TransitionResult]) -> Any:
        try:
            result = await self._bounded(what, call)
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT | isa95.RS_NO_ANSWER_IN_TIME)
        except CapabilityError as err:
            log.warning("%s: the jobs service is unavailable: %s", what, err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT)
        if not result.ok:
            log.info(
                "%s refused: %s",
                what,
                result.detail,
                extra={"refusal": result.refusal.value, "field": result.field_name},
            )
        return _answer(isa95.refusal_bits(result.refusal))

    # -- JobOrderControl --------------------------------------------------------------------

    async def _submit(self, job_order: Any, comment: Any, start: bool) -> Any:
        method = "StoreAndStart" if start else "Store"
        order = isa95.order_from_isa95(job_order)
        if isinstance(order, isa95.OrderProblem):
            log.info("%s refused: %s", method, order.detail, extra={"field": order.field_name})
            return _answer(isa95.RS_INVALID_REQUEST)
        actor = self._actor()
        return await self._transition(
            f"{method} {order.job_order_id}", self._jobs.submit(actor, order, start)
        )

    async def _update(self, job_order: Any, comment: Any) -> Any:
        order = isa95.order_from_isa95(job_order)
        if isinstance(order, isa95.OrderProblem):
            log.info("Update refused: %s", order.detail, extra={"field": order.field_name})
            return _answer(isa95.RS_INVALID_REQUEST)
        return await self._transition(
            f"Update {order.job_order_id}", self._jobs.update(self._actor(), order)
        )

    def _control_handler(self, transition: Transition) -> Callable[[str, Any], Awaitable[Any]]:
        async def control(job_order_id: str, comment: Any) -> Any:
            return await self._transition(
                f"{transition.value} {job_order_id}",
                self._jobs.control(
                    self._actor(), job_order_id, transition, isa95.comment_text(comment)
                ),
            )

        return control

    # -- JobOrderResults --------------------------------------------------------------------

    async def _response_by_id(self, job_order_id: str) -> Any:
        isa95_ns = self.nodes.ns.isa95
        empty = ua.Variant(
            isa95.structure("ISA95JobResponseDataType")(JobOrderID=job_order_id),
            ua.VariantType.ExtensionObject,
        )
        try:
            job = await self._bounded(
                f"RequestJobResponseByJobOrderID {job_order_id}", self._jobs.results(job_order_id)
            )
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT | isa95.RS_NO_ANSWER_IN_TIME, empty)
        except CapabilityError as err:
            log.warning("RequestJobResponseByJobOrderID: the jobs service is unavailable: %s", err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, empty)
        if job is None:
            return _answer(isa95.RS_UNKNOWN_ID, empty)
        response = isa95.response_to_isa95(job, isa95_ns)
        return _answer(isa95.RS_OK, ua.Variant(response, ua.VariantType.ExtensionObject))

    async def _responses_by_state(self, states: Any) -> Any:
        isa95_ns = self.nodes.ns.isa95
        none = ua.Variant([], ua.VariantType.ExtensionObject)
        wanted = isa95.states_from_isa95(states or [])
        if wanted is None:
            return _answer(isa95.RS_INVALID_REQUEST, none)
        try:
            jobs = await self._bounded("RequestJobResponseByJobOrderState", self._jobs.list())
        except TimeoutError:
            return _answer(isa95.RS_UNABLE_TO_ACCEPT | isa95.RS_NO_ANSWER_IN_TIME, none)
        except CapabilityError as err:
            log.warning("RequestJobResponseByJobOrderState: jobs service unavailable: %s", err)
            return _answer(isa95.RS_UNABLE_TO_ACCEPT, none)
        responses = [
            isa95.response_to_isa95(job, isa95_ns)
            for job in jobs
            if job.state in wanted and not job.removed
        ]
        return _answer(isa95.RS_OK, ua.Variant(responses, ua.VariantType.ExtensionObject))

    # -- the vendor fault reset request -----------------------------------------------------

    async def _request_fault_reset(self) -> Any:
        """Ask for a robot fault reset; a person approves it at the console."""
        actor = self._actor()
        try:
            result, approval_id = await self._bounded(
                "RequestFaultReset", self._jobs.request_fault_reset(actor)
            )
        except TimeoutError:
            return ua.StatusCode(ua.StatusCodes.BadTimeout)
        except CapabilityError as err:
            log.warning("RequestFaultReset: the jobs service is unavailable: %s", err)
            return ua.StatusCode(ua.StatusCodes.BadCommunicationError)
        log.info(
            "fault reset asked by %s over OPC UA: %s",
            actor.person,
            approval_id or "refused",
            extra={"detail": result.detail},
        )
        return [
            ua.Variant(bool(approval_id), ua.VariantType.Boolean),
            ua.Variant(approval_id, ua.VariantType.String),
            ua.Variant(result.detail, ua.VariantType.String),
        ]

    # -- the vendor Stop --------------------------------------------------------------------

    async def _cell_stop(self) -> Any:
        actor = self._actor()
        task = asyncio.ensure_future(self._stop.stop(actor, "Stop called by the MES over OPC UA"))
        timer = asyncio.ensure_future(self._clock.sleep(STOP_TIMEOUT_S))
        try:
            await asyncio.wait([task, timer], return_when=asyncio.FIRST_COMPLETED)
        finally:
            timer.cancel()
        if not task.done():
            # The stop request is not withdrawn: it goes on, and its outcome is logged.
            watcher = asyncio.ensure_future(self._late_answer("Stop (vendor)", task))
            self._late.add(watcher)
            watcher.add_done_callback(self._late.discard)
            return ua.StatusCode(ua.StatusCodes.BadTimeout)
        try:
            result = task.result()
        except CapabilityError as err:
            log.warning("vendor Stop: the PLC gateway is unavailable: %s", err)
            return ua.StatusCode(ua.StatusCodes.BadCommunicationError)
        log.info(
            "vendor Stop by %s: %s",
            actor.person,
            result.outcome.value,
            extra={"detail": result.detail},
        )
        return [
            ua.Variant(result.accepted, ua.VariantType.Boolean),
            ua.Variant(result.detail or result.outcome.value, ua.VariantType.String),
        ]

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
        """Write JobOrderList and JobOrderResponseList (the job feed calls this)."""
        nodes = self.nodes
        isa95_ns = nodes.ns.isa95
        listed = [isa95.job_to_isa95(job, isa95_ns) for job in jobs]
        responses = [
            isa95.response_to_isa95(job, isa95_ns) for job in jobs if isa95.has_response(job)
        ]
        await nodes.job_order_list.write_value(ua.Variant(listed, ua.VariantType.ExtensionObject))
        await nodes.job_order_response_list.write_value(
            ua.Variant(responses, ua.VariantType.ExtensionObject)
        )

    async def emit_job_event(self, event: JobEvent) -> None:
        """Emit one ISA95JobOrderStatusEventType from the Server object (the job feed calls
        this); its Time is when the change happened in the jobs service."""
        isa95_ns = self.nodes.ns.isa95
        job = event.job
        fields = self._event.event
        fields.JobOrder = isa95.order_to_isa95(job.order)
        fields.JobState = isa95.state_to_isa95(event.state, event.substate, isa95_ns)
        fields.JobResponse = (
            isa95.response_to_isa95(job, isa95_ns) if isa95.has_response(job) else None
        )
        await self._event.trigger(time_attr=isa95.event_time(event.at_ns), message=event.message)

    # -- cell state -------------------------------------------------------------------------

    async def follow_cell(self, status: Feed[CellStatus], safety: Feed[SafetySnapshot]) -> None:
        """Keep MachineryItemState, MachineryOperationMode and the vendor object current: at
        once on every change of either feed, and the data age at least once a second."""
        changed = asyncio.Event()

        async def watch(feed: Feed[Any]) -> None:
            async for _ in feed.follow():
                changed.set()

        shown: tuple[CellStatus, SafetySnapshot] | None = None
        last_write_ns = 0
        async with asyncio.TaskGroup() as group:
            group.create_task(watch(status))
            group.create_task(watch(safety))
            while True:
                changed.clear()
                # A newer check of the same snapshot is not news; the age is refreshed below.
                now = (status.latest, _content(safety.latest))
                stale_s = (self._clock.monotonic_ns() - last_write_ns) / 1e9
                if now != shown or stale_s >= CELL_REFRESH_S:
                    await self.show_cell(status.latest, safety.latest)
                    shown, last_write_ns = now, self._clock.monotonic_ns()
                waiter = asyncio.ensure_future(changed.wait())
                timer = asyncio.ensure_future(self._clock.sleep(CELL_REFRESH_S))
                try:
                    await asyncio.wait({waiter, timer}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
                    timer.cancel()

    async def show_cell(self, status: CellStatus, safety: SafetySnapshot) -> None:
        """Write one reading of the cell's status and safety."""
        nodes = self.nodes
        machinery = nodes.ns.machinery
        item_state = item_state_of(status, safety)
        await set_state(nodes.item_state, nodes.item_state_type, item_state, machinery)
        mode = operation_mode_of(safety.mode)
        await set_state(nodes.operation_mode, nodes.operation_mode_type, mode, machinery)
        vendor = nodes.supervisor_nodes
        # The live age of the PLC data: what the snapshot said, plus the time since it was said.
        age_ms = safety.age_ms_at(self._clock.monotonic_ns())
        writes: list[tuple[Node, ua.Variant]] = [
            (vendor.cell_state, ua.Variant(item_state, ua.VariantType.String)),
            (vendor.robot_mode, ua.Variant(status.robot_mode.value, ua.VariantType.String)),
            (
                vendor.active_program,
                ua.Variant(min(max(status.active_program, 0), 0xFFFF), ua.VariantType.UInt16),
            ),
            (vendor.safety_ok, ua.Variant(safety.ok, ua.VariantType.Boolean)),
            (
                vendor.safety_reasons,
                ua.Variant([r.text for r in safety.reasons], ua.VariantType.String),
            ),
            (vendor.safety_stop_cause, ua.Variant(safety.stop_cause.value, ua.VariantType.String)),
            (vendor.safety_mode, ua.Variant(safety.mode.value, ua.VariantType.String)),
            (vendor.plc_link_up, ua.Variant(status.link_up, ua.VariantType.Boolean)),
            (
                vendor.plc_data_age_ms,
                ua.Variant(min(max(age_ms, 0), 0xFFFF_FFFF), ua.VariantType.UInt32),
            ),
        ]
        for node, value in writes:
            await node.write_value(value)


def _content(safety: SafetySnapshot) -> SafetySnapshot:
    """The snapshot without when it was checked: what a change of it means."""
    return dataclasses.replace(safety, checked_at_mono_ns=0, age_ms=0, taken_at_ns=0)


def item_state_of(status: CellStatus, safety: SafetySnapshot) -> str:
    """MachineryItemState (OPC 40001-1): NotAvailable, OutOfService, NotExecuting, Executing."""
    if not status.link_up or status.robot_mode is RobotMode.DISCONNECTED:
        return "NotAvailable"
    if status.faulted or not safety.ok or status.robot_mode is RobotMode.FAULT:
        return "OutOfService"
    if status.program_running and not status.program_paused:
        return "Executing"
    return "NotExecuting"


def operation_mode_of(mode: CellMode) -> str:
    """MachineryOperationMode: automatic is Processing, the manual modes are Setup."""
    return {
        CellMode.AUTO: "Processing",
        CellMode.T1: "Setup",
        CellMode.T2: "Setup",
        CellMode.UNKNOWN: "None",
    }[mode]
