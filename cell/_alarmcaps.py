"""Typed facades over the alarm capabilities (`alarms.capnp`): both sides, frozen values only.

Servers adapt plain Python handlers (the alarm service, or a test's fake) to AlarmView and
AlarmActions; clients wrap a capability and return the value types of `cell._alarmtypes`.
A refused action travels as a value; an exception here means the service failed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._alarmtypes import (
    ActionRefusal,
    ActionResult,
    AlarmAction,
    AlarmInfo,
    AlarmKpis,
    AlarmPriority,
    AlarmState,
    JournalEntry,
    JournalQuery,
)
from cell._approvaltypes import Role, Session
from cell._binding import HolderBinding, Recorder, minter_server
from cell._caps import FeedSubscription, SubscriptionServer, TaskSpawner, push_feed
from cell._errors import rpc_call
from cell._feed import Feed
from cell._types import Actor

ActiveAlarms = tuple[AlarmInfo, ...]


def _camel(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(part.capitalize() for part in rest)


_PRIORITY_TO_WIRE = {p: p.value for p in AlarmPriority}
_STATE_TO_WIRE = {s: _camel(s.value) for s in AlarmState}
_ACTION_TO_WIRE = {a: _camel(a.value) for a in AlarmAction}
_REFUSAL_TO_WIRE = {r: _camel(r.value) for r in ActionRefusal}
_PRIORITY_FROM_WIRE = {w: p for p, w in _PRIORITY_TO_WIRE.items()}
_STATE_FROM_WIRE = {w: s for s, w in _STATE_TO_WIRE.items()}
_ACTION_FROM_WIRE = {w: a for a, w in _ACTION_TO_WIRE.items()}
_REFUSAL_FROM_WIRE = {w: r for r, w in _REFUSAL_TO_WIRE.items()}
_ROLES_BY_NAME = {role.value: role for role in Role}


def alarm_to_wire(alarm: AlarmInfo, msg: Any) -> None:
    """Fill an Alarm struct in place."""
    msg.key = alarm.key
    msg.text = alarm.text
    msg.priority = _PRIORITY_TO_WIRE[alarm.priority]
    msg.state = _STATE_TO_WIRE[alarm.state]
    msg.latched = alarm.latched
    msg.shelved = alarm.shelved
    msg.suppressed = alarm.suppressed
    msg.outOfService = alarm.out_of_service
    msg.firstOut = alarm.first_out
    msg.chattering = alarm.chattering
    msg.silenced = alarm.silenced
    msg.sinceNs = alarm.since_ns
    msg.action = alarm.action
    msg.shelvedUntilNs = alarm.shelved_until_ns


def alarm_from_wire(msg: Any) -> AlarmInfo:
    """Read an Alarm struct."""
    return AlarmInfo(
        key=str(msg.key),
        text=str(msg.text),
        priority=_PRIORITY_FROM_WIRE[str(msg.priority)],
        state=_STATE_FROM_WIRE[str(msg.state)],
        latched=bool(msg.latched),
        shelved=bool(msg.shelved),
        suppressed=bool(msg.suppressed),
        out_of_service=bool(msg.outOfService),
        first_out=bool(msg.firstOut),
        chattering=bool(msg.chattering),
        silenced=bool(msg.silenced),
        since_ns=int(msg.sinceNs),
        action=str(msg.action),
        shelved_until_ns=int(msg.shelvedUntilNs),
    )


def entry_to_wire(entry: JournalEntry, msg: Any) -> None:
    """Fill a JournalEntry struct in place."""
    msg.atNs = entry.at_ns
    msg.key = entry.key
    msg.priority = _PRIORITY_TO_WIRE[entry.priority]
    msg.state = _STATE_TO_WIRE[entry.state]
    msg.event = entry.event
    msg.value = entry.value
    msg.person = entry.person
    msg.comment = entry.comment


def entry_from_wire(msg: Any) -> JournalEntry:
    """Read a JournalEntry struct."""
    return JournalEntry(
        at_ns=int(msg.atNs),
        key=str(msg.key),
        priority=_PRIORITY_FROM_WIRE[str(msg.priority)],
        state=_STATE_FROM_WIRE[str(msg.state)],
        event=str(msg.event),
        value=str(msg.value),
        person=str(msg.person),
        comment=str(msg.comment),
    )


def query_to_wire(query: JournalQuery, msg: Any) -> None:
    """Fill a JournalQuery struct in place."""
    msg.fromNs = query.from_ns
    msg.toNs = query.to_ns
    msg.key = query.key
    msg.priority = query.priority.value if query.priority is not None else ""
    msg.state = query.state.value if query.state is not None else ""
    msg.limit = max(0, min(query.limit, 0xFFFFFFFF))


def query_from_wire(msg: Any) -> JournalQuery:
    """Read a JournalQuery struct; an unknown priority or state name is refused."""
    priority, state = str(msg.priority), str(msg.state)
    return JournalQuery(
        from_ns=int(msg.fromNs),
        to_ns=int(msg.toNs),
        key=str(msg.key),
        priority=AlarmPriority(priority) if priority else None,
        state=AlarmState(state) if state else None,
        limit=int(msg.limit),
    )


def kpis_to_wire(kpis: AlarmKpis, msg: Any) -> None:
    """Fill a Kpis struct in place."""
    msg.alarmsPer10Min = kpis.alarms_per_10min
    msg.floodTimePct = kpis.flood_time_pct
    msg.chattering = kpis.chattering
    msg.stale = kpis.stale
    msg.ackLatencyMedianS = kpis.ack_latency_median_s
    msg.ackLatencyP95S = kpis.ack_latency_p95_s
    msg.activations = kpis.activations
    msg.windowS = kpis.window_s
    msg.floodTimeS = kpis.flood_time_s
    msg.acks = kpis.acks
    for name, pairs in (
        ("topTen", kpis.top_ten),
        ("priorityDistribution", kpis.priority_distribution),
    ):
        out = msg.init(name, len(pairs))
        for slot, (key, count) in zip(out, pairs, strict=True):
            slot.key = key
            slot.count = count


def kpis_from_wire(msg: Any) -> AlarmKpis:
    """Read a Kpis struct."""
    return AlarmKpis(
        window_s=float(msg.windowS),
        activations=int(msg.activations),
        alarms_per_10min=float(msg.alarmsPer10Min),
        flood_time_s=float(msg.floodTimeS),
        flood_time_pct=float(msg.floodTimePct),
        chattering=int(msg.chattering),
        stale=int(msg.stale),
        acks=int(msg.acks),
        ack_latency_median_s=float(msg.ackLatencyMedianS),
        ack_latency_p95_s=float(msg.ackLatencyP95S),
        top_ten=tuple((str(kc.key), int(kc.count)) for kc in msg.topTen),
        priority_distribution=tuple(
            (str(kc.key), int(kc.count)) for kc in msg.priorityDistribution
        ),
    )


def _alarms_to_wire(alarms: Sequence[AlarmInfo], results: Any, field: str) -> None:
    out = results.init(field, len(alarms))
    for slot, alarm in zip(out, alarms, strict=True):
        alarm_to_wire(alarm, slot)


# ----------------------------------------------------------------------------- server side


class AlarmViewHandler(Protocol):
    """What an AlarmView server delegates to (the alarm service)."""

    async def journal(self, query: JournalQuery) -> list[JournalEntry]:
        """Stored transitions matching the query."""
        ...

    async def kpis(self, from_ns: int, to_ns: int) -> AlarmKpis:
        """The KPIs over a window; zeros mean the last 24 h."""
        ...


class AlarmActionsHandler(Protocol):
    """What an AlarmActions server delegates to (the alarm service)."""

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
    ) -> ActionResult:
        """Check the role and take the action, or say why not."""
        ...


class AlarmViewServer(schema.alarms.AlarmView.Server):  # type: ignore[misc]
    """Serves the alarm list feed and a handler as the read-only AlarmView capability."""

    def __init__(
        self, alarms: Feed[ActiveAlarms], handler: AlarmViewHandler, tasks: TaskSpawner
    ) -> None:
        self._alarms = alarms
        self._handler = handler
        self._tasks = tasks

    async def active(self, _context: Any, **_: Any) -> None:
        """The alarm list now."""
        _alarms_to_wire(self._alarms.latest, _context.results, "alarms")

    async def journal(self, query: Any, _context: Any, **_: Any) -> None:
        """Search the journal."""
        entries = await self._handler.journal(query_from_wire(query))
        out = _context.results.init("entries", len(entries))
        for slot, entry in zip(out, entries, strict=True):
            entry_to_wire(entry, slot)

    async def kpis(self, fromNs: int, toNs: int, _context: Any, **_: Any) -> None:
        """The KPIs over a window."""
        kpis_to_wire(
            await self._handler.kpis(int(fromNs), int(toNs)), _context.results.init("kpis")
        )

    async def subscribe(self, sink: Any, _context: Any, **_: Any) -> None:
        """Push the alarm list after every change until cancelled."""

        async def push(alarms: ActiveAlarms) -> None:
            request = sink.push_request()
            _alarms_to_wire(alarms, request, "alarms")
            await request.send()

        task = self._tasks.create_task(push_feed(self._alarms, push))
        _context.results.subscription = SubscriptionServer(task)


SessionVerifier = Callable[[str], Awaitable[Session | None]]
"""Looks a console session token up with the identity service: the session, or None."""


class AlarmActionsServer(schema.alarms.AlarmActions.Server):  # type: ignore[misc]
    """Serves a handler as the AlarmActions capability of one holder (`binding`)."""

    def __init__(
        self,
        handler: AlarmActionsHandler,
        binding: HolderBinding,
        sessions: SessionVerifier | None = None,
    ) -> None:
        self._handler = handler
        self._binding = binding
        self._sessions = sessions

    async def act(
        self,
        key: str,
        action: Any,
        actor: Any,
        comment: str,
        durationS: int,
        roles: Any,
        sessionToken: str,
        _context: Any,
        **_: Any,
    ) -> None:
        """Take one action on behalf of the actor."""
        bound = await self._binding.bind(wire.actor_from_wire(actor), "act")
        if isinstance(bound, str):
            _context.results.done = False
            _context.results.reason = bound
            _context.results.refusal = _REFUSAL_TO_WIRE[ActionRefusal.FORGED]
            return
        person = bound
        # A role name this side does not know is dropped, never widened.
        known = frozenset(_ROLES_BY_NAME[str(r)] for r in roles if str(r) in _ROLES_BY_NAME)
        if self._sessions is not None:
            # Who acts and with which roles comes from the identity service, not the relay.
            session = await self._sessions(str(sessionToken))
            if session is None:
                result = ActionResult.refused(
                    ActionRefusal.ROLE, "no valid console session came with this action"
                )
                _context.results.done = False
                _context.results.reason = result.reason
                _context.results.refusal = _REFUSAL_TO_WIRE[ActionRefusal.ROLE]
                return
            person = dataclasses.replace(person, person=session.username)
            known = frozenset(session.roles)
        result = await self._handler.act(
            str(key),
            _ACTION_FROM_WIRE[str(action)],
            person,
            known,
            str(comment),
            int(durationS),
        )
        _context.results.done = result.done
        _context.results.reason = result.reason
        _context.results.refusal = _REFUSAL_TO_WIRE[result.refusal] if result.refusal else ""


def alarm_actions_minter(
    handler: AlarmActionsHandler, record: Recorder, sessions: SessionVerifier | None = None
) -> Any:
    """The AlarmActionsMinter the alarm service exports: one AlarmActions bound to each holder."""
    return minter_server(
        schema.alarms.AlarmActionsMinter,
        lambda holder: AlarmActionsServer(
            handler, HolderBinding("alarmActions", holder, record), sessions
        ),
    )


# ----------------------------------------------------------------------------- client side


class SupervisorEventsHandler(Protocol):
    """What a SupervisorEvents server delegates to (the alarm service)."""

    async def set_events(self, events: frozenset[str]) -> None:
        """The supervisor events in force now."""
        ...


class SupervisorEventsServer(schema.alarms.SupervisorEvents.Server):  # type: ignore[misc]
    """Serves the launcher's feed of supervisor events."""

    def __init__(self, handler: SupervisorEventsHandler) -> None:
        self._handler = handler

    async def set(self, events: Any, **_: Any) -> None:
        """Replace the events in force."""
        await self._handler.set_events(frozenset(str(e) for e in events))


class SupervisorEventsClient:
    """The launcher's side: tells the alarm service which supervisor events are in force."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def set(self, events: frozenset[str]) -> None:
        """Send the whole set in force now."""
        await self._cap.set(sorted(events))


class _AlarmSink(schema.alarms.AlarmSink.Server):  # type: ignore[misc]
    def __init__(self, feed: Feed[ActiveAlarms]) -> None:
        self._feed = feed

    async def push(self, alarms: Any, **_: Any) -> None:
        await self._feed.publish(tuple(alarm_from_wire(a) for a in alarms))


class AlarmViewClient:
    """The read-only alarm view, as the console and the MES gateway see it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def active(self) -> list[AlarmInfo]:
        """The alarm list: highest priority first, then oldest."""
        response = await self._cap.active()
        return [alarm_from_wire(a) for a in response.alarms]

    @rpc_call
    async def journal(self, query: JournalQuery) -> list[JournalEntry]:
        """Search the journal, oldest first."""
        call = self._cap.journal_request()
        query_to_wire(query, call.query)
        response = await call.send()
        return [entry_from_wire(e) for e in response.entries]

    @rpc_call
    async def kpis(self, from_ns: int = 0, to_ns: int = 0) -> AlarmKpis:
        """The KPIs over [from_ns, to_ns]; zeros mean the last 24 h."""
        response = await self._cap.kpis(from_ns, to_ns)
        return kpis_from_wire(response.kpis)

    @rpc_call
    async def mirror_into(self, feed: Feed[ActiveAlarms]) -> FeedSubscription:
        """Subscribe and publish every pushed alarm list into `feed`."""
        sink = _AlarmSink(feed)
        response = await self._cap.subscribe(sink)
        return FeedSubscription(response.subscription, sink)


class AlarmActionsClient:
    """Alarm actions on behalf of a verified person, as the console takes them."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str = "",
        duration_s: int = 0,
        session_token: str = "",
    ) -> ActionResult:
        """Ask for one action; the alarm service checks the session and role again."""
        call = self._cap.act_request()
        call.key = key
        call.action = _ACTION_TO_WIRE[action]
        wire.actor_to_wire(actor, call.actor)
        call.comment = comment
        call.durationS = max(0, min(duration_s, 0xFFFFFFFF))
        call.roles = sorted(role.value for role in roles)
        call.sessionToken = session_token
        response = await call.send()
        refusal = str(response.refusal)
        return ActionResult(
            done=bool(response.done),
            reason=str(response.reason),
            refusal=_REFUSAL_FROM_WIRE.get(refusal, ActionRefusal.UNAVAILABLE) if refusal else None,
        )
