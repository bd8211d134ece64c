"""`GET /approvals` and `GET /jobs`: server-rendered shells kept live by their plain scripts.

The pages hold no state of their own: `static/approvals.js` and `static/jobs.js` read the JSON
API every two seconds and send every action to it with the session's CSRF token.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from cell._approvaltypes import ApprovalAction
from cell._jobtypes import JobState
from cell._types import SafetyReason
from web._auth import Caller, CallerDep
from web._console import Console, ConsoleDep
from web._roles import OPERATORS

router = APIRouter(include_in_schema=False)

ACTION_TEXT: dict[ApprovalAction, str] = {
    ApprovalAction.RUN_PROGRAM: "Run a program",
    ApprovalAction.RESUME_AFTER_TRIP: "Resume after a safety trip",
    ApprovalAction.FAULT_RESET: "Reset a robot fault",
    ApprovalAction.DRIVE_ENABLE: "Enable the drives",
}

# Report by exception: only these job states get the abnormal marker.
ABNORMAL_JOB_STATES = frozenset({JobState.INTERRUPTED, JobState.ABORTED})


def _page_context(caller: Caller, console: Console, page: str) -> dict[str, Any]:
    roles = caller.session.roles
    return {
        "page": page,
        "user": caller.session.username,
        "roles": ", ".join(sorted(role.value for role in roles)),
        "can_operate": bool(roles & OPERATORS),
        "sim": console.sim,
        "labels": {
            "action": {action.value: text for action, text in ACTION_TEXT.items()},
            "reason": {reason.value: reason.text for reason in SafetyReason},
            "abnormal_job_state": sorted(state.value for state in ABNORMAL_JOB_STATES),
        },
    }


@router.get("/approvals", response_class=HTMLResponse)
async def approvals_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The pending approvals queue, with one dialog to approve or reject a request."""
    return console.templates.TemplateResponse(
        request, "approvals.html", _page_context(caller, console, "approvals")
    )


@router.get("/jobs", response_class=HTMLResponse)
async def jobs_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The job list with its controls, and the create form for operators."""
    return console.templates.TemplateResponse(
        request, "jobs.html", _page_context(caller, console, "jobs")
    )
