"""What `/api/seat` answers and accepts, and the `seat` event carries."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field

from cell._clock import Clock
from web._models import wall_time
from web._seat import ControlSeat

# The first characters of a session's digest: the same tag the ledger uses for a login.
SESSION_TAG_CHARS = 12


class _Response(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SeatHolderOut(_Response):
    """Who holds the control seat."""

    user: str
    session: str = Field(description="The holding session's tag (not its token).")
    terminal: str = Field(description="The console's address, as the server saw it.")
    since: datetime | None


class SeatRequestOut(_Response):
    """Someone who asked for the seat."""

    user: str
    session: str
    at: datetime | None


class SeatOut(_Response):
    """The control seat: who holds it and who asked for it, oldest first."""

    holder: SeatHolderOut | None
    requests: list[SeatRequestOut]
    idle_s: float = Field(description="How long a holder may be idle before losing the seat.")


class MySeatOut(SeatOut):
    """The seat, as the calling session sees it."""

    you_hold: bool
    your_session: str


class HandOverIn(BaseModel):
    """Hand the seat to a person who asked for it."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    to: str = Field(min_length=1, max_length=64, description="The user name that asked.")


def seat_out(seat: ControlSeat, clock: Clock) -> SeatOut:
    """The seat for every watcher (the same for all of them)."""

    def wall(monotonic_ns: int | None) -> datetime | None:
        if monotonic_ns is None:
            return None
        return wall_time(clock.wall_ns() - (clock.monotonic_ns() - monotonic_ns))

    holder = seat.holder
    return SeatOut(
        holder=None
        if holder is None
        else SeatHolderOut(
            user=holder.username,
            session=holder.session_key[:SESSION_TAG_CHARS],
            terminal=holder.terminal,
            since=wall_time(holder.since_wall_ns),
        ),
        requests=[
            SeatRequestOut(
                user=request.username,
                session=request.session_key[:SESSION_TAG_CHARS],
                at=wall(request.at_ns),
            )
            for request in seat.requests
        ],
        idle_s=seat.idle_s,
    )
