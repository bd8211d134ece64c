"""One drill on one cell: its setup, its steps in order, the timing of every expectation, the
ledger range it covers."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any, Protocol

from drills._actions import ActionError, DrillContext, approve, create_job, perform
from drills._link import CellLink
from drills._mesclient import MesError
from drills._model import (
    AlarmIs,
    ApprovalIs,
    Drill,
    Expect,
    Holds,
    LedgerHas,
    MesCall,
    OpcuaEventSeen,
    Step,
)
from drills._observe import DrillRecord
from drills._observe_console import ConsoleError
from drills._observe_judge import Verdict, judge_for, judge_throughout, judge_within
from drills._observe_polls import (
    approval_poller,
    job_poller,
    ledger_newest_seq,
    ledger_poller,
    ledger_range,
)
from drills._results import DrillResult, Lane, LedgerRange, Outcome, StepResult
from drills._steps import cause_text, step_kind, step_summary

log = logging.getLogger(__name__)

SETUP_RUNNING_S = 15.0
ROBOT_RUNNING = 3
# alarms/_engine.py first_out_window_s: activations this soon after a cascade's first are
# followers, never first-out.
FIRST_OUT_WINDOW_S = 2.0
# How long past its window an undecided expectation is given before it fails.
STUCK_MS = 5000


class Progress(Protocol):
    """Who hears about a run as it goes (the command line's text or JSON lines)."""

    def run_start(self, drills: Sequence[Drill], cell: dict[str, Any]) -> None:
        """Before the first drill."""

    def drill_start(self, drill: Drill) -> None:
        """Before a drill's setup."""

    def step(self, drill: Drill, result: StepResult) -> None:
        """A step has ended."""

    def drill_end(self, result: DrillResult) -> None:
        """A drill has ended."""


class SetupError(Exception):
    """The drill's setup did not reach the state its first step needs."""


def skipped_step(step: Step, at_ms: float = 0.0) -> StepResult:
    return StepResult(
        index=step.index,
        line=step.line,
        kind=step_kind(step),
        summary=step_summary(step),
        outcome=Outcome.SKIPPED,
        started_ms=at_ms,
        ended_ms=at_ms,
    )


def _needs_mes(drill: Drill) -> bool:
    return any(
        isinstance(s.does, MesCall)
        or (isinstance(s.does, Expect) and isinstance(s.does.what, OpcuaEventSeen))
        for s in drill.steps
    )


def _needs_first_out(drill: Drill) -> bool:
    return any(
        isinstance(s.does, Expect)
        and isinstance(s.does.what, AlarmIs)
        and s.does.what.first_out is not None
        for s in drill.steps
    )


def _needs(drill: Drill, kind: type) -> bool:
    return any(isinstance(s.does, Expect) and isinstance(s.does.what, kind) for s in drill.steps)


class DrillRun:
    """One drill on one cell."""

    def __init__(self, link: CellLink, drill: Drill, suffix: str, progress: Progress) -> None:
        self._link = link
        self._drill = drill
        self._progress = progress
        link.drill_jobs = {}
        self._ctx = DrillContext(
            cell=link.cell,
            sessions=link.sessions,
            mock=link.mock,
            console=link.console,
            requester=drill.setup.requester,
            suffix=suffix,
            jobs=link.drill_jobs,
        )
        self._record: DrillRecord = link.recorder.record

    async def run(self) -> DrillResult:
        """Setup, steps, ledger; a failed step skips the rest."""
        link, drill = self._link, self._drill
        ledger_before = await ledger_newest_seq(link.sessions)
        link.console.begin_drill()
        record = self._record = link.recorder.begin()
        pollers = [asyncio.create_task(job_poller(link.sessions, link.recorder, link.drill_jobs))]
        if _needs(drill, LedgerHas):
            pollers.append(
                asyncio.create_task(ledger_poller(link.sessions, link.recorder, ledger_before))
            )
        if _needs(drill, ApprovalIs):
            pollers.append(asyncio.create_task(approval_poller(link.console, link.recorder)))
        steps: list[StepResult] = []
        outcome, message = Outcome.PASSED, ""
        try:
            try:
                await self._setup()
            except (SetupError, ActionError, MesError, ConsoleError) as err:
                outcome, message = Outcome.ERROR, f"setup: {err}"
                record.note(Lane.STEP, "setup failed", {"error": str(err)})
            if outcome is Outcome.PASSED and _needs_first_out(drill):
                await self._quiet_alarms()
            cause: tuple[Step, float] | None = None
            for step in drill.steps:
                if outcome is not Outcome.PASSED:
                    # Reported like any step, so a watcher sees every step of the drill end.
                    steps.append(skipped_step(step, record.t_ms()))
                    self._progress.step(drill, steps[-1])
                    continue
                if isinstance(step.does, Expect):
                    result = await self._expect(step, step.does, cause)
                else:
                    result = await self._act(step)
                    # Every action is a cause, `wait_ms` too (docs/drills.md, Timing).
                    cause = (step, result.started_ms)
                steps.append(result)
                self._progress.step(drill, result)
                if result.outcome is Outcome.FAILED:
                    outcome = Outcome.FAILED
                elif result.outcome is Outcome.ERROR:
                    outcome = Outcome.ERROR
                    message = message or result.message
        finally:
            for task in pollers:
                task.cancel()
            await asyncio.wait(pollers, timeout=5)
            if link.mes is not None and link.mes.connected:
                await link.mes.disconnect()
        ledger: LedgerRange | None
        try:
            ledger = await ledger_range(link.sessions, ledger_before, record.wall0_ns)
        except ConsoleError as err:
            log.warning("drill %s: ledger range: %s", drill.name, err)
            ledger = None
        return DrillResult(
            name=drill.name,
            file=drill.file,
            description=drill.description,
            started_at=datetime.fromtimestamp(record.wall0_ns / 1e9, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            duration_ms=record.t_ms(),
            outcome=outcome,
            steps=tuple(steps),
            timeline=record.sorted_timeline(),
            ledger=ledger,
            message=message,
        )

    async def _quiet_alarms(self) -> None:
        # The alarm service marks an activation within its first-out window of a cascade's
        # first as a follower: a drill that checks first-out starts after that window has
        # passed since the last activation (the setup's time counts towards it).
        last = self._link.console.last_activation_ns
        if last is None:
            return
        clock = self._link.recorder.clock
        wait_s = FIRST_OUT_WINDOW_S + 0.1 - (clock.monotonic_ns() - last) / 1e9
        if wait_s > 0:
            self._record.note(Lane.STEP, f"waiting {wait_s:.1f} s for the alarm cascade window")
            await asyncio.sleep(wait_s)

    async def _setup(self) -> None:
        drill, ctx = self._drill, self._ctx
        if _needs_mes(drill):
            mes = self._link.mes_client(ctx.job_id)
            await mes.connect()
            ctx.mes = mes
        job = drill.setup.job
        if job is None:
            return
        self._record.note(Lane.STEP, f"setup: job {job.id}", {})
        await create_job(ctx, job, drill.setup.requester)
        if not job.start:
            return
        await approve(ctx, drill.setup.approver)
        cell_id = ctx.job_id(job.id)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + SETUP_RUNNING_S
        while loop.time() < deadline:
            self._record.changed.clear()
            jobs = self._link.recorder.last("jobs") or {}
            mock = self._link.recorder.last("mock") or {}
            state = (jobs.get(cell_id) or {}).get("state")
            if state == "Running" and mock.get("ROBOT_MODE") == ROBOT_RUNNING:
                self._record.note(Lane.STEP, "setup done: mid-cycle", {"job": cell_id})
                return
            await self._record.wait_change(0.1)
        raise SetupError(
            f"job {job.id} not running within {SETUP_RUNNING_S:.0f} s "
            f"(job {state}, ROBOT_MODE {mock.get('ROBOT_MODE')})"
        )

    async def _act(self, step: Step) -> StepResult:
        record = self._record
        start = record.t_ms()
        summary = step_summary(step)
        record.note(Lane.STEP, f"{step.index}. {summary}", {"index": step.index})
        try:
            assert not isinstance(step.does, Expect)
            message = await perform(self._ctx, step.does)
            outcome = Outcome.DONE
        except ActionError as err:
            message, outcome = str(err), Outcome.ERROR
            record.note(Lane.STEP, f"{step.index}. error", {"index": step.index, "error": message})
        return StepResult(
            index=step.index,
            line=step.line,
            kind=step_kind(step),
            summary=summary,
            outcome=outcome,
            started_ms=start,
            ended_ms=record.t_ms(),
            message=message,
        )

    async def _expect(
        self, step: Step, expect: Expect, cause: tuple[Step, float] | None
    ) -> StepResult:
        record = self._record
        start = record.t_ms()
        judge = judge_for(expect.what, self._ctx.job_id)
        cause_ms = cause[1] if cause else start
        because = cause_text(cause[0]) if cause else "the step itself"
        throughout = expect.holds is Holds.THROUGHOUT
        # A window opens at the step (for_ms) or at its cause (within); no_command is judged
        # over its whole window either way.
        window_start = start if throughout else cause_ms
        limit = expect.limit_ms
        while True:
            record.changed.clear()
            now = record.t_ms()
            verdict: Verdict
            if throughout or judge.window:
                verdict = judge_throughout(judge, record, window_start, limit, now)
            else:
                verdict = judge_within(judge, record, cause_ms, limit, now)
            if verdict.passed is not None:
                break
            end = window_start + limit + judge.grace_ms
            if now > max(end, cause_ms + limit) + STUCK_MS:
                # A judge that never decides is the runner's bug: fail rather than hang.
                verdict = Verdict(False, now, verdict.observed)
                break
            await record.wait_change(min(max(end - now, 0) / 1000, 0.1) or 0.001)
        at = verdict.at_ms if verdict.at_ms is not None else record.t_ms()
        seen = judge.phrase(verdict.observed)
        reaction: float | None = None
        if verdict.passed and not (throughout or judge.window):
            reaction = round(at - cause_ms, 1)
            message = f"{because} → {seen} in {reaction:.0f} ms; limit {limit} ms"
        elif verdict.passed:
            message = f"{seen}, throughout {limit} ms" + (
                f" from {because}" if not throughout else ""
            )
        elif throughout or judge.window:
            message = f"did not hold for {limit} ms: {seen} at {at - window_start:.0f} ms"
        else:
            message = f"not within {limit} ms of {because}: last seen {seen}"
        outcome = Outcome.PASSED if verdict.passed else Outcome.FAILED
        record.note(
            Lane.STEP,
            f"{step.index}. {outcome.value.upper()}",
            {"index": step.index, "message": message},
        )
        return StepResult(
            index=step.index,
            line=step.line,
            kind=step_kind(step),
            summary=step_summary(step),
            outcome=outcome,
            started_ms=start,
            ended_ms=record.t_ms(),
            expected=dict(judge.expected),
            observed=dict(verdict.observed),
            reaction_ms=reaction,
            limit_ms=limit,
            cause=because,
            message=message,
        )
