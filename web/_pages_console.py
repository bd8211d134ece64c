"""`GET /approvals` and `GET /jobs`: server-rendered shells kept live by their plain scripts.

The pages hold no state of their own: `static/approvals.js` and `static/jobs.js` render the
`approvals`, `leases` and `jobs` events of the page's stream and send every action to the JSON API
with the session's CSRF token.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from cell._approvaltypes import ApprovalAction
from cell._jobtypes import JobState
from web._auth import Caller, CallerDep, session_tag
from web._console import Console, ConsoleDep
from web._labels import page_labels
from web._roles import ADMINS, OPERATORS, SUPERVISORS

router = APIRouter(include_in_schema=False)

ACTION_TEXT: dict[ApprovalAction, str] = {
    ApprovalAction.RUN_PROGRAM: "Run a program",
    ApprovalAction.RESUME_AFTER_TRIP: "Resume after a safety trip",
    ApprovalAction.FAULT_RESET: "Reset a robot fault",
    ApprovalAction.DRIVE_ENABLE: "Enable a drive",
    ApprovalAction.DRIVE_DISABLE: "Disable a drive",
    ApprovalAction.DRIVE_FAULT_RESET: "Reset a drive's fault",
}

# Report by exception: only these job states get the abnormal marker.
ABNORMAL_JOB_STATES = frozenset({JobState.INTERRUPTED, JobState.ABORTED})


def page_context(caller: Caller, console: Console, page: str) -> dict[str, Any]:
    """What every console page's template needs: who is looking, what they may do, the words."""
    roles = caller.session.roles
    return {
        "page": page,
        "user": caller.session.username,
        "roles": ", ".join(sorted(role.value for role in roles)),
        "can_operate": bool(roles & OPERATORS),
        "can_supervise": bool(roles & SUPERVISORS),
        "is_admin": bool(roles & ADMINS),
        "session_tag": session_tag(caller.session.token),
        "heartbeat_s": console.heartbeat_s,
        "seat_idle_s": console.seat.idle_s,
        "sim": console.sim,
        # The drills page exists in --sim only, for supervisors and admins (web/_drills.py).
        "drills_page": console.drills is not None and bool(roles & SUPERVISORS),
        "labels": {
            **page_labels(),
            "action": {action.value: text for action, text in ACTION_TEXT.items()},
            "abnormal_job_state": sorted(state.value for state in ABNORMAL_JOB_STATES),
        },
    }


@router.get("/approvals", response_class=HTMLResponse)
async def approvals_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The pending approvals queue, with one dialog to approve or reject a request."""
    return console.templates.TemplateResponse(
        request, "approvals.html", page_context(caller, console, "approvals")
    )


@router.get("/jobs", response_class=HTMLResponse)
async def jobs_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The job list with its controls, and the create form for operators."""
    context = page_context(caller, console, "jobs")
    context["job_states"] = [state.value for state in JobState]
    return console.templates.TemplateResponse(request, "jobs.html", context)
