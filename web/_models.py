"""What the HTTP API returns; kept apart from the cell's value types so the wire shape is fixed."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Literal, TypeAlias, cast

from pydantic import BaseModel, ConfigDict, Field

from cell._jobtypes import JobState, JobStatus, JobSubstate
from cell._types import CellMode, CellStatus, RobotMode, SafetyReason, SafetySnapshot, StopCause

# The substates by their ISA-95 names; the API says null, not "", when there is none.
SubstateName: TypeAlias = Literal["Waiting", "Ready", "Held", "Suspended"]


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SafetyOut(_Response):
    """The safety state as the PLC gateway last reported it."""

    ok: bool = Field(description="True only when every required safety condition holds.")
    unknown: bool = Field(
        default=False,
        description=(
            "True when the console has no current safety state from the PLC gateway (its copy "
            "is older than the data-age limit, or nothing was heard yet): SAFETY UNKNOWN."
        ),
    )
    reasons: list[SafetyReason] = Field(description="Each missing condition, by name.")
    reason_texts: list[str] = Field(description="The same reasons in words, in the same order.")
    revision: int = Field(description="+1 on every change of the safety snapshot.")
    stop_cause: StopCause
    mode: CellMode
    age_ms: int = Field(
        description="Age of the PLC data the snapshot was made from, now (it grows while "
        "nothing new arrives)."
    )
    detail: str = Field(default="", description="Specifics the reasons cannot carry, in words.")


class CellOut(_Response):
    """The robot cell's non-safety status."""

    robot_mode: RobotMode
    program: int = Field(description="Active robot program number; 0 when none is active.")
    cycle_count: int
    parts_good: int
    parts_bad: int


class LinkOut(_Response):
    """The supervisor's link to the cell PLC."""

    up: bool
    since: datetime | None = Field(description="When the link last went up or down (UTC).")


class ConfinementOut(_Response):
    """What the kernel enforces on the console's process (every service confines itself the
    same way, on the same kernel); the console shows a warning unless it reads "confined"."""

    state: Literal["confined", "partly confined", "unconfined"]
    landlock_abi: int = Field(description="The kernel's Landlock ABI; 0: no Landlock.")
    enforced: list[str]
    not_enforced: list[str] = Field(description="What this kernel cannot enforce, in words.")
    own_user: bool = Field(
        description="True when each service runs as its own Unix user (a launcher run as root "
        "with the service users); false when every service shares the launcher's uid."
    )


class CurrentJobOut(_Response):
    """The job the cell is running, or the one it would run next."""

    id: str
    state: JobState
    substate: SubstateName | None = Field(description="Waiting/Ready or Held/Suspended, if any.")
    runs_completed: int
    runs_planned: int
    program: int
    parts_good: int = Field(default=0, description="Good parts this job made so far.")
    parts_bad: int = Field(default=0, description="Rejected parts this job made so far.")


class StatusOut(_Response):
    """The whole cell at a glance: `GET /api/status` and the `status` server-sent event."""

    safety: SafetyOut
    cell: CellOut
    link: LinkOut
    confinement: ConfinementOut | None = Field(
        default=None, description="How the operating system confines the services."
    )
    job: CurrentJobOut | None = Field(
        default=None,
        description=(
            "The running job, else the interrupted one, else the next allowed to start; null when "
            "there is none or the jobs service cannot be reached. Refreshed about once a second."
        ),
    )


def status_from(
    safety: SafetySnapshot,
    cell: CellStatus,
    job: JobStatus | None = None,
    now_mono_ns: int | None = None,
    confinement: ConfinementOut | None = None,
) -> StatusOut:
    """Combine the latest safety snapshot, cell status and current job into the status shape.

    With `now_mono_ns` the data's age is its live age at that moment.
    """
    age_ms = safety.age_ms if now_mono_ns is None else safety.age_ms_at(now_mono_ns)
    return StatusOut(
        safety=SafetyOut(
            ok=safety.ok,
            unknown=SafetyReason.STREAM_LOST in safety.reasons,
            reasons=list(safety.reasons),
            reason_texts=[reason.text for reason in safety.reasons],
            revision=safety.revision,
            stop_cause=safety.stop_cause,
            mode=safety.mode,
            age_ms=age_ms,
            detail=safety.detail,
        ),
        cell=CellOut(
            robot_mode=cell.robot_mode,
            program=cell.active_program,
            cycle_count=cell.cycle_count,
            parts_good=cell.parts_good,
            parts_bad=cell.parts_bad,
        ),
        link=LinkOut(
            # Both feeds come from the PLC gateway; if either says the link is down, it is down.
            up=safety.link_up and cell.link_up,
            since=wall_time(cell.link_since_ns),
        ),
        job=None if job is None else current_job_out(job),
        confinement=confinement,
    )


def current_job_out(job: JobStatus) -> CurrentJobOut:
    """The status page's short form of a job."""
    return CurrentJobOut(
        id=job.order.job_order_id,
        state=job.state,
        substate=substate_out(job.substate),
        runs_completed=job.runs_completed,
        runs_planned=job.order.runs_planned,
        program=job.order.program,
        parts_good=job.parts_good,
        parts_bad=job.parts_bad,
    )


def substate_out(substate: JobSubstate) -> SubstateName | None:
    """A substate for the API: null rather than an empty name when there is none."""
    return None if substate is JobSubstate.NONE else cast(SubstateName, substate.value)


def wall_time(wall_ns: int) -> datetime | None:
    """Wall-clock ns as an aware UTC time; None for 0, which means "never", not 1970."""
    if wall_ns <= 0:
        return None
    return datetime.fromtimestamp(wall_ns / 1e9, tz=UTC)


__all__ = [
    "CellOut",
    "CurrentJobOut",
    "LinkOut",
    "SafetyOut",
    "StatusOut",
    "SubstateName",
    "current_job_out",
    "status_from",
    "substate_out",
    "wall_time",
]
