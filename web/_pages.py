"""`GET /`: the server-rendered status page (`static/status.js` keeps it live), and `GET /login`."""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from web._auth import CallerDep
from web._console import ConsoleDep
from web._labels import (
    ABNORMAL_CELL_MODES,
    ABNORMAL_ROBOT_MODES,
    ABNORMAL_STOP_CAUSES,
    CELL_MODE_TEXT,
    ROBOT_MODE_TEXT,
    STOP_CAUSE_TEXT,
)
from web._models import status_from
from web._pages_console import page_context

router = APIRouter(include_in_schema=False)


@router.get("/", response_class=HTMLResponse)
async def status_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The cell overview: safety state with reasons, modes, program, counts and PLC link."""
    status = status_from(
        console.safety.latest,
        console.cell.latest,
        console.current_job.latest,
        console.clock.monotonic_ns(),
        confinement=console.hub.confinement,
    )
    return console.templates.TemplateResponse(
        request,
        "status.html",
        {
            **page_context(caller, console, "status"),
            "status": status,
            "mode_text": CELL_MODE_TEXT[status.safety.mode],
            "mode_abnormal": status.safety.mode in ABNORMAL_CELL_MODES,
            "robot_mode_text": ROBOT_MODE_TEXT[status.cell.robot_mode],
            "robot_mode_abnormal": status.cell.robot_mode in ABNORMAL_ROBOT_MODES,
            "stop_cause_text": STOP_CAUSE_TEXT[status.safety.stop_cause],
            "stop_cause_abnormal": status.safety.stop_cause in ABNORMAL_STOP_CAUSES,
            "link_since_text": _local_time(status.link.since),
        },
    )


@router.get("/login", response_class=HTMLResponse)
async def login_page(request: Request, console: ConsoleDep) -> HTMLResponse:
    """The login form; `static/login.js` posts it to `/api/session` as JSON."""
    return console.templates.TemplateResponse(request, "login.html", {"sim": console.sim})


def _local_time(moment: datetime | None) -> str:
    # The same format status.js uses, so the first event does not visibly reformat the page.
    if moment is None:
        return "—"
    return moment.astimezone().strftime("%Y-%m-%d %H:%M:%S")
