"""`GET /alarms`: the alarm list, journal search and KPIs, kept live by `static/alarms.js`.

The page holds no state of its own: the list comes from the `alarms` event (and one read of
`/api/alarms` on load), every action goes to `/api/alarms/{key}/...` with the session's CSRF
token after a confirmation that says what will happen, and the alarm service decides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from cell._alarmtypes import AlarmPriority, AlarmState
from web._auth import CallerDep
from web._console import ConsoleDep
from web._pages_console import page_context

router = APIRouter(include_in_schema=False)


@dataclass(frozen=True, slots=True)
class PriorityLook:
    """How one priority is told apart without colour: its number, its words and its shape."""

    number: int
    text: str
    shape: str


# ISA-101: the shape and the words carry the priority; the colour only repeats it.
PRIORITY_LOOK: dict[AlarmPriority, PriorityLook] = {
    AlarmPriority.CRITICAL: PriorityLook(1, "1 Critical", "diamond"),
    AlarmPriority.HIGH: PriorityLook(2, "2 High", "triangle"),
    AlarmPriority.MEDIUM: PriorityLook(3, "3 Medium", "square"),
    AlarmPriority.LOW: PriorityLook(4, "4 Low", "circle"),
}

STATE_TEXT: dict[AlarmState, str] = {
    AlarmState.NORMAL: "normal",
    AlarmState.UNACK_ACTIVE: "unacknowledged",
    AlarmState.ACK_ACTIVE: "acknowledged",
    AlarmState.RETURNED_UNACK: "returned, unacknowledged",
}

# The journal's event names (alarms/_engine.py) in words; an unknown one is shown as it is.
EVENT_TEXT: dict[str, str] = {
    "activate": "Activated",
    "first_out": "First out of its cascade",
    "clear": "Condition cleared",
    "ack": "Acknowledged",
    "silence": "Silenced",
    "reset": "Reset",
    "shelve": "Shelved",
    "unshelve": "Unshelved",
    "shelve_expired": "Shelve expired",
    "shelve_ended": "One-shot shelve ended",
    "suppress": "Suppressed by design",
    "unsuppress": "No longer suppressed",
    "out_of_service": "Taken out of service",
    "return_to_service": "Returned to service",
    "chattering": "Chattering",
    "chattering_ended": "Chattering ended",
    "cause_changed": "Its cause changed (a new code, text or priority)",
    "restored": "Carried over a restart of the alarm service",
}

# The alarm engine refuses a shelve longer than one shift (EngineSettings.shelve_max_s, 8 h),
# although the HTTP body would take up to 7 days; the dialog offers only what is allowed.
SHELVE_CHOICES_S: tuple[tuple[int, str], ...] = (
    (0, "One-shot: until it next returns to normal"),
    (15 * 60, "15 minutes"),
    (3600, "1 hour"),
    (4 * 3600, "4 hours"),
    (8 * 3600, "8 hours (one shift, the longest allowed)"),
)


class AlarmLabels(TypedDict):
    """The words the page's script needs, in the same words as the server."""

    priority: dict[str, dict[str, str | int]]
    state: dict[str, str]
    event: dict[str, str]


def alarm_labels() -> AlarmLabels:
    """Priority looks, state and event words as JSON-ready maps."""
    return AlarmLabels(
        priority={
            p.value: {"number": look.number, "text": look.text, "shape": look.shape}
            for p, look in PRIORITY_LOOK.items()
        },
        state={state.value: text for state, text in STATE_TEXT.items()},
        event=dict(EVENT_TEXT),
    )


@router.get("/alarms", response_class=HTMLResponse)
async def alarms_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The active alarms with their actions, the journal search and the alarm KPIs."""
    context = page_context(caller, console, "alarms")
    context["alarm_labels"] = alarm_labels()
    context["priorities"] = [(p.value, look.text) for p, look in PRIORITY_LOOK.items()]
    context["states"] = [(s.value, text) for s, text in STATE_TEXT.items()]
    context["shelve_choices"] = SHELVE_CHOICES_S
    return console.templates.TemplateResponse(request, "alarms.html", context)
