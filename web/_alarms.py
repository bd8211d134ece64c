"""`/api/alarms`: the alarm list, the journal (JSON and CSV), the KPIs, and alarm actions.

The role table lets the call through; the alarm service checks the person's role again and
records the action with the person and the comment. The web only relays and reports.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from cell._alarmtypes import (
    ActionRefusal,
    AlarmAction,
    AlarmInfo,
    AlarmKpis,
    AlarmPriority,
    AlarmState,
    JournalEntry,
    JournalQuery,
    journal_csv,
)
from cell._errors import ServiceUnavailable
from web._auth import CallerDep
from web._console import Console, ConsoleDep
from web._errors import (
    COMMON_RESPONSES,
    ApiError,
    FieldErrorOut,
    Responses,
    answer,
    checked_ns,
)
from web._models import wall_time
from web._ports import AlarmsPort
from web._seatroutes import SeatDep

router = APIRouter(prefix="/api/alarms", tags=["alarms"], responses=COMMON_RESPONSES)

# Far above a shift's worth of transitions; a larger export is a job for `cell` on the host.
JOURNAL_LIMIT_MAX = 10_000


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class AlarmOut(_Response):
    """One alarm point as the operator sees it."""

    key: str
    text: str
    priority: AlarmPriority
    state: AlarmState
    latched: bool = Field(description="Latched and waiting for a reset.")
    shelved: bool
    suppressed: bool = Field(description="Suppressed by design in the current cell mode.")
    out_of_service: bool
    first_out: bool = Field(description="The first alarm of its trip cascade.")
    chattering: bool
    silenced: bool
    since: datetime | None
    shelved_until: datetime | None = Field(description="When a timed shelve ends.")
    action: str = Field(description="What the operator should do.")


class JournalEntryOut(_Response):
    """One transition of one alarm point."""

    at: datetime | None
    key: str
    priority: AlarmPriority
    state: AlarmState
    event: str
    value: str
    person: str
    comment: str


class KeyCountOut(_Response):
    """How often one alarm (or one priority) went active."""

    key: str
    count: int


class KpisOut(_Response):
    """Alarm-system performance over a window (EEMUA 191 / ISA-18.2)."""

    window_s: float
    activations: int
    alarms_per_10min: float
    flood_time_s: float
    flood_time_pct: float
    chattering: int
    stale: int
    acks: int
    ack_latency_median_s: float
    ack_latency_p95_s: float
    top_ten: list[KeyCountOut]
    priority_distribution: list[KeyCountOut]


class ActionIn(BaseModel):
    """An alarm action: an optional comment (required to shelve) and, to shelve, a duration."""

    # Fields the API does not know are ignored, never honoured: the person is the session's.
    model_config = ConfigDict(frozen=True, extra="ignore", strict=True)

    comment: Annotated[str, StringConstraints(strip_whitespace=True, max_length=2000)] = ""
    duration_s: Annotated[int, Field(ge=0, le=7 * 24 * 3600)] = Field(
        default=0, description="Shelve only: seconds (0 = one-shot, until it returns to normal)."
    )


class ActionDoneOut(_Response):
    """The action was taken; the alarm as it stands now, or null when it left the list."""

    key: str
    action: AlarmAction
    alarm: AlarmOut | None


def alarm_out(alarm: AlarmInfo) -> AlarmOut:
    """The API view of an alarm."""
    return AlarmOut(
        key=alarm.key,
        text=alarm.text,
        priority=alarm.priority,
        state=alarm.state,
        latched=alarm.latched,
        shelved=alarm.shelved,
        suppressed=alarm.suppressed,
        out_of_service=alarm.out_of_service,
        first_out=alarm.first_out,
        chattering=alarm.chattering,
        silenced=alarm.silenced,
        since=wall_time(alarm.since_ns),
        shelved_until=wall_time(alarm.shelved_until_ns),
        action=alarm.action,
    )


def _entry_out(entry: JournalEntry) -> JournalEntryOut:
    return JournalEntryOut(
        at=wall_time(entry.at_ns),
        key=entry.key,
        priority=entry.priority,
        state=entry.state,
        event=entry.event,
        value=entry.value,
        person=entry.person,
        comment=entry.comment,
    )


def _kpis_out(k: AlarmKpis) -> KpisOut:
    return KpisOut(
        window_s=k.window_s,
        activations=k.activations,
        alarms_per_10min=k.alarms_per_10min,
        flood_time_s=k.flood_time_s,
        flood_time_pct=k.flood_time_pct,
        chattering=k.chattering,
        stale=k.stale,
        acks=k.acks,
        ack_latency_median_s=k.ack_latency_median_s,
        ack_latency_p95_s=k.ack_latency_p95_s,
        top_ten=[KeyCountOut(key=key, count=n) for key, n in k.top_ten],
        priority_distribution=[KeyCountOut(key=key, count=n) for key, n in k.priority_distribution],
    )


def _alarms(console: Console) -> AlarmsPort:
    if console.alarms is None:
        raise ServiceUnavailable("this console was started without the alarm service")
    return console.alarms


def _ns(field: str, at: datetime | None) -> int:
    if at is None:
        return 0
    try:
        ns = int(at.timestamp() * 1e9)
    except (OverflowError, OSError, ValueError):
        ns = 2**63
    return checked_ns(field, ns)


FromQ = Annotated[datetime | None, Query(alias="from", description="ISO 8601; default: any.")]
ToQ = Annotated[datetime | None, Query(alias="to", description="ISO 8601; default: now.")]


def _query(
    from_: datetime | None,
    to: datetime | None,
    key: str,
    priority: AlarmPriority | None,
    state: AlarmState | None,
    limit: int,
) -> JournalQuery:
    return JournalQuery(
        from_ns=_ns("from", from_),
        to_ns=_ns("to", to),
        key=key,
        priority=priority,
        state=state,
        limit=limit,
    )


@router.get("", response_model=list[AlarmOut])
async def list_alarms(console: ConsoleDep) -> list[AlarmOut]:
    """The alarm list: highest priority first, then oldest."""
    return [alarm_out(alarm) for alarm in await _alarms(console).active()]


@router.get("/journal", response_model=list[JournalEntryOut])
async def search_journal(
    console: ConsoleDep,
    from_: FromQ = None,
    to: ToQ = None,
    key: Annotated[str, Query(max_length=200)] = "",
    priority: AlarmPriority | None = None,
    state: AlarmState | None = None,
    limit: Annotated[int, Query(ge=1, le=JOURNAL_LIMIT_MAX)] = 1000,
) -> list[JournalEntryOut]:
    """Journal search: the newest `limit` matching transitions, oldest first."""
    entries = await _alarms(console).journal(_query(from_, to, key, priority, state, limit))
    return [_entry_out(entry) for entry in entries]


@router.get(
    "/journal.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}, "description": "The journal as CSV."}},
)
async def export_journal(
    console: ConsoleDep,
    from_: FromQ = None,
    to: ToQ = None,
    key: Annotated[str, Query(max_length=200)] = "",
    priority: AlarmPriority | None = None,
    state: AlarmState | None = None,
    limit: Annotated[int, Query(ge=1, le=JOURNAL_LIMIT_MAX)] = JOURNAL_LIMIT_MAX,
) -> Response:
    """The same search as CSV, for auditors and spreadsheets."""
    entries = await _alarms(console).journal(_query(from_, to, key, priority, state, limit))
    return Response(
        journal_csv(entries),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": 'attachment; filename="alarm-journal.csv"'},
    )


@router.get("/kpis", response_model=KpisOut)
async def read_kpis(console: ConsoleDep, from_: FromQ = None, to: ToQ = None) -> KpisOut:
    """Alarm KPIs over a window (default: the last 24 h)."""
    return _kpis_out(await _alarms(console).kpis(_ns("from", from_), _ns("to", to)))


_ACTION_RESPONSES: Responses = {
    403: answer("Your role may not take this action (checked here and by the alarm service)."),
    404: answer("No alarm with that key."),
    409: answer("The alarm's state does not allow it (e.g. reset while the cause is present)."),
    422: answer("A reason is required, or the shelve is longer than allowed.", FieldErrorOut),
}
_REFUSAL_STATUS = {
    ActionRefusal.ROLE: 403,
    ActionRefusal.UNKNOWN_ALARM: 404,
    ActionRefusal.REASON_REQUIRED: 422,
    ActionRefusal.DURATION_TOO_LONG: 422,
    ActionRefusal.UNAVAILABLE: 503,
}


async def _act(
    console: Console, caller: CallerDep, key: str, action: AlarmAction, body: ActionIn | None
) -> ActionDoneOut:
    body = body or ActionIn()
    port = _alarms(console)
    result = await port.act(
        key,
        action,
        caller.actor,
        caller.session.roles,
        body.comment,
        body.duration_s,
        session_token=caller.session.token,
    )
    if not result.done:
        refusal = result.refusal or ActionRefusal.UNAVAILABLE
        status = _REFUSAL_STATUS.get(refusal, 409)
        extra: dict[str, str | None] = {"refusal": refusal.value}
        if status == 422:
            field = "duration_s" if refusal is ActionRefusal.DURATION_TOO_LONG else "comment"
            extra["field"] = field
        raise ApiError(status, result.reason or "refused", extra=extra)
    alarm = next((a for a in await port.active() if a.key == key), None)
    return ActionDoneOut(key=key, action=action, alarm=alarm_out(alarm) if alarm else None)


# Resets lead back towards motion: they need the control seat (see web._seat).
_NEEDS_SEAT = frozenset({AlarmAction.RESET})


def _action_route(action: AlarmAction, path: str, summary: str) -> None:
    async def take(
        key: str, caller: CallerDep, console: ConsoleDep, body: ActionIn | None = None
    ) -> ActionDoneOut:
        return await _act(console, caller, key, action, body)

    take.__doc__ = summary
    router.post(
        f"/{{key}}/{path}",
        response_model=ActionDoneOut,
        responses=_ACTION_RESPONSES,
        name=f"alarm_{action.value}",
        dependencies=[SeatDep] if action in _NEEDS_SEAT else [],
    )(take)


_action_route(AlarmAction.ACK, "ack", "Acknowledge: you have seen it (also silences it).")
_action_route(AlarmAction.SILENCE, "silence", "Silence the horn for it, without acknowledging.")
_action_route(AlarmAction.RESET, "reset", "Reset a latched alarm once its cause is gone.")
_action_route(AlarmAction.SHELVE, "shelve", "Shelve with a reason: timed, or one-shot (0 s).")
_action_route(AlarmAction.UNSHELVE, "unshelve", "End a shelve now.")
_action_route(
    AlarmAction.OUT_OF_SERVICE, "out-of-service", "Take the alarm out of service, with a reason."
)
_action_route(AlarmAction.RETURN_TO_SERVICE, "return-to-service", "Return it to service.")
