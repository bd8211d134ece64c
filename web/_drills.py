"""The drills page and its API, in `--sim` only: run library drills, watch them, read the report.

The console runs nothing itself. It holds the launcher's `DrillBench` (granted in `--sim` only)
and asks it for a run of library drills by name; the launcher runs the drill runner as its own
child. `create_app` includes these routers only when the console is simulated and holds the
bench: outside `--sim` the routes do not exist (404, absent from /openapi.json), whatever the
role. Supervisors and admins only (web/_roles.py); starting a run is a ledger entry.
"""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.responses import HTMLResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from cell._drillcaps import DrillBench, LibraryUnavailable, StartRefusal
from cell._errors import CapabilityError
from cell._types import AuditEntryDraft
from web._auth import CallerDep
from web._console import Console, ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, Responses, answer
from web._events import HEARTBEAT, RECONNECT_MS, SESSION_ENDED
from web._pages_console import page_context

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/drills", tags=["drills"], responses=COMMON_RESPONSES)
pages = APIRouter(include_in_schema=False)

# How often the event stream asks the bench for new lines while the run is quiet.
POLL_S = 0.1
MAX_DRILLS_A_RUN = 64
RUN_ID_PATTERN = r"^[0-9]{8}T[0-9]{6}Z-[0-9a-f]{6}$"
# The report is the runner's own HTML with its CSS inline: it may style itself, nothing more
# (no script, no frame, no form, no request anywhere).
REPORT_CSP = (
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; base-uri 'none'; "
    "form-action 'none'; frame-ancestors 'none'"
)

RunId = Annotated[str, StringConstraints(pattern=RUN_ID_PATTERN)]
DrillName = Annotated[str, StringConstraints(min_length=1, max_length=200)]


class DrillOut(BaseModel):
    """One drill of the library."""

    model_config = ConfigDict(frozen=True)

    name: str = Field(description="What `POST /api/drills/runs` takes.")
    description: str


class RunIn(BaseModel):
    """Which library drills to run, in this order."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    drills: list[DrillName] = Field(min_length=1, max_length=MAX_DRILLS_A_RUN)


class RunOut(BaseModel):
    """A started run."""

    model_config = ConfigDict(frozen=True)

    id: str = Field(description="The run's id, for its events and its report.")


class CurrentRunOut(BaseModel):
    """The latest run since the cell started (`id` null when there was none)."""

    model_config = ConfigDict(frozen=True)

    id: str | None
    running: bool
    drills: list[str]


class CancelOut(BaseModel):
    """Whether a running run was stopped."""

    model_config = ConfigDict(frozen=True)

    cancelled: bool


_START_RESPONSES: Responses = {
    409: answer("A run is going on: one at a time."),
    422: answer("A name that is not in the drill library."),
}
_REPORT_RESPONSES: Responses = {
    404: answer("No such run, or its report is not written yet."),
}


def _bench(console: Console) -> DrillBench:
    if console.drills is None:  # not reached: the routes exist only with a bench
        raise ApiError(404, "no drills here")
    return console.drills


@pages.get("/drills", response_class=HTMLResponse)
async def drills_page(request: Request, caller: CallerDep, console: ConsoleDep) -> HTMLResponse:
    """The drill library with Run and Run all, the live steps and the verdict with the report."""
    return console.templates.TemplateResponse(
        request, "drills.html", page_context(caller, console, "drills")
    )


@router.get("", response_model=list[DrillOut])
async def drill_library(caller: CallerDep, console: ConsoleDep) -> list[DrillOut]:
    """The standard drill library, in the runner's order."""
    try:
        drills = await _bench(console).library()
    except LibraryUnavailable as err:
        raise ApiError(503, f"the drill library cannot be read: {err}") from err
    return [DrillOut(name=d.name, description=d.description) for d in drills]


@router.get("/current", response_model=CurrentRunOut)
async def current_run(caller: CallerDep, console: ConsoleDep) -> CurrentRunOut:
    """The latest run, so a page opened during a run can follow it."""
    run = await _bench(console).current()
    return CurrentRunOut(id=run.run_id or None, running=run.running, drills=list(run.names))


@router.post("/runs", response_model=RunOut, status_code=202, responses=_START_RESPONSES)
async def start_run(body: RunIn, caller: CallerDep, console: ConsoleDep) -> RunOut:
    """Run the named library drills against this simulated cell, one after the other.

    Answers at once with the run's id; follow it at `/api/drills/runs/{id}/events`.
    """
    names = tuple(body.drills)
    started = await _bench(console).start(names)
    if started.refusal is StartRefusal.BUSY:
        raise ApiError(409, started.detail)
    if started.refusal is StartRefusal.UNKNOWN_DRILL:
        raise ApiError(422, started.detail, {"field": "drills"})
    if not started.started:
        raise ApiError(503, f"the drill runner is unavailable: {started.detail}")
    await _record_start(console, caller.session.username, caller.terminal, started.run_id, names)
    log.info("drill run %s started by %s: %s", started.run_id, caller.session.username, names)
    return RunOut(id=started.run_id)


@router.post("/runs/{run_id}/cancel", response_model=CancelOut)
async def cancel_run(run_id: RunId, caller: CallerDep, console: ConsoleDep) -> CancelOut:
    """Stop a run that is going on (false when it is not running)."""
    return CancelOut(cancelled=await _bench(console).cancel(run_id))


@router.get(
    "/runs/{run_id}/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "An event stream."}},
)
async def run_events(
    run_id: RunId,
    caller: CallerDep,
    console: ConsoleDep,
    last_event_id: Annotated[str | None, Header()] = None,
) -> StreamingResponse:
    """The run's progress lines as they come, one `progress` event each (the runner's JSON:
    run-start, drill-start, step, drill-end, run-end), then `finished` with the exit code.

    Each event's id is the index of the next line, so a reconnecting browser resumes where it
    left off (`Last-Event-ID`).
    """
    bench = _bench(console)
    first = await bench.progress(run_id, 0)
    if not first.known:
        raise ApiError(404, "no such run")
    since = int(last_event_id) if last_event_id and last_event_id.isdigit() else 0
    return StreamingResponse(
        _relay(console, bench, run_id, since, caller.session.token),
        media_type="text/event-stream",
        headers={"X-Accel-Buffering": "no"},
    )


async def _relay(
    console: Console, bench: DrillBench, run_id: str, since: int, token: str
) -> AsyncIterator[str]:
    clock = console.clock
    yield f"retry: {RECONNECT_MS}\n\n"
    quiet_s = 0.0
    while True:
        try:
            page = await bench.progress(run_id, since)
        except CapabilityError as err:
            log.warning("drill events of %s ended: drill bench unavailable (%s)", run_id, err)
            return
        if page.first_index > since:
            dropped = {"dropped": page.first_index - since}
            yield f"event: dropped\ndata: {json.dumps(dropped)}\n\n"
        for offset, line in enumerate(page.lines):
            yield f"id: {page.first_index + offset + 1}\nevent: progress\ndata: {line}\n\n"
        since = page.next_index
        if page.finished:
            finished = {"exit_code": page.exit_code}
            yield f"id: {since}\nevent: finished\ndata: {json.dumps(finished)}\n\n"
            return
        if page.lines:
            quiet_s = 0.0
            continue
        await clock.sleep(POLL_S)
        quiet_s += POLL_S
        if quiet_s >= console.heartbeat_s:
            quiet_s = 0.0
            try:
                valid = await console.identity.check(token, touch=False) is not None
            except CapabilityError:
                return
            if not valid:
                yield SESSION_ENDED
                return
            yield HEARTBEAT


@router.get(
    "/runs/{run_id}/report",
    response_class=Response,
    responses={
        **_REPORT_RESPONSES,
        200: {"content": {"text/html": {}}, "description": "The report as a page."},
    },
)
async def run_report(run_id: RunId, caller: CallerDep, console: ConsoleDep) -> Response:
    """The run's HTML report (timeline, steps, verdict), as the runner wrote it."""
    content = await _report_file(console, run_id, "index.html")
    return Response(
        content,
        media_type="text/html; charset=utf-8",
        headers={"Content-Security-Policy": REPORT_CSP},
    )


@router.get(
    "/runs/{run_id}/report.json",
    response_class=Response,
    responses={
        **_REPORT_RESPONSES,
        200: {"content": {"application/json": {}}, "description": "report.json, to save."},
    },
)
async def run_report_json(run_id: RunId, caller: CallerDep, console: ConsoleDep) -> Response:
    """The run's report as JSON, as a download."""
    content = await _report_file(console, run_id, "report.json")
    return _attachment(content, "application/json", f"drills-{run_id}.json")


@router.get(
    "/runs/{run_id}/junit.xml",
    response_class=Response,
    responses={
        **_REPORT_RESPONSES,
        200: {"content": {"application/xml": {}}, "description": "junit.xml, to save."},
    },
)
async def run_report_junit(run_id: RunId, caller: CallerDep, console: ConsoleDep) -> Response:
    """The run's verdicts as JUnit XML (for a CI), as a download."""
    content = await _report_file(console, run_id, "junit.xml")
    return _attachment(content, "application/xml", f"drills-{run_id}.junit.xml")


async def _report_file(console: Console, run_id: str, file: str) -> bytes:
    got = await _bench(console).report(run_id, file)
    if not got.found:
        raise ApiError(404, got.detail or "no such report")
    return got.content


def _attachment(content: bytes, media_type: str, filename: str) -> Response:
    return Response(
        content,
        media_type=media_type,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


async def _record_start(
    console: Console, person: str, terminal: str, run_id: str, names: tuple[str, ...]
) -> None:
    # Who ran which drills; the launcher records the run's start and end under its own name.
    if console.record is None:
        return
    draft = AuditEntryDraft(
        action="web.drill_run",
        result="started",
        person=person,
        parameters={"run": run_id, "drills": list(names), "terminal": terminal},
    )
    try:
        await console.record(draft)
    except Exception:
        log.warning("could not record drill run %s in the ledger", run_id)
