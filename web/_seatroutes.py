"""`/api/seat`: take, ask for, hand over and release the control seat; and `SeatDep`, the check
that routes leading straight to motion run before they relay anything.

Every change of holder goes into the audit ledger with the person, so an auditor can tell who
had control when an approval was signed.
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, Depends

from cell._types import AuditEntryDraft
from web._auth import Caller, CallerDep
from web._console import Console, ConsoleDep
from web._errors import COMMON_RESPONSES, ApiError, Responses, answer
from web._seat import SeatChange, SeatRefusal
from web._seatledger import record_change
from web._seatmodels import SESSION_TAG_CHARS, HandOverIn, MySeatOut, seat_out

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/seat", tags=["control seat"], responses=COMMON_RESPONSES)

# How often idle holders are looked for; the idle limit itself is minutes.
SWEEP_PERIOD_S = 1.0

_REFUSED: Responses = {
    409: answer("Refused: the seat is held by someone else, or you do not hold it.")
}


def _mine(console: Console, caller: Caller) -> MySeatOut:
    seat = seat_out(console.seat, console.clock)
    return MySeatOut(
        **seat.model_dump(),
        you_hold=console.seat.holds(caller.session.token),
        your_session=caller.terminal.rsplit("#", 1)[-1][:SESSION_TAG_CHARS],
    )


async def _settle(
    console: Console, caller: Caller, outcome: SeatChange | SeatRefusal | None
) -> MySeatOut:
    if isinstance(outcome, SeatRefusal):
        holder = console.seat.holder
        who = f" (held by {holder.username})" if holder is not None else ""
        raise ApiError(409, f"{outcome.value}{who}")
    if outcome is not None:
        await record_change(console, outcome, caller.session.username)
    return _mine(console, caller)


@router.get("", response_model=MySeatOut)
async def read_seat(caller: CallerDep, console: ConsoleDep) -> MySeatOut:
    """Who holds the control seat, who asked for it, and whether you hold it."""
    return _mine(console, caller)


@router.post("/take", response_model=MySeatOut, responses=_REFUSED)
async def take_seat(caller: CallerDep, console: ConsoleDep) -> MySeatOut:
    """Take the seat when nobody holds it."""
    outcome = console.seat.take(caller.session.token, caller.session.username, caller.terminal)
    return await _settle(console, caller, outcome)


@router.post("/take-over", response_model=MySeatOut)
async def take_over_seat(caller: CallerDep, console: ConsoleDep) -> MySeatOut:
    """Take the seat from whoever holds it (supervisors)."""
    outcome = console.seat.take(
        caller.session.token, caller.session.username, caller.terminal, take_over=True
    )
    return await _settle(console, caller, outcome)


@router.post("/request", response_model=MySeatOut)
async def ask_for_seat(caller: CallerDep, console: ConsoleDep) -> MySeatOut:
    """Ask the holder for the seat; they see it and may hand it over."""
    return await _settle(
        console, caller, console.seat.ask(caller.session.token, caller.session.username)
    )


@router.post("/hand-over", response_model=MySeatOut, responses=_REFUSED)
async def hand_over_seat(body: HandOverIn, caller: CallerDep, console: ConsoleDep) -> MySeatOut:
    """Give the seat to someone who asked for it (holder only)."""
    return await _settle(console, caller, console.seat.hand_over(caller.session.token, body.to))


@router.post("/release", response_model=MySeatOut, responses=_REFUSED)
async def release_seat(caller: CallerDep, console: ConsoleDep) -> MySeatOut:
    """Give the seat up (holder only)."""
    return await _settle(console, caller, console.seat.release(caller.session.token))


async def _require_seat(caller: CallerDep, console: ConsoleDep) -> None:
    if console.seat.holds(caller.session.token):
        return
    holder = console.seat.holder
    held = f"{holder.username} holds it" if holder is not None else "nobody holds it"
    reason = f"{SeatRefusal.NOT_HOLDER.value} ({held}): take control first"
    if console.record is not None:
        draft = AuditEntryDraft(
            action="web.denied",
            result="refused",
            person=caller.session.username,
            parameters={"reason": reason},
        )
        try:
            await console.record(draft)
        except Exception:
            log.warning("could not record a refused request in the ledger")
    raise ApiError(409, reason)


SeatDep = Depends(_require_seat)
"""Add to a route that leads straight to motion: refused (409) unless the caller holds the seat."""


async def sweep_seat(console: Console) -> None:
    """Release the seat of an idle holder, every `SWEEP_PERIOD_S`, until cancelled."""
    while True:
        await console.clock.sleep(SWEEP_PERIOD_S)
        change = console.seat.expire_idle()
        if change is not None:
            log.info("control seat released: %s was idle", change.from_user)
            await record_change(console, change, change.from_user)
