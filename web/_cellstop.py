"""`POST /api/cell/stop`: the console's own cell Stop, for any operator, from every page.

A normal cycle stop through the PLC gateway (the web's own `stop` grant), not an e-stop: the
supervisor is not a safety function. The stop goes out first, with no control seat, no
confirmation and no job involved; the gateway checks nothing that could withhold it and ledgers
it itself (`cell.command.stop`, with the person). Only afterwards is the jobs service told, so a
running job is Interrupted/Suspended saying who stopped it; the answer waits for that at most
`JOBS_TOLD_WAIT_S`, because the jobs service may be the very thing that hangs.
"""

from __future__ import annotations

import logging
import unicodedata
from typing import Annotated

from fastapi import APIRouter
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints
from pydantic_core import PydanticCustomError

from cell._errors import CapabilityError, ServiceUnavailable
from cell._types import Actor, CommandOutcome, CommandResult
from web._auth import CallerDep
from web._console import Console, ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, Responses, answer
from web._ports import StopPort

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/cell", tags=["cell"], responses=COMMON_RESPONSES)

REASON_MAX_CHARS = 200
DEFAULT_REASON = "Stop pressed on the console"
# The gateway answers a stop within its acknowledgement timeout (0.5 s) and its ledger write; a
# gateway that has not answered by then is stuck, and the person must hear so, not wait.
STOP_ANSWER_S = 5.0
# The jobs service normally answers in milliseconds; the answer never waits longer than this.
JOBS_TOLD_WAIT_S = 1.0
# Calls already waiting in the background beyond which the jobs service is not asked again: the
# ones waiting will tell it once it answers.
LATE_CALLS_MAX = 16

# What a reason may not hold, as the jobs service and the ledger refuse it too.
_BIDI_CONTROLS = frozenset("\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")


def _check_reason(value: str) -> str:
    if any(unicodedata.category(c) in {"Cc", "Cs"} or c in _BIDI_CONTROLS for c in value):
        raise PydanticCustomError(
            "reason", "reason may not contain control characters or line breaks"
        )
    return value


class CellStopIn(BaseModel):
    """Why the cell is stopped (optional); it goes into the ledger and the job's history."""

    # Fields the API does not know are ignored, never honoured: the person is the session's.
    model_config = ConfigDict(frozen=True, extra="ignore", strict=True)

    reason: Annotated[
        str,
        StringConstraints(strip_whitespace=True, max_length=REASON_MAX_CHARS),
        AfterValidator(_check_reason),
    ] = Field(default="", description=f"Empty: {DEFAULT_REASON!r}.")


class CellStopOut(BaseModel):
    """What the PLC gateway made of the stop, and whether the jobs service heard of it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    accepted: bool = Field(
        description="True when the PLC carried the stop out (the robot stopped, or already was)."
    )
    outcome: CommandOutcome = Field(description="The gateway's outcome (`accepted`, ...).")
    detail: str = Field(description="The gateway's words for it.")
    jobs_told: bool = Field(
        description="True when the jobs service took note in time; false when it did not "
        "answer within 1 s (it is still told when it answers), was down, or refused."
    )
    jobs_detail: str = Field(description="What the jobs service said, or why it was not told.")


_STOP_RESPONSES: Responses = {
    503: answer("The PLC gateway (or the identity service) is down: nothing was stopped."),
    504: answer(
        "The PLC gateway did not answer in time; the stop may still be carried out: look at "
        "the robot."
    ),
}


def _stop_port(console: Console) -> StopPort:
    if console.stop is None:
        raise ServiceUnavailable("this console was started without the stop grant")
    return console.stop


@router.post("/stop", response_model=CellStopOut, responses=_STOP_RESPONSES)
async def stop_cell(
    caller: CallerDep, console: ConsoleDep, body: CellStopIn | None = None
) -> CellStopOut:
    """Stop the cell now: a normal cycle stop through the PLC, not an e-stop.

    Any operator, without the control seat and without confirming. The PLC gateway ledgers it
    with your name; the jobs service is told afterwards (`jobs_told`).
    """
    reason = (body.reason if body is not None else "") or DEFAULT_REASON
    actor = caller.actor
    stopping = _stop_port(console).stop(actor, reason)
    try:
        result = await console.late_calls.answer_within("cell stop", stopping, STOP_ANSWER_S)
    except TimeoutError as err:
        log.warning("cell stop by %s: the PLC gateway did not answer in time", actor.person)
        raise ApiError(
            504,
            f"the PLC gateway did not answer the stop within {STOP_ANSWER_S:g} s; it may still "
            "carry it out: look at the robot, and use the stop at the cell if it still moves",
        ) from err
    jobs_told, jobs_detail = await _tell_jobs(console, actor, reason, result)
    log.log(
        logging.INFO if jobs_told else logging.WARNING,
        "cell stop by %s: %s (%s); jobs service %s: %s",
        actor.person,
        result.outcome.value,
        result.detail,
        "told" if jobs_told else "not told",
        jobs_detail,
    )
    return CellStopOut(
        accepted=result.accepted,
        outcome=result.outcome,
        detail=result.detail,
        jobs_told=jobs_told,
        jobs_detail=jobs_detail,
    )


async def _tell_jobs(
    console: Console, actor: Actor, reason: str, result: CommandResult
) -> tuple[bool, str]:
    """Tell the jobs service the cell was stopped; (told, what it said or why not)."""
    if console.late_calls.pending >= LATE_CALLS_MAX:
        return False, f"{console.late_calls.pending} earlier calls are still unanswered"
    # Told even when the PLC did not confirm the stop: the job then stops asking for cycles,
    # which only ever withholds motion. Its history says what the gateway answered.
    if result.outcome is not CommandOutcome.ACCEPTED:
        reason = f"{reason} (the PLC gateway answered {result.outcome.value})"
    try:
        told = await console.late_calls.answer_within(
            "telling the jobs service of a cell stop",
            console.jobs.cell_stopped(actor, reason),
            JOBS_TOLD_WAIT_S,
        )
    except TimeoutError:
        return False, f"no answer within {JOBS_TOLD_WAIT_S:g} s; it is told when it answers"
    except CapabilityError as err:
        return False, f"unavailable ({err})"
    if not told.ok:
        return False, f"it refused: {told.detail or told.refusal.value}"
    return True, told.detail
