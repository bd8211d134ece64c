"""Cycle leases: the only way an approval turns into commands, and only while it stays valid.

A lease is minted when a request is approved and is bound to it: program P, at most N cycles,
one `run`, an expiry, and a keep-alive its holder must send at least every second. It dies on a
safety trip, a mode change, expiry, revocation, 3 s without keep-alive, a robot fault, or when
the N cycles are done (the service counts CellStatus.cycle_count itself and stops the cycle).
A dead lease refuses every command; when it dies after its run the service sends a normal STOP
through the CellCommand it holds, so a crashed holder never leaves the robot running.

After a safety trip no STOP is sent unless the robot still shows a running program a moment
later: the PLC aborts the program on any safety bit drop by itself (register map, DESIGN
§4.1), so a write would only add traffic during an e-stop, and after a lost link it could not
arrive anyway.
"""

from __future__ import annotations

import asyncio
import enum
import logging
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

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
    RobotMode,
    SafetySnapshot,
)

log = logging.getLogger(__name__)

T = TypeVar("T")
Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
SOURCE_SERVICE = "cell.approval"
_MOVING_MODES = frozenset({RobotMode.RUNNING, RobotMode.HELD})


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
    per_cycle_allowance_s: float = 10.0
    expiry_margin_s: float = 60.0
    trip_grace_s: float = 1.0

    def lifetime_s(self, runs: int, approval_expiry_s: float) -> float:
        """How long a lease for `runs` cycles may live: max(approval expiry, runs x 10 s + 60 s)."""
        return max(approval_expiry_s, runs * self.per_cycle_allowance_s + self.expiry_margin_s)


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
        """Whether a STOP is sent at once when the lease ends after its run."""
        return self not in _STOP_ONLY_IF_MOVING

    @property
    def refusal(self) -> CommandOutcome:
        """The outcome a dead lease answers commands with."""
        return _REFUSALS.get(self, CommandOutcome.REJECTED_NOT_READY)


# The cell stopped by itself (or the PLC aborted): a STOP only if it still moves after a grace.
_STOP_ONLY_IF_MOVING = frozenset(
    {LeaseEnd.SAFETY_TRIP, LeaseEnd.ROBOT_FAULT, LeaseEnd.STOPPED_OUTSIDE}
)
# CommandOutcome has no lease-specific member; these are the nearest in meaning.
_REFUSALS = {
    LeaseEnd.SAFETY_TRIP: CommandOutcome.REJECTED_UNSAFE,
    LeaseEnd.MODE_CHANGE: CommandOutcome.REJECTED_WRONG_MODE,
    LeaseEnd.EXPIRED: CommandOutcome.REJECTED_LATE,
}


def _moving(status: CellStatus) -> bool:
    return status.robot_mode in _MOVING_MODES or status.program_running or status.program_paused


def cell_precondition(safety: SafetySnapshot, status: CellStatus) -> str:
    """Why the cell may not be set moving now (at signing and at run), or "" when it may."""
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
    return ""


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
        approval_expiry_s: float,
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
        lifetime_ns = round(policy.lifetime_s(request.runs, approval_expiry_s) * 1e9)
        self._expires_mono_ns = clock.monotonic_ns() + lifetime_ns
        self._expires_wall_ns = clock.wall_ns() + lifetime_ns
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
            expires_at_ns=self._expires_wall_ns,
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
            expires_at_ns=self._expires_wall_ns,
            holder=holder,
            approver=self._grant.approver,
            cycles_done=self._cycles_done,
            started=self._started,
        )

    # -- commands --------------------------------------------------------------------------

    def _dead_refusal(self) -> CommandResult | None:
        if self._end is None:
            return None
        detail = f"The lease is dead ({self._end_text}); nothing was sent."
        return _refused(self._end.refusal, detail)

    def _precondition(self) -> str:
        return cell_precondition(self._safety.latest, self._status.latest)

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
                self._last_cycle_count = self._status.latest.cycle_count
                self._start_sent = True
                start = await self._send(CommandKind.START)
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
            await self._audit(action, result.outcome.value, {"detail": result.detail})
            return result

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
            if self._start_sent and _moving(self._status.latest):
                async with self._lock:
                    result = await self._send(CommandKind.STOP)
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
                if self._start_sent and (
                    end.always_stops or await self._still_moving_after_grace()
                ):
                    stop = await self._send(CommandKind.STOP)
            await self._audit(
                "approval.lease_died",
                end.value,
                {
                    "reason": self._end_text,
                    "cycles_done": self._cycles_done,
                    "stop_outcome": stop.outcome.value if stop else "not_sent",
                    "stop_detail": stop.detail if stop else "",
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

    async def _still_moving_after_grace(self) -> bool:
        deadline_ns = self._clock.monotonic_ns() + round(self._policy.trip_grace_s * 1e9)
        while _moving(self._status.latest):
            if self._clock.monotonic_ns() >= deadline_ns:
                log.warning("lease %s: the robot still moves after %s", self.lease_id, self._end)
                return True
            await self._clock.sleep(0.05)
        return False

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
            elif self._seen_running and not self._lock.locked():
                return LeaseEnd.STOPPED_OUTSIDE, f"the robot stopped ({status.robot_mode.value})"
        if now_ns >= self._expires_mono_ns:
            return LeaseEnd.EXPIRED, "expired"
        if self._keepalive_deadline_ns is not None and now_ns >= self._keepalive_deadline_ns:
            timeout = self._policy.keepalive_timeout_s
            return LeaseEnd.KEEPALIVE_LOST, f"no keep-alive for {timeout:g} s"
        return None

    def _count_cycles(self, status: CellStatus) -> None:
        count = status.cycle_count
        last = self._last_cycle_count
        if last is not None:
            # A count below the last one means the PLC reset it at START (or it wrapped).
            self._cycles_done += count - last if count >= last else count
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
        deadline = self._expires_mono_ns
        if self._keepalive_deadline_ns is not None:
            deadline = min(deadline, self._keepalive_deadline_ns)
        return max(0.0, (deadline - self._clock.monotonic_ns()) / 1e9)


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

    async def shut_down(self) -> None:
        """End every live lease (the service is stopping), stopping their cycles."""
        await asyncio.gather(*(lease.shut_down() for lease in self.live()))
