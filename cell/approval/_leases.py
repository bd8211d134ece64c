"""Cycle leases: the only way an approval turns into commands, and only while it stays valid.

A lease is minted when a request is approved and is bound to it: program P, at most N cycles,
one `run`, a lifetime from the program's cycle time (N x cycle x margin + an allowance, time
held not counted), and a keep-alive its holder must send at least every second. It dies on a
safety trip (an unknown or stale safety state included), a mode change, expiry, revocation,
3 s without keep-alive, a robot fault, a drive problem (a drive missing, silent, faulted, not
operational, or the drive state unknown), or when the N cycles are done (the service counts
CellStatus.cycle_count itself and stops the cycle). A dead lease refuses every command.

This module holds the lease itself: what its holder sees, its commands and how it ends. What it
is watched for (with its lifetime, keep-alive and cycle count) is in `_leaselimits`, whether its
ending owes the cell a STOP in `_leasestop`, and how its commands and ledger entries go out in
`_leasecommands`.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from cell._alarmcaps import ActiveAlarms
from cell._approvaltypes import LeaseInfo, LeaseState
from cell._clock import Clock
from cell._drivetypes import DriveBoard
from cell._feed import Feed
from cell._types import (
    CellStatus,
    CommandKind,
    CommandOutcome,
    CommandResult,
    SafetySnapshot,
)
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._leasecommands import LeaseCommands, Recorder
from cell.approval._leaselimits import CycleCounter, LeaseConditions, LeaseLifetime
from cell.approval._leasestop import StopDecision
from cell.approval._leaseterms import (
    ExecutionLog,
    LeaseEnd,
    LeaseGrantInfo,
    LeasePolicy,
    ProgramTiming,
)
from cell.approval._preconditions import cell_precondition

log = logging.getLogger(__name__)


def _refused(outcome: CommandOutcome, detail: str) -> CommandResult:
    return CommandResult(outcome, detail)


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
        drives: Feed[DriveBoard] | None = None,
    ) -> None:
        self._grant = grant
        self._clock = clock
        self._safety = safety
        self._status = status
        self._execution = execution
        request = grant.record.request
        self.lease_id = grant.lease_id
        self.approval_id = grant.record.approval_id
        self.program = request.program
        self.cycles_allowed = request.runs
        self._timing = timing or ProgramTiming()
        self._alarms = alarms
        self._drives = drives
        lifetime_ns = round(policy.lifetime_s(request.runs, self._timing.cycle_s) * 1e9)
        self._lifetime = LeaseLifetime(clock, lifetime_ns, policy.keepalive_timeout_s)
        self._stop_note = ""
        self._lock = asyncio.Lock()  # one command sequence at a time; a STOP comes after a run
        self._ended = asyncio.Event()
        self._wound_down = asyncio.Event()
        self._end: LeaseEnd | None = None
        self._end_text = ""
        self._started = False  # run() got past begin_execution
        self._start_sent = False  # START went to the gateway (it may run even if not acked)
        self._run_accepted = False
        self._cycles = CycleCounter()
        self._commands = LeaseCommands(
            grant,
            clock=clock,
            port=port,
            frames=frames,
            safety=safety,
            record=record,
            policy=policy,
        )
        self._conditions = LeaseConditions(
            clock=clock,
            safety=safety,
            status=status,
            mode_at_approval=grant.mode_at_approval,
            cycles_allowed=self.cycles_allowed,
            cycles=self._cycles,
            lifetime=self._lifetime,
            drives=drives,
        )
        self._stop = StopDecision(
            self.lease_id,
            clock=clock,
            safety=safety,
            status=status,
            policy=policy,
            timing=self._timing,
            cycles=self._cycles,
        )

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
        self._lifetime.handed_out()

    @property
    def covers_motion(self) -> bool:
        """Whether motion of the cell is this lease's: its run began and it has not wound down."""
        return self._started and not self._wound_down.is_set()

    @property
    def held(self) -> bool:
        """Whether the cycle is held through this lease (its lifetime is not running)."""
        return self._lifetime.held

    async def keep_alive(self) -> bool:
        """The holder lives; False once the lease is dead."""
        if not self.alive:
            return False
        self._lifetime.touch()
        return True

    async def state(self) -> LeaseState:
        """Whether the lease still grants anything, and why not."""
        return LeaseState(
            alive=self.alive,
            reason=self._end_text or ("running" if self._run_accepted else "ready to run"),
            cycles_allowed=self.cycles_allowed,
            expires_at_ns=self._lifetime.expires_at_ns,
            cycles_done=self._cycles.done,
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
            expires_at_ns=self._lifetime.expires_at_ns,
            holder=holder,
            approver=self._grant.approver,
            cycles_done=self._cycles.done,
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
        drives = self._drives.latest if self._drives is not None else None
        return cell_precondition(self._safety.latest, self._status.latest, alarms, drives)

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
                self._lifetime.touch()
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
            select = await self._commands.send(CommandKind.SELECT_PROGRAM, self.program)
            start: CommandResult | None = None
            if select.accepted and self.alive:
                self._start_sent = True
                start = await self._commands.send(CommandKind.START)
                # The PLC resets its counters at START: count from zero, in readings after it.
                self._cycles.restart(from_ns=self._commands.last_command_ns)
            outcome = start or select
            if start is None and select.accepted:
                outcome = _refused(
                    CommandOutcome.REJECTED_NOT_READY,
                    f"The program was selected but not started: the lease died ({self._end_text}).",
                )
            self._run_accepted = outcome.accepted
            await self._commands.record(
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
            self._lifetime.touch()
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
            result = await self._commands.send(kind)
            if result.accepted:
                self._lifetime.count_held(kind)
            await self._commands.record(action, result.outcome.value, {"detail": result.detail})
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
            if self._start_sent and not self._positively_stopped():
                async with self._lock:
                    result = await self._commands.send_stop()
        await self._commands.record(
            "approval.lease_finish", result.outcome.value, {"detail": result.detail}
        )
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
                    stop = await self._commands.send_stop()
            await self._commands.record(
                "approval.lease_died",
                end.value,
                {
                    "reason": self._end_text,
                    "cycles_done": self._cycles.done,
                    "stop_outcome": stop.outcome.value if stop else "not_sent",
                    "stop_detail": stop.detail if stop else "",
                    "stop_when": self._stop_note,
                },
            )
            summary = f"{self._end_text} after {self._cycles.done} of {self.cycles_allowed} cycles"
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
        needed, self._stop_note = await self._stop.stop_needed(
            end, run_accepted=self._run_accepted, since_ns=self._commands.last_command_ns
        )
        return needed

    def _positively_stopped(self) -> bool:
        return self._stop.positively_stopped(self._commands.last_command_ns)

    # -- the watcher -----------------------------------------------------------------------

    async def watch(self) -> None:
        """Watch safety, mode, drives, cycles and time until the lease dies; then wind it
        down."""
        safety_updates = aiter(self._safety.follow())
        status_updates = aiter(self._status.follow())
        drive_updates = aiter(self._drives.follow()) if self._drives is not None else None
        waits: dict[str, asyncio.Future[Any]] = {}
        try:
            while self.alive:
                verdict = self._conditions.verdict(
                    run_accepted=self._run_accepted, commanding=self._lock.locked()
                )
                if verdict is not None:
                    if self._finish_now(*verdict):
                        await self._wind_down()
                    break
                if "safety" not in waits:
                    waits["safety"] = asyncio.ensure_future(anext(safety_updates))
                if "status" not in waits:
                    waits["status"] = asyncio.ensure_future(anext(status_updates))
                if "drives" not in waits and drive_updates is not None:
                    waits["drives"] = asyncio.ensure_future(anext(drive_updates))
                if "ended" not in waits:
                    waits["ended"] = asyncio.ensure_future(self._ended.wait())
                timer = asyncio.ensure_future(
                    self._clock.sleep(self._lifetime.until_next_deadline_s())
                )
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
