"""Cycle leases: the only way an approval turns into commands, and only while it stays valid.

A lease is minted when a request is approved and is bound to it: program P, at most N cycles,
one `run`, a lifetime from the program's cycle time (N x cycle x margin + an allowance, time
held not counted), and a keep-alive its holder must send at least every second. It dies on a
safety trip (an unknown or stale safety state included), a mode change, expiry, revocation,
3 s without keep-alive, a robot fault, or when the N cycles are done (the service counts
CellStatus.cycle_count itself and stops the cycle). A dead lease refuses every command.

When a lease that has touched the PLC dies, the service sends a normal STOP through the
CellCommand it holds unless the PLC positively reports the robot stopped: data that is fresh
and trusted, showing no program running. Unknown is never "not moving": a stale, corrupt or
missing status gets a stop at once. Only where the PLC stops the robot by itself (a safety trip
on trusted data, a robot fault, a mode change) does the service first give the status a
moment to show it, so an e-stop does not also bring a STOP write. A lease that expires in the
middle of a cycle lets that cycle finish first when its program allows it (`stop_at_cycle_end`),
and says which it did in the ledger.
"""

from __future__ import annotations

import asyncio
import dataclasses
import enum
import logging
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import ApprovalRecord, LeaseInfo, LeaseState
from cell._clock import Clock
from cell._feed import Feed
from cell._types import (
    Actor,
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
    SafetySnapshot,
)

log = logging.getLogger(__name__)

T = TypeVar("T")
Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
SOURCE_SERVICE = "cell.approval"
_U16 = 0xFFFF
_U16_HALF = 0x8000


class CommandPort(Protocol):
    """Where a lease sends its commands: `cell.CellCommandClient` in production."""

    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        """Carry out one command; the gateway checks the frame again."""
        ...


class TaskSpawner(Protocol):
    """Anything that starts tasks it owns (the approval service's TaskGroup)."""

    def create_task(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        """Start a task."""
        ...


class ExecutionLog(Protocol):
    """The approval's durable state machine, as a lease drives it."""

    async def begin_execution(self, approval_id: str) -> str:
        """Move approved -> executing durably; "" when done, else why not."""
        ...

    async def end_execution(
        self, approval_id: str, *, started: bool, succeeded: bool, cancelled: bool, reason: str
    ) -> None:
        """Record how the approval ended: executed, failed or cancelled."""
        ...


@dataclass(frozen=True, slots=True)
class LeasePolicy:
    """Timing of leases and of the frames they send."""

    keepalive_timeout_s: float = 3.0
    frame_deadline_s: float = 2.0
    # A cycle may take this much longer than the program says (speed override, waits for parts).
    cycle_margin: float = 1.5
    # Added once: selecting, starting, the first part arriving.
    allowance_s: float = 60.0
    trip_grace_s: float = 1.0
    # How long a stop through the gateway may take before its fate is called unknown.
    stop_timeout_s: float = 3.0

    def lifetime_s(self, runs: int, cycle_s: float) -> float:
        """How long a lease for `runs` cycles of `cycle_s` may live, time held not counted."""
        return runs * cycle_s * self.cycle_margin + self.allowance_s


@dataclass(frozen=True, slots=True)
class ProgramTiming:
    """What a lease needs to know of its program."""

    cycle_s: float = 10.0
    # A lease that expires mid-cycle lets the cycle finish (the program can stop cleanly only
    # between cycles); otherwise it stops at once.
    stop_at_cycle_end: bool = False


class LeaseEnd(enum.Enum):
    """Why a lease stopped granting anything."""

    SAFETY_TRIP = "safety_trip"
    MODE_CHANGE = "mode_change"
    EXPIRED = "expired"
    REVOKED = "revoked"
    KEEPALIVE_LOST = "keepalive_lost"
    CYCLE_LIMIT = "cycle_limit"
    ROBOT_FAULT = "robot_fault"
    STOPPED_OUTSIDE = "stopped_outside"
    FINISHED = "finished"
    COMMAND_FAILED = "command_failed"
    CANCELLED = "cancelled"
    SERVICE_STOPPING = "service_stopping"

    @property
    def always_stops(self) -> bool:
        """Whether a STOP is sent when the lease ends after its run, whatever the status says."""
        return self in _ALWAYS_STOP

    @property
    def plc_stops_by_itself(self) -> bool:
        """Whether the PLC stops the robot on this cause by itself (so a moment is waited)."""
        return self in _PLC_STOPS_BY_ITSELF

    @property
    def refusal(self) -> CommandOutcome:
        """The outcome a dead lease answers commands with."""
        return _REFUSALS.get(self, CommandOutcome.REJECTED_NOT_READY)


# The PLC stops the robot by itself on these: the status gets a moment to show it (when it can
# be trusted) before a STOP is sent.
_PLC_STOPS_BY_ITSELF = frozenset(
    {LeaseEnd.SAFETY_TRIP, LeaseEnd.ROBOT_FAULT, LeaseEnd.STOPPED_OUTSIDE, LeaseEnd.MODE_CHANGE}
)
# The holder asked for the cycle to end, or the count is reached: stopped in any case.
# A command whose fate is unknown (the gateway died mid-call) counts as having moved the robot.
_ALWAYS_STOP = frozenset({LeaseEnd.FINISHED, LeaseEnd.CYCLE_LIMIT, LeaseEnd.COMMAND_FAILED})
# CommandOutcome has no lease-specific member; these are the nearest in meaning.
_REFUSALS = {
    LeaseEnd.SAFETY_TRIP: CommandOutcome.REJECTED_UNSAFE,
    LeaseEnd.MODE_CHANGE: CommandOutcome.REJECTED_WRONG_MODE,
    LeaseEnd.EXPIRED: CommandOutcome.REJECTED_LATE,
}


def _moving(status: CellStatus) -> bool:
    return status.moving


def positively_stopped(safety: SafetySnapshot, status: CellStatus, since_ns: int = 0) -> bool:
    """Whether the PLC's data, fresh and trusted, shows the robot running no program, in a
    status read at or after `since_ns` (CLOCK_MONOTONIC)."""
    return (
        safety.data_trusted
        and status.known
        and status.link_up
        and not status.moving
        and status.read_at_mono_ns >= since_ns
    )


def alarm_precondition(alarms: ActiveAlarms | None) -> str:
    """Why the alarms forbid setting the cell moving now, or "" when they do not.

    A latched alarm holds the cell until a person resets it (DESIGN §7, §8), whatever the PLC
    says: an e-stop released and reset at the cell still needs its alarm reset in the console,
    as the record that someone looked. Unknown (the alarms service not reachable) holds too.
    """
    if alarms is None:
        return "the alarm state is unknown (the alarms service cannot be reached)"
    latched = [alarm for alarm in alarms if alarm.latched]
    if not latched:
        return ""
    named = "; ".join(f"{alarm.text} ({alarm.key})" for alarm in latched)
    return f"a latched alarm is not reset: {named}; reset it on the Alarms page first"


def cell_precondition(
    safety: SafetySnapshot, status: CellStatus, alarms: ActiveAlarms | None = ()
) -> str:
    """Why the cell may not be set moving now (at request, signing and run), or "" when it
    may."""
    if not safety.ok:
        reasons = "; ".join(reason.text for reason in safety.reasons) or "unknown"
        return f"safety is not ok ({reasons})"
    if safety.mode is not CellMode.AUTO:
        return f"the cell is in {safety.mode.value}, not auto"
    if not status.link_up:
        return "no cell status from the PLC"
    if not status.cmd_enabled:
        return "remote commands are not enabled at the robot (CMD_ENABLED)"
    if status.faulted:
        return f"the robot is faulted (code {status.robot_fault_code})"
    return alarm_precondition(alarms)


def fault_reset_precondition(
    safety: SafetySnapshot, status: CellStatus, alarms: ActiveAlarms | None = ()
) -> str:
    """Why a robot fault may not be reset now, or "": a fault to reset, on a safe cell in auto.

    A fault reset clears the robot controller's fault only; it never touches the safety PLC,
    whose latch only the physical reset button at the cell clears.
    """
    if not safety.ok:
        reasons = "; ".join(reason.text for reason in safety.reasons) or "unknown"
        return f"safety is not ok ({reasons})"
    if safety.mode is not CellMode.AUTO:
        return f"the cell is in {safety.mode.value}, not auto"
    if not status.link_up or not status.known:
        return "no trusted cell status from the PLC"
    if not status.faulted:
        return "the robot reports no fault to reset"
    if status.moving:
        return f"the robot is {status.robot_mode.value}"
    return alarm_precondition(alarms)


def _refused(outcome: CommandOutcome, detail: str) -> CommandResult:
    return CommandResult(outcome, detail)


class FrameIssuer:
    """Builds CommandFrames whose seq is strictly increasing, also across restarts.

    Sequence numbers are reserved durably in blocks (`reserve(count)` returns the first of a
    block the database has committed), so a restart continues above anything ever sent.
    """

    def __init__(
        self,
        clock: Clock,
        reserve: Callable[[int], int],
        *,
        deadline_s: float = 2.0,
        block: int = 64,
    ) -> None:
        self._clock = clock
        self._reserve = reserve
        self._deadline_ns = round(deadline_s * 1e9)
        self._block = block
        self._next = 0
        self._limit = 0

    def _seq(self) -> int:
        if self._next >= self._limit:
            self._next = self._reserve(self._block)
            self._limit = self._next + self._block
        seq = self._next
        self._next += 1
        return seq

    def renewed(self, frame: CommandFrame) -> CommandFrame:
        """The same command decided again now: a new seq and times, nothing else changed."""
        now_ns = self._clock.monotonic_ns()
        return dataclasses.replace(
            frame, seq=self._seq(), issued_ns=now_ns, deadline_ns=now_ns + self._deadline_ns
        )

    def frame(
        self,
        person: str,
        terminal: str,
        approval_id: str,
        safety: SafetySnapshot,
        mode: CellMode = CellMode.AUTO,
    ) -> CommandFrame:
        """A frame issued now, due within the deadline, on the given safety snapshot."""
        now_ns = self._clock.monotonic_ns()
        return CommandFrame(
            seq=self._seq(),
            issued_ns=now_ns,
            deadline_ns=now_ns + self._deadline_ns,
            mode=mode,
            source=Actor(service=SOURCE_SERVICE, person=person, terminal=terminal),
            approval_id=approval_id,
            safety_revision=safety.revision,
        )


@dataclass(frozen=True, slots=True)
class LeaseGrantInfo:
    """Who approved a lease and for what; fixed when it is minted."""

    lease_id: str
    record: ApprovalRecord
    approver: str
    approver_terminal: str
    mode_at_approval: CellMode


class CycleLease:
    """One lease: at most one run of the approved program, for at most N cycles."""

    def __init__(
        self,
        grant: LeaseGrantInfo,
        *,
        clock: Clock,
        port: CommandPort,
        frames: FrameIssuer,
        safety: Feed[SafetySnapshot],
        status: Feed[CellStatus],
        record: Recorder,
        execution: ExecutionLog,
        policy: LeasePolicy,
        timing: ProgramTiming | None = None,
        alarms: Feed[ActiveAlarms | None] | None = None,
    ) -> None:
        self._grant = grant
        self._clock = clock
        self._port = port
        self._frames = frames
        self._safety = safety
        self._status = status
        self._record = record
        self._execution = execution
        self._policy = policy
        request = grant.record.request
        self.lease_id = grant.lease_id
        self.approval_id = grant.record.approval_id
        self.program = request.program
        self.cycles_allowed = request.runs
        self._timing = timing or ProgramTiming()
        self._alarms = alarms
        lifetime_ns = round(policy.lifetime_s(request.runs, self._timing.cycle_s) * 1e9)
        self._expires_mono_ns = clock.monotonic_ns() + lifetime_ns
        self._expires_wall_ns = clock.wall_ns() + lifetime_ns
        # While held, the lifetime does not run: the expiry moves on by the time held.
        self._held_since_ns: int | None = None
        self._stop_note = ""
        self._last_command_ns = 0
        self._keepalive_ns = round(policy.keepalive_timeout_s * 1e9)
        self._keepalive_deadline_ns: int | None = None
        self._lock = asyncio.Lock()  # one command sequence at a time; a STOP comes after a run
        self._ended = asyncio.Event()
        self._wound_down = asyncio.Event()
        self._end: LeaseEnd | None = None
        self._end_text = ""
        self._started = False  # run() got past begin_execution
        self._start_sent = False  # START went to the gateway (it may run even if not acked)
        self._run_accepted = False
        self._seen_running = False
        self._cycles_done = 0
        self._last_cycle_count: int | None = None
        self._count_from_ns = 0

    # -- what the holder sees --------------------------------------------------------------

    @property
    def alive(self) -> bool:
        """Whether the lease still grants anything."""
        return self._end is None

    @property
    def ended(self) -> LeaseEnd | None:
        """Why the lease ended; None while it lives."""
        return self._end

    def handed_out(self) -> None:
        """The holder has the lease now: from here on it must keep it alive."""
        if self._keepalive_deadline_ns is None:
            self._touch()

    def _touch(self) -> None:
        self._keepalive_deadline_ns = self._clock.monotonic_ns() + self._keepalive_ns

    def _held_ns(self) -> int:
        """How long the current hold has lasted; 0 when not held."""
        if self._held_since_ns is None:
            return 0
        return self._clock.monotonic_ns() - self._held_since_ns

    @property
    def covers_motion(self) -> bool:
        """Whether motion of the cell is this lease's: its run began and it has not wound down."""
        return self._started and not self._wound_down.is_set()

    @property
    def held(self) -> bool:
        """Whether the cycle is held through this lease (its lifetime is not running)."""
        return self._held_since_ns is not None

    async def keep_alive(self) -> bool:
        """The holder lives; False once the lease is dead."""
        if not self.alive:
            return False
        self._touch()
        return True

    async def state(self) -> LeaseState:
        """Whether the lease still grants anything, and why not."""
        return LeaseState(
            alive=self.alive,
            reason=self._end_text or ("running" if self._run_accepted else "ready to run"),
            cycles_allowed=self.cycles_allowed,
            expires_at_ns=self._expires_wall_ns + self._held_ns(),
            cycles_done=self._cycles_done,
            started=self._started,
            lease_id=self.lease_id,
            approval_id=self.approval_id,
        )

    def info(self) -> LeaseInfo:
        """The lease as the desk lists it."""
        requester = self._grant.record.request.requester
        holder = requester.service + (f" (for {requester.person})" if requester.person else "")
        return LeaseInfo(
            lease_id=self.lease_id,
            approval_id=self.approval_id,
            program=self.program,
            cycles_allowed=self.cycles_allowed,
            expires_at_ns=self._expires_wall_ns + self._held_ns(),
            holder=holder,
            approver=self._grant.approver,
            cycles_done=self._cycles_done,
            started=self._started,
            held=self.held,
        )

    # -- commands --------------------------------------------------------------------------

    def _dead_refusal(self) -> CommandResult | None:
        if self._end is None:
            return None
        detail = f"The lease is dead ({self._end_text}); nothing was sent."
        return _refused(self._end.refusal, detail)

    def _precondition(self) -> str:
        alarms = self._alarms.latest if self._alarms is not None else ()
        return cell_precondition(self._safety.latest, self._status.latest, alarms)

    async def _send(self, kind: CommandKind, program: int | None = None) -> CommandResult:
        safety = self._safety.latest
        mode = CellMode.AUTO if kind is not CommandKind.STOP else safety.mode
        if mode is CellMode.UNKNOWN:
            mode = CellMode.AUTO  # the gateway checks no mode for a stop
        frame = self._frames.frame(
            self._grant.approver, self._grant.approver_terminal, self.approval_id, safety, mode
        )
        try:
            return await self._port.execute(kind, frame, program)
        except Exception as err:  # the gateway died mid-call: the command's fate is unknown
            log.error("%s for lease %s failed: %s", kind.value, self.lease_id, err)
            return CommandResult(
                CommandOutcome.LINK_DOWN,
                f"The PLC gateway could not be reached for {kind.value} ({err}); the PLC may or "
                "may not have carried it out.",
            )
        finally:
            # Only a status read after this is evidence of what the command did.
            self._last_command_ns = self._clock.monotonic_ns()

    async def run(self) -> CommandResult:
        """Select the approved program and start it; at most once per lease."""
        outcome, ended_it = await self._run_once()
        if ended_it:
            await self._wind_down()
        return outcome

    async def _run_once(self) -> tuple[CommandResult, bool]:
        """The run itself; also whether it ended the lease (the caller then winds it down)."""
        async with self._lock:
            if self.alive:
                self._touch()
            if self._started:
                detail = "This lease has already run; another run needs a new approval."
                return _refused(CommandOutcome.REJECTED_REPLAYED, detail), False
            dead = self._dead_refusal()
            if dead is not None:
                return dead, False
            why_not = self._precondition()
            if why_not:
                detail = f"Not run: {why_not}. The lease stays valid; nothing was sent."
                return _refused(CommandOutcome.REJECTED_NOT_READY, detail), False
            why_not = await self._execution.begin_execution(self.approval_id)
            if why_not:
                refused = _refused(CommandOutcome.INVALID, f"Not run: {why_not}; nothing was sent.")
                return refused, self._finish_now(LeaseEnd.CANCELLED, why_not)
            self._started = True
            select = await self._send(CommandKind.SELECT_PROGRAM, self.program)
            start: CommandResult | None = None
            if select.accepted and self.alive:
                self._start_sent = True
                start = await self._send(CommandKind.START)
                # The PLC resets its counters at START: count from zero, in readings after it.
                self._last_cycle_count = 0
                self._count_from_ns = self._last_command_ns
            outcome = start or select
            if start is None and select.accepted:
                outcome = _refused(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"The program was selected but not started: the lease died ({self._end_text}).",
                )
            self._run_accepted = outcome.accepted
            await self._audit(
                "approval.lease_run",
                outcome.outcome.value,
                {
                    "select_outcome": select.outcome.value,
                    "select_detail": select.detail,
                    "start_outcome": start.outcome.value if start else "not_sent",
                    "start_detail": start.detail if start else "",
                },
            )
        if outcome.accepted:
            return outcome, False
        return outcome, self._finish_now(
            LeaseEnd.COMMAND_FAILED, f"the run failed: {outcome.detail}"
        )

    async def hold(self) -> CommandResult:
        """Hold the running cycle."""
        return await self._while_running(CommandKind.HOLD, "approval.lease_hold")

    async def resume(self) -> CommandResult:
        """Resume a held cycle; only while the lease lives and after its run."""
        return await self._while_running(CommandKind.RESUME, "approval.lease_resume")

    async def _while_running(self, kind: CommandKind, action: str) -> CommandResult:
        async with self._lock:
            dead = self._dead_refusal()
            if dead is not None:
                return dead
            self._touch()
            if not self._run_accepted:
                return _refused(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"The lease has not run; {kind.value} needs a running cycle. Nothing was sent.",
                )
            if kind is CommandKind.RESUME:
                why_not = self._precondition()
                if why_not:
                    return _refused(
                        CommandOutcome.REJECTED_NOT_READY, f"Not resumed: {why_not}; nothing sent."
                    )
            result = await self._send(kind)
            if result.accepted:
                self._count_held(kind)
            await self._audit(action, result.outcome.value, {"detail": result.detail})
            return result

    def _count_held(self, kind: CommandKind) -> None:
        now_ns = self._clock.monotonic_ns()
        if kind is CommandKind.HOLD and self._held_since_ns is None:
            self._held_since_ns = now_ns
        elif kind is CommandKind.RESUME and self._held_since_ns is not None:
            held_ns = now_ns - self._held_since_ns
            self._expires_mono_ns += held_ns
            self._expires_wall_ns += held_ns
            self._held_since_ns = None

    async def finish(self) -> CommandResult:
        """Stop the cycle and end the lease; on a dead lease, stop only what still moves."""
        if self._finish_now(LeaseEnd.FINISHED, "finished by its holder"):
            result = await self._wind_down()
        else:
            await self._wound_down.wait()
            result = CommandResult(
                CommandOutcome.ACCEPTED,
                f"The lease had already ended ({self._end_text}); nothing more was sent.",
            )
            if self._start_sent and not self._positively_stopped():
                async with self._lock:
                    result = await self._send_stop()
        await self._audit("approval.lease_finish", result.outcome.value, {"detail": result.detail})
        return result

    async def revoke(self, by: str, comment: str) -> CommandResult:
        """End the lease on a person's word; the cycle is stopped if it runs."""
        text = f"revoked by {by}" + (f": {comment}" if comment else "")
        return await self.end(LeaseEnd.REVOKED, text)

    async def end(self, end: LeaseEnd, text: str) -> CommandResult:
        """End the lease for `end`; the cycle is stopped as that ending requires."""
        if not self._finish_now(end, text):
            return CommandResult(
                CommandOutcome.ACCEPTED, f"The lease had already ended ({self._end_text})."
            )
        return await self._wind_down()

    async def shut_down(self) -> None:
        """The approval service is stopping: a lease cannot outlive it."""
        if self._finish_now(LeaseEnd.SERVICE_STOPPING, "the approval service stopped"):
            await self._wind_down()

    # -- ending ----------------------------------------------------------------------------

    def _finish_now(self, end: LeaseEnd, text: str) -> bool:
        """Mark the lease dead at once (no await); True for the call that ended it."""
        if self._end is not None:
            return False
        self._end = end
        self._end_text = text
        self._ended.set()
        log.info("lease %s ended: %s", self.lease_id, text)
        return True

    async def _wind_down(self) -> CommandResult:
        """Stop the cycle as the ending requires, record it, and settle the approval."""
        end = self._end
        assert end is not None
        stop: CommandResult | None = None
        try:
            async with self._lock:
                if self._start_sent and await self._stop_needed(end):
                    stop = await self._send_stop()
            await self._audit(
                "approval.lease_died",
                end.value,
                {
                    "reason": self._end_text,
                    "cycles_done": self._cycles_done,
                    "stop_outcome": stop.outcome.value if stop else "not_sent",
                    "stop_detail": stop.detail if stop else "",
                    "stop_when": self._stop_note,
                },
            )
            summary = f"{self._end_text} after {self._cycles_done} of {self.cycles_allowed} cycles"
            await self._execution.end_execution(
                self.approval_id,
                started=self._started,
                succeeded=self._run_accepted,
                cancelled=end in (LeaseEnd.CANCELLED, LeaseEnd.FINISHED) and not self._started,
                reason=summary if self._started else self._end_text,
            )
        finally:
            self._wound_down.set()
        if stop is not None:
            return stop
        return CommandResult(CommandOutcome.ACCEPTED, f"The lease ended ({self._end_text}).")

    async def _stop_needed(self, end: LeaseEnd) -> bool:
        """Whether a STOP must go out now that the lease has ended (called holding the lock).

        Sets `_stop_note` to what the ledger entry says about when and why.
        """
        if end.always_stops:
            self._stop_note = "at once"
            return True
        if self._positively_stopped():
            self._stop_note = "not needed: the PLC reports the robot stopped"
            return False
        if end is LeaseEnd.EXPIRED and self._timing.stop_at_cycle_end and self._run_accepted:
            if await self._cycle_ended():
                self._stop_note = "at the end of its cycle (the program stops between cycles)"
            else:
                self._stop_note = "at once: the cycle did not end in time"
            return not self._positively_stopped()
        if end.plc_stops_by_itself and self._trusted_now():
            if await self._stopped_within_grace():
                self._stop_note = "not needed: the PLC stopped the robot itself"
                return False
            self._stop_note = f"the robot still moved {self._policy.trip_grace_s:g} s later"
            return True
        self._stop_note = (
            "at once" if self._trusted_now() else "at once: the PLC's state cannot be trusted"
        )
        return True

    def _trusted_now(self) -> bool:
        return self._safety.latest.data_trusted and self._status.latest.known

    def _positively_stopped(self) -> bool:
        return positively_stopped(self._safety.latest, self._status.latest, self._last_command_ns)

    async def _stopped_within_grace(self) -> bool:
        deadline_ns = self._clock.monotonic_ns() + round(self._policy.trip_grace_s * 1e9)
        while not self._positively_stopped():
            if not self._trusted_now() or self._clock.monotonic_ns() >= deadline_ns:
                log.warning("lease %s: the robot still moves after %s", self.lease_id, self._end)
                return False
            await self._clock.sleep(0.02)
        return True

    async def _cycle_ended(self) -> bool:
        """Wait (bounded by one cycle with its margin) for the cycle under way to end."""
        start_count = self._status.latest.cycle_count
        limit_s = self._timing.cycle_s * self._policy.cycle_margin
        deadline_ns = self._clock.monotonic_ns() + round(limit_s * 1e9)
        while self._clock.monotonic_ns() < deadline_ns:
            status = self._status.latest
            if not self._trusted_now() or not status.moving:
                return False
            if status.cycle_count != start_count:
                self._count_cycles(status)
                return True
            await self._clock.sleep(0.02)
        return False

    async def _send_stop(self) -> CommandResult:
        """A STOP with a fresh frame, bounded in time: a frozen gateway must not hold the lease."""
        try:
            return await asyncio.wait_for(
                self._send(CommandKind.STOP), timeout=self._policy.stop_timeout_s
            )
        except TimeoutError:
            log.error(
                "lease %s: no answer to the stop within %g s",
                self.lease_id,
                self._policy.stop_timeout_s,
            )
            return CommandResult(
                CommandOutcome.ACK_TIMEOUT,
                f"The PLC gateway did not answer the stop within {self._policy.stop_timeout_s:g} "
                "s; the PLC stops the cycle itself when the supervisor heartbeat stops.",
            )

    async def _audit(self, action: str, result: str, parameters: dict[str, object]) -> None:
        safety = self._safety.latest
        try:
            await self._record(
                AuditEntryDraft(
                    action=action,
                    result=result,
                    person=self._grant.approver,
                    parameters={
                        "lease_id": self.lease_id,
                        "program": self.program,
                        "cycles_allowed": self.cycles_allowed,
                    }
                    | parameters,
                    cell_mode=safety.mode.value,
                    safety_revision=safety.revision,
                    approval_id=self.approval_id,
                )
            )
        except Exception as err:  # the gateway recorded the commands themselves
            log.error("ledger entry %s of lease %s failed: %s", action, self.lease_id, err)

    # -- the watcher -----------------------------------------------------------------------

    def _verdict(self) -> tuple[LeaseEnd, str] | None:
        """Whether the lease must die now, and why."""
        safety = self._safety.latest
        status = self._status.latest
        now_ns = self._clock.monotonic_ns()
        if not safety.ok:
            reasons = ", ".join(reason.value for reason in safety.reasons) or "unknown"
            return LeaseEnd.SAFETY_TRIP, f"safety trip ({reasons})"
        mode_then = self._grant.mode_at_approval
        if safety.mode is not CellMode.AUTO or safety.mode is not mode_then:
            return LeaseEnd.MODE_CHANGE, f"mode changed ({mode_then.value} to {safety.mode.value})"
        if self._run_accepted:
            self._count_cycles(status)
            if self._cycles_done >= self.cycles_allowed:
                return LeaseEnd.CYCLE_LIMIT, f"cycle limit reached ({self._cycles_done} cycles)"
            if status.faulted:
                return LeaseEnd.ROBOT_FAULT, f"robot fault (code {status.robot_fault_code})"
            if _moving(status):
                self._seen_running = True
            elif self._seen_running and status.known and not self._lock.locked():
                return LeaseEnd.STOPPED_OUTSIDE, f"the robot stopped ({status.robot_mode.value})"
        if self._held_since_ns is None and now_ns >= self._expires_mono_ns:
            return LeaseEnd.EXPIRED, "expired"
        if self._keepalive_deadline_ns is not None and now_ns >= self._keepalive_deadline_ns:
            timeout = self._policy.keepalive_timeout_s
            return LeaseEnd.KEEPALIVE_LOST, f"no keep-alive for {timeout:g} s"
        return None

    def _count_cycles(self, status: CellStatus) -> None:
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
            self._cycles_done += delta
        self._last_cycle_count = count

    async def watch(self) -> None:
        """Watch safety, mode, cycles and time until the lease dies; then wind it down."""
        safety_updates = aiter(self._safety.follow())
        status_updates = aiter(self._status.follow())
        waits: dict[str, asyncio.Future[Any]] = {}
        try:
            while self.alive:
                verdict = self._verdict()
                if verdict is not None:
                    if self._finish_now(*verdict):
                        await self._wind_down()
                    break
                if "safety" not in waits:
                    waits["safety"] = asyncio.ensure_future(anext(safety_updates))
                if "status" not in waits:
                    waits["status"] = asyncio.ensure_future(anext(status_updates))
                if "ended" not in waits:
                    waits["ended"] = asyncio.ensure_future(self._ended.wait())
                timer = asyncio.ensure_future(self._clock.sleep(self._until_next_deadline_s()))
                try:
                    await asyncio.wait([*waits.values(), timer], return_when="FIRST_COMPLETED")
                finally:
                    timer.cancel()
                for name in [name for name, wait in waits.items() if wait.done()]:
                    waits.pop(name).result()
        finally:
            # Cancelling a pending `anext` also closes its feed follower.
            for wait in waits.values():
                wait.cancel()

    def _until_next_deadline_s(self) -> float:
        deadlines = []
        if self._held_since_ns is None:
            deadlines.append(self._expires_mono_ns)
        if self._keepalive_deadline_ns is not None:
            deadlines.append(self._keepalive_deadline_ns)
        if not deadlines:
            return 3600.0  # held and not yet handed out: only a reading or an end wakes it
        return max(0.0, (min(deadlines) - self._clock.monotonic_ns()) / 1e9)


class LeaseRegistry:
    """The leases of this service: live ones, and recently ended ones for their holders."""

    def __init__(self, spawn: TaskSpawner, keep_ended: int = 100) -> None:
        self._spawn = spawn
        self._by_id: dict[str, CycleLease] = {}
        self._keep_ended = keep_ended

    def add(self, lease: CycleLease) -> None:
        """Track a new lease and start its watcher."""
        self._by_id[lease.lease_id] = lease
        self._spawn.create_task(lease.watch())
        ended = [lease for lease in self._by_id.values() if not lease.alive]
        for old in ended[: max(0, len(ended) - self._keep_ended)]:
            del self._by_id[old.lease_id]

    def get(self, lease_id: str) -> CycleLease | None:
        """A lease by id."""
        return self._by_id.get(lease_id)

    def for_approval(self, approval_id: str) -> CycleLease | None:
        """The lease minted for an approval."""
        for lease in self._by_id.values():
            if lease.approval_id == approval_id:
                return lease
        return None

    def live(self) -> list[CycleLease]:
        """The leases in force."""
        return [lease for lease in self._by_id.values() if lease.alive]

    def covers_motion(self) -> bool:
        """Whether some lease's run is under way (or still winding down)."""
        return any(lease.covers_motion for lease in self._by_id.values())

    async def shut_down(self) -> None:
        """End every live lease (the service is stopping), stopping their cycles."""
        await asyncio.gather(*(lease.shut_down() for lease in self.live()))
