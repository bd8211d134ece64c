"""What callers ask of the job that occupies the cell, while it runs: pause, resume, stop and
abort, and the news that the cell was stopped from outside. The sequencer (`_sequencer`) owns
the run; these act on it through its lease, or through the cell's Stop, and never wait for the
sequencer's own loop.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from cell import Actor, Clock
from cell._jobtypes import JobState, JobSubstate, Refusal, Transition, TransitionResult
from jobs._book import JobBook
from jobs._machine import CellMove
from jobs._model import InterruptCause, JobRecord
from jobs._runs import COMMAND_TIMEOUT_S, Leases, Run
from jobs._stopping import CellStop, describe, relayed

# A cell stop told this long after a job was suspended is still noted in that job's history.
LATE_STOP_NOTICE_S = 30.0


class JobCalls:
    """The callers' transitions of the running job, on the sequencer's run and lease."""

    def __init__(
        self,
        book: JobBook,
        leases: Leases,
        stop_cell: CellStop,
        run_for: Callable[[str], Run | None],
        wake: asyncio.Event,
        clock: Clock,
    ) -> None:
        self._book = book
        self._leases = leases
        self._stop_cell = stop_cell
        self._run_for = run_for
        self._wake = wake
        self._clock = clock

    async def pause(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Running -> Interrupted/Held, holding the cycle through the lease."""
        result = self._book.apply(job_order_id, Transition.PAUSE, actor, reason)
        if not result.ok:
            return result
        run = self._run_for(job_order_id)
        if run is None or not run.usable:
            outcome = await self._stop_cell(relayed(actor), f"job {job_order_id} paused")
            self._book.move(
                job_order_id,
                CellMove.SUSPENDED,
                f"there was no live cycle lease to hold through, so the cycle was stopped "
                f"(stop {outcome}); resuming needs a fresh approval",
                cause=InterruptCause.PROGRAM_STOPPED,
            )
            return TransitionResult(
                Refusal.NONE, f"job {job_order_id} paused: no live lease, the cycle was stopped"
            )
        async with run.lock:
            held = await self._leases.command(run.lease.hold, COMMAND_TIMEOUT_S)
        if held.accepted:
            return TransitionResult(Refusal.NONE, f"job {job_order_id} is held")
        # The person asked for motion to cease; when the hold is refused, a stop does that.
        outcome = await self._stop_cell(relayed(actor), f"job {job_order_id}: hold refused")
        self._book.move(
            job_order_id,
            CellMove.SUSPENDED,
            f"the hold was refused ({describe(held)}), so the cycle was stopped (stop {outcome}); "
            "resuming needs a fresh approval",
            cause=InterruptCause.PROGRAM_STOPPED,
        )
        return TransitionResult(
            Refusal.NONE,
            f"job {job_order_id} is interrupted: the hold was refused, the cycle was stopped",
        )

    async def resume(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Interrupted -> Running: through the held lease, or after a fresh approval."""
        check = self._book.check(job_order_id, Transition.RESUME)
        if not check.ok:
            return self._book.record_refusal(actor, Transition.RESUME, job_order_id, check)
        record = self._book.live(job_order_id)
        assert record is not None
        run = self._run_for(job_order_id)
        if record.substate is JobSubstate.HELD and run is not None and run.usable:
            async with run.lock:
                resumed = await self._leases.command(run.lease.resume, COMMAND_TIMEOUT_S)
            if resumed.accepted:
                result = self._book.apply(job_order_id, Transition.RESUME, actor, reason)
                if not result.ok:  # stopped or aborted while the resume was on its way
                    await self._stop_cell(relayed(actor), f"job {job_order_id} was ending")
                return result
            if await self._leases.alive(run):
                refusal = TransitionResult(
                    Refusal.UNABLE_TO_ACCEPT,
                    f"the cell did not resume ({describe(resumed)}); job {job_order_id} stays "
                    "Interrupted/Held",
                )
                return self._book.record_refusal(actor, Transition.RESUME, job_order_id, refusal)
            self._leases.dead(run, "it had ended when the resume was sent")
        if record.resume_by is not None:
            return TransitionResult(
                Refusal.NONE,
                f"a resume of job {job_order_id} already waits for approval "
                f"{record.approval_id or '(being asked)'}",
            )
        self._book.note(
            job_order_id,
            "resume_requested",
            reason or "resume requested; it needs a fresh approval",
            actor,
            resume_by=actor,
        )
        return TransitionResult(
            Refusal.NONE, f"job {job_order_id}: resume requested; it waits for an approval"
        )

    async def stop(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Running or Interrupted -> Ended, stopping the cycle at once."""
        result = self._book.apply(job_order_id, Transition.STOP, actor, reason)
        if not result.ok:
            return result
        outcome = await self._stop_cell(relayed(actor), reason or f"job {job_order_id} stopped")
        return TransitionResult(Refusal.NONE, f"job {job_order_id} is Ended; cell stop {outcome}")

    async def abort(self, job_order_id: str, actor: Actor, reason: str) -> TransitionResult:
        """Any unfinished state -> Aborted, stopping the cycle at once if it could be moving."""
        before = self._book.live(job_order_id)
        result = self._book.apply(job_order_id, Transition.ABORT, actor, reason)
        if not result.ok or before is None:
            return result
        moving = (
            before.state in {JobState.RUNNING, JobState.INTERRUPTED}
            or before.substate is JobSubstate.READY
            or self._run_for(job_order_id) is not None
        )
        if not moving:
            return TransitionResult(
                Refusal.NONE, f"job {job_order_id} is Aborted; it had not started"
            )
        outcome = await self._stop_cell(relayed(actor), reason or f"job {job_order_id} aborted")
        return TransitionResult(Refusal.NONE, f"job {job_order_id} is Aborted; cell stop {outcome}")

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """The cell was stopped from outside: the job that occupied it is Interrupted/Suspended.

        The stop itself has gone out already (through the caller's own Stop). The run's lease is
        finished by the main loop, so resuming the job needs a fresh approval.
        """
        record = next(
            (r for r in self._book.live_records() if r.state is JobState.RUNNING), None
        ) or next(
            (
                r
                for r in self._book.live_records()
                if r.state is JobState.INTERRUPTED and r.substate is JobSubstate.HELD
            ),
            None,
        )
        who = actor.person or actor.service
        said = f"the cell was stopped by {who} via {actor.service}" + (
            f": {reason}" if reason else ""
        )
        if record is None:
            # Told late (this service was busy or frozen): the job may have been suspended for
            # the stop already; its history still says who stopped the cell.
            recent = self._recently_interrupted()
            if recent is None:
                return TransitionResult(Refusal.NONE, "no job was running; nothing to record")
            self._book.note(recent.job_order_id, "cell_stopped", said, actor)
            return TransitionResult(Refusal.NONE, f"job {recent.job_order_id}: noted")
        job_order_id = record.job_order_id
        # The main loop sees the job Suspended and finishes the run's lease.
        self._book.move(
            job_order_id,
            CellMove.SUSPENDED,
            f"{said}; resuming needs a fresh approval",
            cause=InterruptCause.PROGRAM_STOPPED,
        )
        self._wake.set()
        return TransitionResult(Refusal.NONE, f"job {job_order_id} is Interrupted (Suspended)")

    def _recently_interrupted(self) -> JobRecord | None:
        """The job suspended within the last few seconds, if one is."""
        horizon_ns = self._clock.wall_ns() - int(LATE_STOP_NOTICE_S * 1e9)
        recent = [
            r
            for r in self._book.live_records()
            if r.state is JobState.INTERRUPTED and r.history and r.history[-1].at_ns >= horizon_ns
        ]
        return max(recent, key=lambda r: r.history[-1].at_ns, default=None)
