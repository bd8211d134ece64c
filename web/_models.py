"""What the HTTP API returns; kept apart from the cell's value types so the wire shape is fixed."""

from __future__ import annotations

from datetime import UTC, datetime

from pydantic import BaseModel, ConfigDict, Field

from cell._types import CellMode, CellStatus, RobotMode, SafetyReason, SafetySnapshot, StopCause


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SafetyOut(_Response):
    """The safety state as the PLC gateway last reported it."""

    ok: bool = Field(description="True only when every required safety condition holds.")
    reasons: list[SafetyReason] = Field(description="Each missing condition, by name.")
    reason_texts: list[str] = Field(description="The same reasons in words, in the same order.")
    revision: int = Field(description="+1 on every change of the safety snapshot.")
    stop_cause: StopCause
    mode: CellMode
    age_ms: int = Field(description="Age of the PLC data the snapshot was made from.")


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


class StatusOut(_Response):
    """The whole cell at a glance: `GET /api/status` and the `status` server-sent event."""

    safety: SafetyOut
    cell: CellOut
    link: LinkOut
    job: None = Field(default=None, description="The current job; none until jobs are wired.")


def status_from(safety: SafetySnapshot, cell: CellStatus) -> StatusOut:
    """Combine the latest safety snapshot and cell status into the API's status shape."""
    return StatusOut(
        safety=SafetyOut(
            ok=safety.ok,
            reasons=list(safety.reasons),
            reason_texts=[reason.text for reason in safety.reasons],
            revision=safety.revision,
            stop_cause=safety.stop_cause,
            mode=safety.mode,
            age_ms=safety.age_ms,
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
            since=_wall_time(cell.link_since_ns),
        ),
    )


def _wall_time(wall_ns: int) -> datetime | None:
    # 0 is the "never read" value of CellStatus.unknown(), not 1970.
    if wall_ns <= 0:
        return None
    return datetime.fromtimestamp(wall_ns / 1e9, tz=UTC)


__all__ = ["CellOut", "LinkOut", "SafetyOut", "StatusOut", "status_from"]
