"""The control seat's changes in the audit ledger, for the routes, the sweeper and the session
checks alike."""

from __future__ import annotations

import logging

from cell._types import AuditEntryDraft
from web._console import Console
from web._seat import SeatChange

log = logging.getLogger(__name__)


async def record_change(console: Console, change: SeatChange, person: str) -> None:
    """Put a change of holder into the ledger; a ledger outage is logged, the change stands
    (the seat withholds motion, it never causes it)."""
    if console.record is None:
        return
    draft = AuditEntryDraft(
        action=f"seat.{change.how}",
        result="ok",
        person=person,
        parameters={"from": change.from_user, "to": change.to_user},
    )
    try:
        await console.record(draft)
    except Exception:
        log.warning("could not record a control seat change in the ledger", exc_info=True)


async def end_seat_of(console: Console, token: str) -> None:
    """A session ended (logout, expiry): it loses the seat and its place in the queue."""
    holder = console.seat.holder
    change = console.seat.session_ended(token)
    if change is not None and holder is not None:
        await record_change(console, change, holder.username)
