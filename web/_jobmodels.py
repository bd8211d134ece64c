"""What `/api/jobs` accepts and returns: the wire shape, fixed here apart from the value types."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from pydantic_core import PydanticCustomError

from cell._jobtypes import (
    JOB_ORDER_LIMITS,
    JobOrder,
    JobParameter,
    JobResult,
    JobState,
    JobStatus,
    StateChange,
    Transition,
)
from web._models import SubstateName, substate_out, wall_time

LIMITS = JOB_ORDER_LIMITS
_ID_FORBIDDEN = frozenset("\\") | {chr(c) for c in range(0x20)} | {"\x7f"}


def _check_job_id(value: str) -> str:
    # No spaces or control characters, which would hide in a ledger line, and no backslash,
    # which some clients turn into a slash in a URL. A slash is fine: an MES may number its
    # orders "2026/12/001", and the job routes take the id percent-encoded (`web._jobs`).
    if any(char in _ID_FORBIDDEN or char.isspace() for char in value):
        raise PydanticCustomError(
            "job_id", "id may not contain spaces, backslashes or control characters"
        )
    return value


JobId = Annotated[
    str,
    Field(
        min_length=1, max_length=LIMITS.id_max_bytes, description="The job order id (jobOrderId)."
    ),
    AfterValidator(_check_job_id),
]


class _Request(BaseModel):
    # Strict: "3" is not a number of runs, and a misspelt field is an error, not a default.
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ParameterIn(_Request):
    """A free job order parameter (ISA-95), the value as text."""

    key: Annotated[str, Field(min_length=1, max_length=LIMITS.parameter_text_max_bytes)]
    value: Annotated[str, Field(max_length=LIMITS.parameter_text_max_bytes)]
    unit: Annotated[str, Field(max_length=LIMITS.parameter_text_max_bytes)] = ""


class JobIn(_Request):
    """A new job order, from an operator (`POST /api/jobs`)."""

    id: JobId
    program: Annotated[int, Field(ge=1, le=65535, description="The robot program number.")]
    runs_planned: Annotated[
        int, Field(ge=1, le=LIMITS.runs_planned_max, description="Cycles to run.")
    ]
    priority: Annotated[
        int,
        Field(ge=LIMITS.priority_min, le=LIMITS.priority_max, description="Higher runs first."),
    ] = 0
    name: Annotated[
        str, Field(max_length=LIMITS.name_max_bytes, description="A name for people.")
    ] = ""
    parameters: Annotated[list[ParameterIn], Field(max_length=LIMITS.parameters_max)] = []
    start: bool = Field(
        default=False,
        description="Also start it (StoreAndStart): it then waits for an operator's approval.",
    )

    def to_order(self) -> JobOrder:
        """The job order the jobs service is asked to store."""
        return JobOrder(
            job_order_id=self.id,
            program=self.program,
            runs_planned=self.runs_planned,
            priority=self.priority,
            name=self.name,
            parameters=tuple(JobParameter(p.key, p.value, p.unit) for p in self.parameters),
        )


class TransitionIn(_Request):
    """Why a job transition is asked for; goes into the job's history and the ledger."""

    reason: Annotated[str, Field(max_length=500)] = ""


class ParameterOut(_Response):
    """A job order parameter."""

    key: str
    value: str
    unit: str


class ChangedByOut(_Response):
    """Who asked for a state change: the relaying service and the person behind it."""

    service: str
    person: str


class HistoryEntryOut(_Response):
    """One state change of a job."""

    at: datetime | None
    state: JobState
    substate: SubstateName | None
    reason: str
    by: ChangedByOut


class JobSummaryOut(_Response):
    """A job order in a list: its state and results, without the history."""

    id: str
    name: str
    program: int
    runs_planned: int
    priority: int
    state: JobState = Field(description="ISA-95 state: NotAllowedToStart ... Aborted.")
    substate: SubstateName | None
    runs_completed: int
    parts_good: int
    parts_bad: int
    result: JobResult
    approval_id: str | None = Field(description="The approval it waits for or runs under.")
    started_at: datetime | None
    ended_at: datetime | None
    removed: bool = Field(description="Cancelled or cleared: off the job list, kept for results.")


class JobOut(JobSummaryOut):
    """One job order with its parameters and every state change (`GET /api/jobs/{id}`)."""

    parameters: list[ParameterOut]
    history: list[HistoryEntryOut]


class TransitionOut(_Response):
    """A transition that was carried out, and the job as it is now (null once it is removed)."""

    id: str
    transition: Transition
    job: JobOut | None


def _summary_fields(job: JobStatus) -> dict[str, object]:
    order = job.order
    return {
        "id": order.job_order_id,
        "name": order.name,
        "program": order.program,
        "runs_planned": order.runs_planned,
        "priority": order.priority,
        "state": job.state,
        "substate": substate_out(job.substate),
        "runs_completed": job.runs_completed,
        "parts_good": job.parts_good,
        "parts_bad": job.parts_bad,
        "result": job.result,
        "approval_id": job.approval_id or None,
        "started_at": wall_time(job.started_at_ns),
        "ended_at": wall_time(job.ended_at_ns),
        "removed": job.removed,
    }


def job_summary_out(job: JobStatus) -> JobSummaryOut:
    """A job for `GET /api/jobs`."""
    return JobSummaryOut.model_validate(_summary_fields(job))


def job_out(job: JobStatus) -> JobOut:
    """A job for `GET /api/jobs/{id}`, with its history."""
    return JobOut.model_validate(
        {
            **_summary_fields(job),
            "parameters": [
                ParameterOut(key=p.key, value=p.value, unit=p.unit) for p in job.order.parameters
            ],
            "history": [_history_entry(change) for change in job.history],
        }
    )


def _history_entry(change: StateChange) -> HistoryEntryOut:
    return HistoryEntryOut(
        at=wall_time(change.at_ns),
        state=change.state,
        substate=substate_out(change.substate),
        reason=change.reason,
        by=ChangedByOut(service=change.actor.service, person=change.actor.person),
    )
