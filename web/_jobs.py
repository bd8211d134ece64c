"""`/api/jobs`: list, create and steer job orders; the jobs service decides, the web relays.

Every call names the person of the verified session as its actor, never anyone from the body.
"""

from __future__ import annotations

from typing import Annotated
from urllib.parse import quote

from fastapi import APIRouter, Query, Response
from starlette.convertors import PathConvertor, register_url_convertor

from cell._jobtypes import JobState, Refusal, Transition, TransitionResult
from web._auth import CallerDep
from web._console import ConsoleDep
from web._errors import (
    COMMON_RESPONSES,
    ApiError,
    ErrorOut,
    FieldErrorOut,
    RefusalOut,
    Responses,
    answer,
)
from web._jobmodels import (
    JobIn,
    JobOut,
    JobSummaryOut,
    TransitionIn,
    TransitionOut,
    job_out,
    job_summary_out,
)
from web._seatroutes import SeatDep


class _JobIdConvertor(PathConvertor):
    """A job id in the path: any characters, slashes and line breaks too.

    Starlette's `path` matches `.*`, which stops at a line break: a percent-encoded newline in
    an id made the route not match at all, and the answer was the router's bare 404 instead of
    the route's own (an id's own check refuses control characters with the documented answer).
    """

    regex = "(?s:.*)"


# Starlette keeps its convertors in one table of its own; routes name this one as `job_id`.
register_url_convertor("job_id", _JobIdConvertor())

router = APIRouter(prefix="/api/jobs", tags=["jobs"], responses=COMMON_RESPONSES)

_REFUSAL_STATUS = {
    Refusal.UNKNOWN_JOB_ORDER_ID: 404,
    Refusal.INVALID_STATE: 409,
    Refusal.UNABLE_TO_ACCEPT: 409,
    Refusal.INVALID_REQUEST: 422,
}
_REFUSAL_TEXT = {
    Refusal.UNKNOWN_JOB_ORDER_ID: "no job order with that id",
    Refusal.INVALID_STATE: "the job order is not in a state that allows this",
    Refusal.UNABLE_TO_ACCEPT: "the cell cannot accept this now",
    Refusal.INVALID_REQUEST: "the job order is not valid",
}
# The jobs service names fields as the value types do; the API's names differ in one place.
_API_FIELD = {"job_order_id": "id", "jobOrderId": "id"}

_REFUSALS: Responses = {
    404: answer("No job order with that id.", RefusalOut),
    409: answer("The job's state, or the cell, does not allow it now.", RefusalOut),
    # FieldErrorOut, because a malformed body has no refusal; the jobs service's carries one.
    422: answer("A field is wrong; `field` names it (a refusal adds `refusal`).", FieldErrorOut),
}
# A route behind the control seat check: its 409 may also be that check's plain refusal.
_SEAT_REFUSALS: Responses = {
    **_REFUSALS,
    409: {
        "model": RefusalOut | ErrorOut,
        "description": "The job's state, or the cell, does not allow it now; "
        "or you do not hold the control seat.",
    },
}


def _raise_refusal(result: TransitionResult) -> None:
    if result.ok:
        return
    field = _API_FIELD.get(result.field_name, result.field_name) or None
    raise ApiError(
        _REFUSAL_STATUS[result.refusal],
        result.detail or _REFUSAL_TEXT[result.refusal],
        extra={
            "field": field,
            "refusal": result.refusal.value,
            "return_status": result.refusal.return_status,
        },
    )


@router.get("", response_model=list[JobSummaryOut])
async def list_jobs(
    console: ConsoleDep,
    state: Annotated[
        list[JobState] | None, Query(description="Only jobs in these states (repeatable).")
    ] = None,
    removed: Annotated[
        bool, Query(description="Also list cancelled and cleared jobs the service still keeps.")
    ] = False,
) -> list[JobSummaryOut]:
    """The job order list, optionally only the jobs in the given states."""
    jobs = await console.jobs.list()
    wanted = set(state or JobState)
    return [
        job_summary_out(job) for job in jobs if job.state in wanted and (removed or not job.removed)
    ]


@router.post("", status_code=201, response_model=TransitionOut, responses=_REFUSALS)
async def create_job(
    body: JobIn, caller: CallerDep, console: ConsoleDep, response: Response
) -> TransitionOut:
    """Store a new job order (Store), or store and start it with `start: true` (StoreAndStart)."""
    result = await console.jobs.submit(caller.actor, body.to_order(), body.start)
    _raise_refusal(result)
    job = await console.jobs.get(body.id)
    response.headers["Location"] = f"{router.prefix}/{quote(body.id, safe='')}"
    return TransitionOut(
        id=body.id,
        transition=Transition.STORE_AND_START if body.start else Transition.STORE,
        job=None if job is None else job_out(job),
    )


# `:job_id` (any character), because an ISA-95 JobOrderID may hold a slash ("2026/12/001" from
# an MES); a client sends it percent-encoded, which the server decodes before routing. The
# control routes end in a fixed segment, so a slash in the id never makes them ambiguous.
@router.get(
    "/{job_id:job_id}", response_model=JobOut, responses={404: answer("No such job order.")}
)
async def read_job(job_id: str, console: ConsoleDep) -> JobOut:
    """One job order with its results and its history."""
    job = await console.jobs.get(job_id)
    if job is None:
        raise ApiError(404, f"no job order {job_id!r}")
    return job_out(job)


# URL segment, ISA-95 transition, and what it does, for the route's OpenAPI summary.
JOB_CONTROLS: tuple[tuple[str, Transition, str], ...] = (
    ("start", Transition.START, "Allow the job to start: it runs once an operator approves."),
    ("revoke-start", Transition.REVOKE_START, "Take back a start before the job runs."),
    ("pause", Transition.PAUSE, "Hold the running job (Interrupted, Held)."),
    (
        "resume",
        Transition.RESUME,
        "Resume an interrupted job; after a safety trip it needs a fresh approval.",
    ),
    ("stop", Transition.STOP, "End the job normally (Ended)."),
    ("abort", Transition.ABORT, "End the job now (Aborted)."),
    ("cancel", Transition.CANCEL, "Withdraw a job that has not run."),
    ("clear", Transition.CLEAR, "Remove an ended or aborted job from the list."),
)


def _add_control_route(segment: str, transition: Transition, summary: str) -> None:
    async def control_job(
        job_id: str, caller: CallerDep, console: ConsoleDep, body: TransitionIn | None = None
    ) -> TransitionOut:
        reason = body.reason if body is not None else ""
        result = await console.jobs.control(caller.actor, job_id, transition, reason)
        _raise_refusal(result)
        job = await console.jobs.get(job_id)
        return TransitionOut(
            id=job_id, transition=transition, job=None if job is None else job_out(job)
        )

    router.add_api_route(
        f"/{{job_id:job_id}}/{segment}",
        control_job,
        methods=["POST"],
        response_model=TransitionOut,
        responses=_SEAT_REFUSALS if transition is Transition.RESUME else _REFUSALS,
        name=f"job_{segment.replace('-', '_')}",
        # Resuming leads straight back to motion: it needs the control seat (see web._seat).
        dependencies=[SeatDep] if transition is Transition.RESUME else [],
        summary=f"{transition.value} a job order",
        description=f"{summary} An optional body `{{reason}}` goes into the job's history.",
    )


for _segment, _transition, _summary in JOB_CONTROLS:
    _add_control_route(_segment, _transition, _summary)
