"""`GET /audit`: "who approved what, when": the ledger search, verification and export.

The page holds no state of its own: `static/audit.js` reads `/api/audit` with the form's
filters, pages back with `to`, asks `/api/audit/verify` and links the exports.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from cell._authority import AUTHORITY, LAUNCHER
from web._auth import CallerDep
from web._console import ConsoleDep
from web._pages_console import page_context

router = APIRouter(include_in_schema=False)

# Every writer the ledger can name: each service of the authority table, and the launcher.
AUDIT_SOURCES: tuple[str, ...] = tuple(sorted({spec.name for spec in AUTHORITY} | {LAUNCHER}))


@router.get("/audit", response_class=HTMLResponse)
async def audit_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The ledger search with its filters, "Older" paging, verification and export links."""
    context = page_context(caller, console, "audit")
    context["sources"] = AUDIT_SOURCES
    return console.templates.TemplateResponse(request, "audit.html", context)
