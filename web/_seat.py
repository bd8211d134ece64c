"""The control seat: at most one console session controls the cell at a time; the others watch.

Acts that lead straight to motion (signing an approval, resuming a job, resetting an alarm)
need the seat; asking (creating or starting a job, which waits for approval) and stopping do not.
The seat belongs to a session, not to a user name: the same person logged in at two consoles
holds it at one of them. It is released when its session ends or goes idle, and it lives in the
console process only, so a restarted console starts with the seat free, never with a stale holder.

Pure state on an injected clock; `web._seatroutes` puts it on HTTP and in the ledger.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum

from cell._clock import Clock

# A holder that has not touched the console for this long loses the seat.
DEFAULT_IDLE_S = 300.0


class SeatRefusal(StrEnum):
    """Why a seat action was refused, in the words the console shows."""

    HELD = "the control seat is held by someone else"
    NOT_HOLDER = "you do not hold the control seat"
    NO_REQUEST = "that person has not asked for the control seat"
    SELF = "you cannot hand the seat to yourself"


@dataclass(frozen=True, slots=True)
class SeatHolder:
    """Who holds the seat, from when, and at which console."""

    username: str
    session_key: str
    terminal: str
    since_ns: int
    last_active_ns: int
    # Wall time, for people: "held since 14:02".
    since_wall_ns: int


@dataclass(frozen=True, slots=True)
class SeatRequest:
    """A session that asked for the seat."""

    username: str
    session_key: str
    at_ns: int


@dataclass(frozen=True, slots=True)
class SeatChange:
    """One change of holder, for the ledger: `how` is take, take_over, hand_over, release or
    idle/session_ended (the console released it)."""

    how: str
    from_user: str
    to_user: str


def session_key(token: str) -> str:
    """The seat's name for a session: a digest, so the seat never holds a token."""
    return hashlib.sha256(token.encode()).hexdigest()


class ControlSeat:
    """The seat and who asked for it; every change moves `version` and wakes `wait_changed`."""

    def __init__(self, clock: Clock, idle_s: float = DEFAULT_IDLE_S) -> None:
        if idle_s <= 0:
            raise ValueError(f"idle_s must be positive, got {idle_s}")
        self._clock = clock
        self._idle_ns = int(idle_s * 1e9)
        self._holder: SeatHolder | None = None
        self._requests: dict[str, SeatRequest] = {}
        self._version = 0
        self._changed = asyncio.Event()

    @property
    def holder(self) -> SeatHolder | None:
        """The session holding the seat, or None when it is free."""
        return self._holder

    @property
    def requests(self) -> list[SeatRequest]:
        """Sessions that asked for the seat, oldest first."""
        return sorted(self._requests.values(), key=lambda r: r.at_ns)

    @property
    def idle_s(self) -> float:
        """How long a holder may be idle before the seat is released."""
        return self._idle_ns / 1e9

    @property
    def version(self) -> int:
        """Moves on every change."""
        return self._version

    def holds(self, token: str) -> bool:
        """True when this session holds the seat now."""
        return self._holder is not None and self._holder.session_key == session_key(token)

    def idle_deadline_ns(self) -> int | None:
        """Monotonic time at which the holder loses the seat unless they act; None when free."""
        if self._holder is None:
            return None
        return self._holder.last_active_ns + self._idle_ns

    def take(
        self, token: str, username: str, terminal: str, *, take_over: bool = False
    ) -> SeatChange | SeatRefusal | None:
        """Take the free seat, or take it over from its holder when `take_over` (supervisors).

        None when the session already holds it (nothing changes).
        """
        key = session_key(token)
        holder = self._holder
        if holder is not None and holder.session_key == key:
            self.touch(token)
            return None
        if holder is not None and not take_over:
            return SeatRefusal.HELD
        how = "take" if holder is None else "take_over"
        return self._seat(key, username, terminal, how)

    def ask(self, token: str, username: str) -> SeatRefusal | None:
        """Ask the holder for the seat; asking twice keeps the first place in the queue."""
        key = session_key(token)
        if self._holder is not None and self._holder.session_key == key:
            return None
        if key not in self._requests:
            self._requests[key] = SeatRequest(username, key, self._clock.monotonic_ns())
            self._bump()
        return None

    def hand_over(
        self, token: str, to_username: str, to_terminal: str = ""
    ) -> SeatChange | SeatRefusal:
        """The holder gives the seat to the oldest session of `to_username` that asked for it."""
        if not self.holds(token):
            return SeatRefusal.NOT_HOLDER
        assert self._holder is not None
        wanted = [r for r in self.requests if r.username == to_username]
        if not wanted:
            return SeatRefusal.NO_REQUEST
        if wanted[0].session_key == self._holder.session_key:
            return SeatRefusal.SELF
        return self._seat(wanted[0].session_key, to_username, to_terminal, "hand_over")

    def release(self, token: str) -> SeatChange | SeatRefusal:
        """The holder gives the seat up."""
        if not self.holds(token):
            return SeatRefusal.NOT_HOLDER
        return self._free("release")

    def touch(self, token: str) -> None:
        """The session did something: the holder's idle time starts again."""
        holder = self._holder
        if holder is not None and holder.session_key == session_key(token):
            now = self._clock.monotonic_ns()
            self._holder = SeatHolder(
                holder.username,
                holder.session_key,
                holder.terminal,
                holder.since_ns,
                now,
                holder.since_wall_ns,
            )

    def session_ended(self, token: str) -> SeatChange | None:
        """The session logged out or expired: it loses the seat and its place in the queue."""
        key = session_key(token)
        if self._requests.pop(key, None) is not None:
            self._bump()
        if self._holder is not None and self._holder.session_key == key:
            return self._free("session_ended")
        return None

    def forget_sessions(self, keys: Iterable[str]) -> SeatChange | None:
        """Drop ended sessions by key (as `session_ended`, for the periodic sweep)."""
        change: SeatChange | None = None
        for key in keys:
            if self._requests.pop(key, None) is not None:
                self._bump()
            if self._holder is not None and self._holder.session_key == key:
                change = self._free("session_ended")
        return change

    def expire_idle(self) -> SeatChange | None:
        """Release the seat when its holder has been idle too long."""
        deadline = self.idle_deadline_ns()
        if deadline is not None and self._clock.monotonic_ns() >= deadline:
            return self._free("idle")
        return None

    async def wait_changed(self, seen: int, timeout_s: float) -> bool:
        """Wait until `version` differs from `seen`; False on timeout."""
        try:
            async with asyncio.timeout(timeout_s):
                while self._version == seen:
                    await self._changed.wait()
        except TimeoutError:
            return False
        return True

    def _seat(self, key: str, username: str, terminal: str, how: str) -> SeatChange:
        before = "" if self._holder is None else self._holder.username
        now = self._clock.monotonic_ns()
        self._holder = SeatHolder(username, key, terminal, now, now, self._clock.wall_ns())
        self._requests.pop(key, None)
        self._bump()
        return SeatChange(how, before, username)

    def _free(self, how: str) -> SeatChange:
        assert self._holder is not None
        before = self._holder.username
        self._holder = None
        self._bump()
        return SeatChange(how, before, "")

    def _bump(self) -> None:
        self._version += 1
        changed, self._changed = self._changed, asyncio.Event()
        changed.set()
