"""Alarm conditions on the MES OPC UA server: our own condition manager (notes §3.3).

asyncua has an event-field toolkit and no condition engine, so this module is the engine's
OPC UA face. The alarm service stays the one that decides: it owns the ISA-18.2 states, and
an Acknowledge here is relayed to it (AlarmActions) with the caller's identity session, which
it verifies itself.

- Following: the alarm list (AlarmView `active()`) is polled every `POLL_PERIOD_S`, and at once
  after an Acknowledge; only a change is shown. A list that cannot be read changes nothing
  (nothing is "returned to normal" because the alarm service is away); it is logged once.
- One condition per alarm key, an OffNormalAlarmType instance (the type the notes tested) with
  the stable NodeId `ns=<vendor>;s=<CellName>.Alarms.<key>` (its ConditionId), made the first
  time the key shows and kept. It is referenced from the cell by HasCondition only, not by a
  hierarchical reference: conditions come and go with the alarms, and the browse tree under
  the cell an MES integrator maps stays the same (Part 9 lets conditions stay out of it).
- Events: every change of a key's condition is one OffNormalAlarmType event emitted from the
  Server object (asyncua does not propagate events to it: notes §3.3), with SourceNode = the
  cell, SourceName = the key, ConditionName = the key, Message = the alarm text, a fresh
  EventId, and ActiveState, AckedState, Retain, SuppressedOrShelved, SuppressedState,
  OutOfServiceState, SilenceState, LatchedState. The instance's variables get the same values.
- Mapping (ISA-18.2 state -> Part 9): unack_active = active, unacknowledged; ack_active =
  active, acknowledged; returned_unack = inactive, unacknowledged; normal = inactive,
  acknowledged. Retain = active or unacknowledged. A key that leaves the list returned to
  normal (or was reset). Shelved, suppressed and out of service are overlays the engine shows
  as normal; they show here as SuppressedOrShelved (and SuppressedState, OutOfServiceState).
- Severity from the priority (`SEVERITY`): critical 900, high 700, medium 500, low 300.
  ConditionClassId: `safety.*` SafetyConditionClassType, `supervisor.*` SystemConditionClass
  Type, every other key ProcessConditionClassType.
- Acknowledge (the type method i=9111, or the condition's own, both bound here): arguments
  EventId (ByteString) and Comment (LocalizedText) are checked; the caller (`current_user()`)
  must pass `may_acknowledge` (the security module refuses the others first, with a
  ServiceFault BadUserAccessDenied; checked again here), so a `mes` or `viewer` user is never
  relayed. An EventId that is not one of the condition's since its last activation is
  BadEventIdUnknown; a condition already acknowledged is BadConditionBranchAlreadyAcked. The
  relay is bounded by `ACK_TIMEOUT_S` (asyncua serves one request per connection at a time:
  notes §4.6); a late answer is BadTimeout and the action goes on in the background, its
  outcome logged. The alarm service's refusals map to status codes (`_REFUSALS`).
- ConditionRefresh / ConditionRefresh2: asyncua's own (`iserver.bind_condition_methods`, set by
  the server before `init()`), which re-sends the last event of every condition with Retain.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import logging
from collections import deque
from collections.abc import Coroutine
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, TypeVar

from asyncua import Node, Server, ua
from asyncua.common.instantiate_util import instantiate
from asyncua.server.event_generator import EventGenerator

from cell import (
    ActionRefusal,
    ActionResult,
    Actor,
    AlarmAction,
    AlarmInfo,
    AlarmPriority,
    AlarmState,
    CapabilityError,
    Clock,
    Role,
)
from cell._waits import first_of, within
from gateways.mes._users import current_user, may_acknowledge

log = logging.getLogger(__name__)

T = TypeVar("T")
SERVICE = "gateways.mes"
POLL_PERIOD_S = 0.25
POLL_TIMEOUT_S = 1.0
# The relay of one Acknowledge answers within this long; a read behind it waits no longer.
ACK_TIMEOUT_S = 0.5
LATE_ACK_S = 10.0
# EventIds of one condition an Acknowledge may name (since its last activation).
EVENT_IDS_KEPT = 16
CONDITION_TYPE = ua.NodeId(ua.ObjectIds.OffNormalAlarmType)
ACKNOWLEDGE_METHOD = ua.NodeId(ua.ObjectIds.AcknowledgeableConditionType_Acknowledge)

SEVERITY = {
    AlarmPriority.CRITICAL: 900,
    AlarmPriority.HIGH: 700,
    AlarmPriority.MEDIUM: 500,
    AlarmPriority.LOW: 300,
}
_CLASSES = {
    "safety": (ua.ObjectIds.SafetyConditionClassType, "SafetyConditionClassType"),
    "supervisor": (ua.ObjectIds.SystemConditionClassType, "SystemConditionClassType"),
}
_PROCESS_CLASS = (ua.ObjectIds.ProcessConditionClassType, "ProcessConditionClassType")
_REFUSALS = {
    ActionRefusal.ROLE: ua.StatusCodes.BadUserAccessDenied,
    ActionRefusal.NOTHING_TO_ACK: ua.StatusCodes.BadConditionBranchAlreadyAcked,
    ActionRefusal.UNKNOWN_ALARM: ua.StatusCodes.BadNodeIdInvalid,
    ActionRefusal.UNAVAILABLE: ua.StatusCodes.BadCommunicationError,
}


class AlarmsPort(Protocol):
    """The alarm service as the condition manager uses it (AlarmView and AlarmActions)."""

    async def active(self) -> list[AlarmInfo]:
        """The alarm list now."""
        ...

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
        session_token: str,
    ) -> ActionResult:
        """One action for a person; the alarm service verifies the session and role."""
        ...


# -- what a condition shows -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ConditionView:
    """The Part 9 face of one alarm point at one moment."""

    active: bool
    acked: bool
    suppressed: bool
    shelved: bool
    out_of_service: bool
    silenced: bool
    latched: bool
    severity: int
    message: str

    @property
    def retain(self) -> bool:
        """Part 9 Retain: still of interest to a client (active or unacknowledged)."""
        return self.active or not self.acked


def view_of(alarm: AlarmInfo) -> ConditionView:
    """How one alarm of the list shows as a condition."""
    return ConditionView(
        active=alarm.state in (AlarmState.UNACK_ACTIVE, AlarmState.ACK_ACTIVE),
        acked=alarm.state in (AlarmState.ACK_ACTIVE, AlarmState.NORMAL),
        suppressed=alarm.suppressed,
        shelved=alarm.shelved,
        out_of_service=alarm.out_of_service,
        silenced=alarm.silenced,
        latched=alarm.latched,
        severity=SEVERITY[alarm.priority],
        message=alarm.text,
    )


def returned_to_normal(last: ConditionView) -> ConditionView:
    """A key gone from the list: inactive, acknowledged, no overlay; severity and text kept."""
    return replace(
        last,
        active=False,
        acked=True,
        suppressed=False,
        shelved=False,
        out_of_service=False,
        silenced=False,
        latched=False,
    )


def changed_views(
    before: dict[str, ConditionView], alarms: list[AlarmInfo]
) -> dict[str, ConditionView]:
    """The conditions one reading of the list changes (list order, then the keys gone)."""
    after = {alarm.key: view_of(alarm) for alarm in alarms}
    for key in sorted(before.keys() - after.keys()):
        after[key] = returned_to_normal(before[key])
    return {key: view for key, view in after.items() if before.get(key) != view}


# -- the manager ----------------------------------------------------------------------------


@dataclass(slots=True)
class _Condition:
    """One alarm key's condition node, its event and what an Acknowledge may name."""

    key: str
    node_id: ua.NodeId
    generator: EventGenerator
    view: ConditionView | None = None
    event_ids: deque[bytes] = field(default_factory=lambda: deque(maxlen=EVENT_IDS_KEPT))
    # Carried by the next event (the acknowledgement): the comment and who gave it.
    comment: str = ""
    client_user: str = ""


def _state_text(value: bool, true: str, false: str) -> ua.LocalizedText:
    return ua.LocalizedText(true if value else false)


class ConditionManager:
    """Keeps one condition per alarm key in step with the alarm service; binds Acknowledge."""

    def __init__(
        self,
        server: Server,
        cell: Node,
        vendor_ns: int,
        cell_name: str,
        alarms: AlarmsPort,
        clock: Clock,
    ) -> None:
        self._server = server
        self._cell = cell
        self._ns = vendor_ns
        self._cell_name = cell_name
        self._alarms = alarms
        self._clock = clock
        self._conditions: dict[str, _Condition] = {}
        self._by_node: dict[ua.NodeId, _Condition] = {}
        self._views: dict[str, ConditionView] = {}
        self._lock = asyncio.Lock()
        self._wake = asyncio.Event()
        self._late: set[asyncio.Task[Any]] = set()

    def condition_id(self, key: str) -> ua.NodeId:
        """The stable ConditionId of an alarm key."""
        return ua.NodeId(f"{self._cell_name}.Alarms.{key}", self._ns)

    async def start(self) -> None:
        """Declare the events on the Server object and bind the type's Acknowledge."""
        # Adds Server GeneratesEvent OffNormalAlarmType once and makes Server an event notifier.
        await self._server.get_event_generator(CONDITION_TYPE, self._server.nodes.server)
        self._server.link_method(self._server.get_node(ACKNOWLEDGE_METHOD), self.acknowledge)

    def stop(self) -> None:
        """Cancel the acknowledgements still waiting in the background."""
        for task in list(self._late):
            task.cancel()

    # -- following the alarm list -----------------------------------------------------------

    async def follow(self) -> None:
        """Poll the alarm list for the service's life; show each change."""
        failing = False
        while True:
            self._wake.clear()
            try:
                alarms = await within(self._clock, POLL_TIMEOUT_S, self._alarms.active())
            except (CapabilityError, TimeoutError) as err:
                if not failing:
                    log.warning(
                        "cannot read the alarm list (conditions kept as they are): %s",
                        err or "no answer in time",
                    )
                    failing = True
            else:
                if failing:
                    log.info("the alarm list is readable again")
                    failing = False
                try:
                    await self.show(alarms)
                except Exception:
                    log.exception("showing the alarm list as conditions failed")
            await first_of(self._clock.sleep(POLL_PERIOD_S), self._wake.wait())

    async def show(self, alarms: list[AlarmInfo]) -> None:
        """Bring the conditions up to date with one reading of the alarm list."""
        async with self._lock:
            for key, view in changed_views(self._views, alarms).items():
                condition = self._conditions.get(key) or await self._make(key)
                await self._emit(condition, view)
                self._views[key] = view

    async def _make(self, key: str) -> _Condition:
        node_id = self.condition_id(key)
        type_node = self._server.get_node(CONDITION_TYPE)
        nodes = await instantiate(
            self._cell,
            type_node,
            nodeid=node_id,
            bname=ua.QualifiedName(key, self._ns),
            dname=ua.LocalizedText(key),
            idx=self._ns,
            instantiate_optional=False,
        )
        node = nodes[0]
        # Out of the browse tree, referenced as the cell's condition (module docstring).
        await self._cell.delete_reference(node, ua.ObjectIds.HasComponent)
        await self._cell.add_reference(node, ua.ObjectIds.HasCondition)
        with contextlib.suppress(ua.UaError):
            own = await node.get_child("0:Acknowledge")
            self._server.link_method(own, self.acknowledge)
        generator = EventGenerator(self._server.iserver.isession)
        await generator.init(CONDITION_TYPE, self._server.nodes.server, add_generates_event=False)
        class_id, class_name = _CLASSES.get(key.split(".", 1)[0], _PROCESS_CLASS)
        event = generator.event
        event.NodeId = node_id
        event.SourceNode = self._cell.nodeid
        event.SourceName = key
        event.ConditionName = key
        event.ConditionClassId = ua.NodeId(class_id)
        event.ConditionClassName = ua.LocalizedText(class_name)
        event.BranchId = ua.NodeId()
        event.EnabledState = ua.LocalizedText("Enabled")
        setattr(event, "EnabledState/Id", True)
        event.Quality = ua.StatusCode()
        await self._write(
            node_id,
            {
                "ConditionName": ua.Variant(key, ua.VariantType.String),
                "ConditionClassId": ua.Variant(ua.NodeId(class_id), ua.VariantType.NodeId),
                "ConditionClassName": ua.Variant(
                    ua.LocalizedText(class_name), ua.VariantType.LocalizedText
                ),
                "SourceNode": ua.Variant(self._cell.nodeid, ua.VariantType.NodeId),
                "SourceName": ua.Variant(key, ua.VariantType.String),
                "EnabledState": ua.Variant(
                    ua.LocalizedText("Enabled"), ua.VariantType.LocalizedText
                ),
                "EnabledState.Id": ua.Variant(True, ua.VariantType.Boolean),
            },
        )
        condition = _Condition(key, node_id, generator)
        self._conditions[key] = condition
        self._by_node[node_id] = condition
        log.info("alarm condition %s made", key, extra={"condition": node_id.to_string()})
        return condition

    async def _emit(self, condition: _Condition, view: ConditionView) -> None:
        event = condition.generator.event
        last = condition.view
        if view.active and not view.acked and (last is None or last.acked or not last.active):
            condition.event_ids.clear()  # a new activation: older EventIds name another one
        event.LastSeverity = last.severity if last is not None else view.severity
        event.Severity = view.severity
        event.Retain = view.retain
        event.ActiveState = _state_text(view.active, "Active", "Inactive")
        setattr(event, "ActiveState/Id", view.active)
        event.AckedState = _state_text(view.acked, "Acknowledged", "Unacknowledged")
        setattr(event, "AckedState/Id", view.acked)
        event.SuppressedOrShelved = view.suppressed or view.shelved or view.out_of_service
        overlays = (
            ("SuppressedState", view.suppressed, "Suppressed", "Unsuppressed"),
            ("OutOfServiceState", view.out_of_service, "Out of Service", "In Service"),
            ("SilenceState", view.silenced, "Silenced", "Not Silenced"),
            ("LatchedState", view.latched, "Latched", "Unlatched"),
        )
        for name, value, true, false in overlays:
            setattr(event, name, _state_text(value, true, false))
            setattr(event, f"{name}/Id", value)
        event.Comment = ua.LocalizedText(condition.comment)
        event.ClientUserId = condition.client_user
        condition.comment, condition.client_user = "", ""
        at = datetime.datetime.fromtimestamp(self._clock.wall_ns() / 1e9, datetime.UTC)
        await condition.generator.trigger(time_attr=at, message=view.message)
        event_id = bytes(event.EventId.Value)
        condition.event_ids.append(event_id)
        condition.view = view
        await self._write(
            condition.node_id,
            {
                "EventId": ua.Variant(event_id, ua.VariantType.ByteString),
                "Time": ua.Variant(at, ua.VariantType.DateTime),
                "Message": ua.Variant(event.Message, ua.VariantType.LocalizedText),
                "Severity": ua.Variant(view.severity, ua.VariantType.UInt16),
                "LastSeverity": ua.Variant(event.LastSeverity, ua.VariantType.UInt16),
                "Retain": ua.Variant(view.retain, ua.VariantType.Boolean),
                "ActiveState": ua.Variant(event.ActiveState, ua.VariantType.LocalizedText),
                "ActiveState.Id": ua.Variant(view.active, ua.VariantType.Boolean),
                "AckedState": ua.Variant(event.AckedState, ua.VariantType.LocalizedText),
                "AckedState.Id": ua.Variant(view.acked, ua.VariantType.Boolean),
                "SuppressedOrShelved": ua.Variant(
                    event.SuppressedOrShelved, ua.VariantType.Boolean
                ),
                "Comment": ua.Variant(event.Comment, ua.VariantType.LocalizedText),
                "ClientUserId": ua.Variant(event.ClientUserId, ua.VariantType.String),
            },
        )
        log.info(
            "alarm condition %s: %s, %s%s",
            condition.key,
            event.ActiveState.Text,
            event.AckedState.Text,
            ", retained" if view.retain else "",
            extra={"condition": condition.key, "severity": view.severity},
        )

    async def _write(self, node_id: ua.NodeId, values: dict[str, ua.Variant]) -> None:
        """Write the instance's variables (children `<ConditionId>.<Name>`) to match."""
        prefix = str(node_id.Identifier)
        for name, value in values.items():
            child = ua.NodeId(f"{prefix}.{name}", node_id.NamespaceIndex)
            await self._server.write_attribute_value(child, ua.DataValue(value))

    # -- Acknowledge ------------------------------------------------------------------------

    async def acknowledge(self, parent: ua.NodeId, *inputs: ua.Variant) -> Any:
        """AcknowledgeableConditionType.Acknowledge(EventId, Comment), relayed when allowed."""
        condition = self._by_node.get(parent)
        if condition is None:
            return ua.StatusCode(ua.StatusCodes.BadNodeIdInvalid)
        user = current_user()
        if user is None or not may_acknowledge(user):
            return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)
        wrong = _check_ack_arguments(inputs)
        if wrong is not None:
            return wrong
        event_id, comment = inputs[0].Value, inputs[1].Value
        if event_id is None or bytes(event_id) not in condition.event_ids:
            return ua.StatusCode(ua.StatusCodes.BadEventIdUnknown)
        if condition.view is None or condition.view.acked:
            return ua.StatusCode(ua.StatusCodes.BadConditionBranchAlreadyAcked)
        if not user.identity_token:
            log.warning(
                "Acknowledge of %s by %s: no identity session to relay", condition.key, user.name
            )
            return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)
        text = str(getattr(comment, "Text", "") or "") if comment is not None else ""
        actor = Actor(
            service=SERVICE,
            person=user.name,
            terminal=(user.terminal or "opcua")[:128],
            session=user.identity_token,
        )
        what = f"Acknowledge {condition.key} by {user.name}"
        try:
            result = await self._bounded(
                what,
                self._alarms.act(
                    condition.key, AlarmAction.ACK, actor, user.roles, text, 0, user.identity_token
                ),
            )
        except TimeoutError:
            return ua.StatusCode(ua.StatusCodes.BadTimeout)
        except CapabilityError as err:
            log.warning("%s: the alarm service is unavailable: %s", what, err)
            return ua.StatusCode(ua.StatusCodes.BadCommunicationError)
        if not result.done:
            refusal = result.refusal or ActionRefusal.UNAVAILABLE
            log.info("%s refused: %s", what, result.reason, extra={"refusal": refusal.value})
            return ua.StatusCode(_REFUSALS.get(refusal, ua.StatusCodes.BadInvalidState))
        log.info("%s: done", what)
        condition.comment, condition.client_user = text, user.name
        self._wake.set()  # show the acknowledged state now
        return []

    async def _bounded(self, what: str, call: Coroutine[Any, Any, T]) -> T:
        """`call`'s answer within ACK_TIMEOUT_S, or TimeoutError with the call going on in the
        background (up to LATE_ACK_S, its outcome logged)."""
        task = asyncio.ensure_future(call)
        await first_of(self._clock.sleep(ACK_TIMEOUT_S), asyncio.shield(task))
        if task.done():
            return task.result()
        log.warning(
            "%s: no answer within %.0f ms; BadTimeout, still waiting", what, ACK_TIMEOUT_S * 1e3
        )
        watcher = asyncio.ensure_future(self._late_answer(what, task))
        self._late.add(watcher)
        watcher.add_done_callback(self._late.discard)
        raise TimeoutError(what)

    async def _late_answer(self, what: str, task: asyncio.Future[Any]) -> None:
        try:
            result = await within(self._clock, LATE_ACK_S, task)
        except TimeoutError:
            log.warning("%s: given up after %.0f s", what, LATE_ACK_S)
        except Exception as err:
            log.warning("%s: failed late: %s", what, err)
        else:
            log.info("%s: answered late: %s", what, result)
            self._wake.set()


def _check_ack_arguments(inputs: tuple[ua.Variant, ...]) -> ua.CallMethodResult | None:
    """The Call service's answer to wrong Acknowledge arguments, or None when they fit."""
    if len(inputs) < 2:
        return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadArgumentsMissing))
    if len(inputs) > 2:
        return ua.CallMethodResult(StatusCode=ua.StatusCode(ua.StatusCodes.BadTooManyArguments))
    wanted = (ua.VariantType.ByteString, ua.VariantType.LocalizedText)
    results = [
        ua.StatusCode()
        if v.VariantType == want and not isinstance(v.Value, list)
        else ua.StatusCode(ua.StatusCodes.BadTypeMismatch)
        for v, want in zip(inputs, wanted, strict=True)
    ]
    if all(r.is_good() for r in results):
        return None
    return ua.CallMethodResult(
        StatusCode=ua.StatusCode(ua.StatusCodes.BadInvalidArgument), InputArgumentResults=results
    )
