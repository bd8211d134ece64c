"""`GET /users`: the user-management page for admins, a server-rendered shell for `users.js`.

The page holds no state of its own: `static/users.js` reads `/api/users` when it opens and after
each change, and sends every change there with the session's CSRF token.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from cell._approvaltypes import Role
from web._auth import CallerDep
from web._console import ConsoleDep
from web._pages_console import page_context

router = APIRouter(include_in_schema=False)

# What each role lets a person do, for the role choices on the page; most powerful last.
ROLE_TEXT: dict[Role, str] = {
    Role.VIEWER: "sees everything, changes nothing",
    Role.OPERATOR: "runs jobs, asks for and signs approvals, acknowledges alarms",
    Role.SUPERVISOR: "an operator who may also revoke leases and shelve alarms",
    Role.ADMIN: "manages users and takes alarms out of service",
    Role.MES: "the plant MES's machine account: may ask, never sign; no console",
}


@router.get("/users", response_class=HTMLResponse)
async def users_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The users with their roles and state, per-user actions and the add-user form."""
    context = page_context(caller, console, "users")
    context["role_choices"] = [(role.value, text) for role, text in ROLE_TEXT.items()]
    context["me"] = caller.session.username
    return console.templates.TemplateResponse(request, "users.html", context)
