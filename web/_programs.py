"""`GET /api/programs`: the cell's robot programs by number, with their names and cycle times.

They come from the settings the console was started with (`[programs]`), handed over once by
`give_programs`; the jobs service checks a job's program against the same settings itself.
The job form offers them by name, and the pages name a program wherever they show its number.
"""

from __future__ import annotations

from collections.abc import Iterable

from fastapi import APIRouter, FastAPI, Request
from pydantic import BaseModel, ConfigDict, Field

from cell import ProgramSpec
from web._errors import COMMON_RESPONSES, ApiError, answer

router = APIRouter(prefix="/api/programs", tags=["programs"], responses=COMMON_RESPONSES)


class ProgramOut(BaseModel):
    """One robot program the cell may run."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    number: int = Field(description="The program number, as a job order's `program` names it.")
    name: str = Field(description="The program's name for people (`[programs.N] name`).")
    cycle_s: float = Field(description="How long one cycle takes; a cycle lease lives from it.")


def give_programs(app: FastAPI, programs: Iterable[ProgramSpec]) -> None:
    """Hand a console app the cell's programs from its settings (`Settings.programs`)."""
    app.state.programs = tuple(programs)


def programs_of(app: FastAPI) -> tuple[ProgramSpec, ...] | None:
    """The programs handed to the app, or None when it was given none."""
    programs = getattr(app.state, "programs", None)
    if not isinstance(programs, tuple):
        return None
    return tuple(spec for spec in programs if isinstance(spec, ProgramSpec))


@router.get(
    "",
    response_model=list[ProgramOut],
    responses={503: answer("The console was started without the cell's programs.")},
)
async def list_programs(request: Request) -> list[ProgramOut]:
    """The robot programs of this cell, by number."""
    programs = programs_of(request.app)
    if programs is None:
        # A wiring fault, not a cell without programs (the settings refuse that): say so.
        raise ApiError(503, "the console was not given the cell's programs")
    return [
        ProgramOut(number=spec.number, name=spec.name, cycle_s=spec.cycle_s) for spec in programs
    ]
