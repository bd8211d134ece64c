"""When a cycle lease must die, and what it measures to know: its lifetime and keep-alive, and
the cycles its run has done.

A lease dies on a safety trip (an unknown or stale safety state included), a mode change, a
drive problem (the drive state unknown included: fail closed), a robot fault, the robot
stopping by itself, its N cycles done, expiry, or a lost keep-alive. The lifetime comes from
the program's cycle time and does not run while the cycle is held (the expiry moves on by the
time held); the keep-alive deadline starts once the holder has the lease. Cycles are counted
from the PLC's 16-bit cycle counter, which it resets at START, in readings taken after the
START only.
"""

from __future__ import annotations

from cell._clock import Clock
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._types import CellMode, CellStatus, CommandKind, SafetySnapshot
from cell.approval._leaseterms import LeaseEnd
from cell.approval._preconditions import drive_problems

_U16 = 0xFFFF
_U16_HALF = 0x8000


def _moving(status: CellStatus) -> bool:
    return status.moving


class LeaseLifetime:
    """A lease's expiry, time held not counted, and its holder's keep-alive deadline."""

    def __init__(self, clock: Clock, lifetime_ns: int, keepalive_timeout_s: float) -> None:
        self._clock = clock
        self._expires_mono_ns = clock.monotonic_ns() + lifetime_ns
        self._expires_wall_ns = clock.wall_ns() + lifetime_ns
        # While held, the lifetime does not run: the expiry moves on by the time held.
        self._held_since_ns: int | None = None
        self._keepalive_timeout_s = keepalive_timeout_s
        self._keepalive_ns = round(keepalive_timeout_s * 1e9)
        self._keepalive_deadline_ns: int | None = None

    def handed_out(self) -> None:
        """The holder has the lease now: from here on it must keep it alive."""
        if self._keepalive_deadline_ns is None:
            self.touch()

    def touch(self) -> None:
        """The holder lives: the keep-alive deadline starts over."""
        self._keepalive_deadline_ns = self._clock.monotonic_ns() + self._keepalive_ns

    def _held_ns(self) -> int:
        """How long the current hold has lasted; 0 when not held."""
        if self._held_since_ns is None:
            return 0
        return self._clock.monotonic_ns() - self._held_since_ns

    @property
    def held(self) -> bool:
        """Whether the cycle is held (the lifetime is not running)."""
        return self._held_since_ns is not None

    @property
    def expires_at_ns(self) -> int:
        """When the lease expires (wall clock), the current hold counted as if it ended now."""
        return self._expires_wall_ns + self._held_ns()

    def count_held(self, kind: CommandKind) -> None:
        """An accepted HOLD stops the lifetime; an accepted RESUME lets it run on."""
        now_ns = self._clock.monotonic_ns()
        if kind is CommandKind.HOLD and self._held_since_ns is None:
            self._held_since_ns = now_ns
        elif kind is CommandKind.RESUME and self._held_since_ns is not None:
            held_ns = now_ns - self._held_since_ns
            self._expires_mono_ns += held_ns
            self._expires_wall_ns += held_ns
            self._held_since_ns = None

    def verdict(self, now_ns: int) -> tuple[LeaseEnd, str] | None:
        """Whether the lease's time is up at `now_ns` (expired, or no keep-alive), and why."""
        if self._held_since_ns is None and now_ns >= self._expires_mono_ns:
            return LeaseEnd.EXPIRED, "expired"
        if self._keepalive_deadline_ns is not None and now_ns >= self._keepalive_deadline_ns:
            timeout = self._keepalive_timeout_s
            return LeaseEnd.KEEPALIVE_LOST, f"no keep-alive for {timeout:g} s"
        return None

    def until_next_deadline_s(self) -> float:
        """Seconds until the expiry or the keep-alive deadline, whichever comes first."""
        deadlines = []
        if self._held_since_ns is None:
            deadlines.append(self._expires_mono_ns)
        if self._keepalive_deadline_ns is not None:
            deadlines.append(self._keepalive_deadline_ns)
        if not deadlines:
            return 3600.0  # held and not yet handed out: only a reading or an end wakes it
        return max(0.0, (min(deadlines) - self._clock.monotonic_ns()) / 1e9)


class CycleCounter:
    """The cycles a lease's run has done, counted from the PLC's 16-bit cycle counter."""

    def __init__(self) -> None:
        self._done = 0
        self._last_cycle_count: int | None = None
        self._count_from_ns = 0

    @property
    def done(self) -> int:
        """The cycles done so far."""
        return self._done

    def restart(self, from_ns: int) -> None:
        """The PLC resets its counters at START: count from zero, in readings after `from_ns`."""
        self._last_cycle_count = 0
        self._count_from_ns = from_ns

    def count(self, status: CellStatus) -> None:
        """Add the cycles a status reading shows done since the reading before."""
        if not status.known or status.read_at_mono_ns < self._count_from_ns:
            # An unknown reading (zeros) is neither a reset nor a count, and one read before
            # the START took effect still shows the run before this one.
            return
        count = status.cycle_count & _U16
        last = self._last_cycle_count
        if last is not None:
            delta = (count - last) & _U16  # the counter is 16-bit: a wrap still counts
            if delta >= _U16_HALF:
                delta = count  # it went back: the PLC reset it at this lease's START
            self._done += delta
        self._last_cycle_count = count


class LeaseConditions:
    """Watches what one lease is bound to and says when it must die, and why."""

    def __init__(
        self,
        *,
        clock: Clock,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        mode_at_approval: CellMode,
        cycles_allowed: int,
        cycles: CycleCounter,
        lifetime: LeaseLifetime,
        drives: Feed[DriveBoard] | None = None,
    ) -> None:
        self._clock = clock
        self._safety = safety
        self._status = status
        self._mode_at_approval = mode_at_approval
        self._cycles_allowed = cycles_allowed
        self._cycles = cycles
        self._lifetime = lifetime
        self._drives = drives
        self._seen_running = False

    def verdict(self, *, run_accepted: bool, commanding: bool) -> tuple[LeaseEnd, str] | None:
        """Whether the lease must die now, and why.

        `run_accepted`: its run has started the cycle; `commanding`: one of its command
        sequences is under way, so a stopped robot may be its own doing.
        """
        safety = self._safety.latest
        status = self._status.latest
        now_ns = self._clock.monotonic_ns()
        if not safety.ok:
            reasons = ", ".join(reason.value for reason in safety.reasons) or "unknown"
            return LeaseEnd.SAFETY_TRIP, f"safety trip ({reasons})"
        mode_then = self._mode_at_approval
        if safety.mode is not CellMode.AUTO or safety.mode is not mode_then:
            return LeaseEnd.MODE_CHANGE, f"mode changed ({mode_then.value} to {safety.mode.value})"
        if self._drives is not None:
            problems = drive_problems(self._drives.latest)
            if problems:
                return LeaseEnd.DRIVE_PROBLEM, "drive problem: " + "; ".join(problems)
        if run_accepted:
            self._cycles.count(status)
            if self._cycles.done >= self._cycles_allowed:
                return LeaseEnd.CYCLE_LIMIT, f"cycle limit reached ({self._cycles.done} cycles)"
            if status.faulted:
                return LeaseEnd.ROBOT_FAULT, f"robot fault (code {status.robot_fault_code})"
            if _moving(status):
                self._seen_running = True
            elif self._seen_running and status.known and not commanding:
                return LeaseEnd.STOPPED_OUTSIDE, f"the robot stopped ({status.robot_mode.value})"
        return self._lifetime.verdict(now_ns)
