"""Driving drills against a cell: setup, the steps in order, the timing of every expectation,
the ledger range, and the cell made clean again between drills."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from drills._actions import ActionError, DrillContext, approve, create_job, perform
from drills._cellproc import CellHandle, CellStartError, attach, fresh_cell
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
from drills._observe_mock import MockError
from drills._observe_polls import (
    approval_poller,
    job_poller,
    ledger_newest_seq,
    ledger_poller,
    ledger_range,
)
from drills._restore import restore
from drills._results import (
    DrillResult,
    Lane,
    LedgerRange,
    Outcome,
    RunResult,
    StepResult,
)
from drills._steps import cause_text, step_kind, step_summary

log = logging.getLogger(__name__)

SETUP_RUNNING_S = 15.0
ROBOT_RUNNING = 3
# alarms/_engine.py first_out_window_s: activations this soon after a cascade's first are
# followers, never first-out.
FIRST_OUT_WINDOW_S = 2.0
# What makes a cell unusable for the drills still to run (they become ERROR drills).
_CELL_ERRORS = (CellStartError, ConsoleError, MockError, OSError, TimeoutError, ValueError)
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


@dataclass(frozen=True, slots=True)
class RunOptions:
    """Where to run: a running cell (`cell_url` and/or `state_dir`) or a fresh one (neither)."""

    cell_url: str | None = None
    state_dir: Path | None = None
    report_dir: Path | None = None
    plc_protocol: str = "modbus"


class SetupError(Exception):
    """The drill's setup did not reach the state its first step needs."""


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


async def run_drills(drills: Sequence[Drill], options: RunOptions, progress: Progress) -> RunResult:
    """Run every drill: those that allow it one after the other on one cell (cleaned between
    them), `fresh_cell` drills each on a cell of their own. CellRefused before anything ran."""
    started = _now_iso()
    attached = (
        attach(options.cell_url, options.state_dir)
        if options.cell_url is not None or options.state_dir is not None
        else None
    )
    runner = _Runner(options, progress, attached)
    shared = [d for d in drills if not d.setup.fresh_cell]
    own = [d for d in drills if d.setup.fresh_cell]
    results: list[DrillResult] = []
    try:
        results += await runner.run_shared(shared)
        for drill in own:
            results.append(await runner.run_own(drill))
    finally:
        await runner.aclose()
    return RunResult(
        started_at=started,
        finished_at=_now_iso(),
        cell=runner.cell_info or {"url": options.cell_url, "fresh": attached is None},
        drills=tuple(results),
    )


class _Runner:
    def __init__(self, options: RunOptions, progress: Progress, attached: CellHandle | None):
        self._options = options
        self._progress = progress
        self._attached = attached
        self._tag = secrets.token_hex(2)
        self._count = 0
        self._cells = 0
        self._started = False
        self.cell_info: dict[str, Any] | None = None
        self._drills: list[Drill] = []

    async def aclose(self) -> None:
        """Nothing held between calls: every cell is closed by its own block."""

    def _announce(self, cell: CellHandle, drills: Sequence[Drill]) -> None:
        if self._started:
            return
        self._started = True
        self.cell_info = cell.describe(self._options.plc_protocol if cell.fresh else None)
        self._progress.run_start(drills, self.cell_info)

    @contextlib.asynccontextmanager
    async def _fresh(self) -> AsyncIterator[CellLink]:
        self._cells += 1
        log_dir = self._options.report_dir
        name = "cell-run.log" if self._cells == 1 else f"cell-run-{self._cells}.log"
        async with (
            fresh_cell(log_dir, self._options.plc_protocol, log_name=name) as cell,
            CellLink(cell, self._pki_dir()) as link,
        ):
            yield link

    def _pki_dir(self) -> Path | None:
        # Never the report folder: the MES client's private key must not travel with a report.
        return None

    async def run_shared(self, drills: list[Drill]) -> list[DrillResult]:
        """Drills one after the other on one cell; a cell that cannot be cleaned is replaced."""
        results: list[DrillResult] = []
        remaining = list(drills)
        note = ""
        while remaining:
            try:
                async with self._shared_link() as link:
                    self._announce(link.cell, drills)
                    while remaining:
                        drill = remaining[0]
                        restored = await restore(
                            link.cell,
                            link.sessions,
                            link.mock,
                            link.recorder,
                            link.drill_jobs.values(),
                        )
                        log.info("cell restored in %.0f ms", restored.took_ms)
                        if not restored.ok:
                            note = (
                                f"the cell could not be restored ({restored.problem}); "
                                "the next drills run on a fresh cell"
                            )
                            log.warning(note)
                            self._attached = None
                            break
                        remaining.pop(0)
                        results.append(await self._drill(link, drill, note))
                        note = ""
                    if not link.cell.fresh:
                        # A cell the runner was given is left as clean as it found it.
                        await restore(
                            link.cell,
                            link.sessions,
                            link.mock,
                            link.recorder,
                            link.drill_jobs.values(),
                        )
            except (
                CellStartError,
                ConsoleError,
                MockError,
                OSError,
                TimeoutError,
                ValueError,
            ) as err:
                log.error("cell: %s", err)
                for drill in remaining:
                    results.append(self._error(drill, f"no cell to run on: {err}"))
                break
        return results

    @contextlib.asynccontextmanager
    async def _shared_link(self) -> AsyncIterator[CellLink]:
        if self._attached is not None:
            async with CellLink(self._attached, self._pki_dir()) as link:
                yield link
        else:
            async with self._fresh() as link:
                yield link

    async def run_own(self, drill: Drill) -> DrillResult:
        """A `fresh_cell` drill on a cell of its own."""
        try:
            async with self._fresh() as link:
                self._announce(link.cell, [drill])
                return await self._drill(link, drill, "on a fresh cell of its own")
        except _CELL_ERRORS as err:
            return self._error(drill, f"no fresh cell: {err}")

    def _error(self, drill: Drill, message: str) -> DrillResult:
        self._progress.drill_start(drill)
        result = DrillResult(
            name=drill.name,
            file=drill.file,
            description=drill.description,
            started_at=_now_iso(),
            duration_ms=0.0,
            outcome=Outcome.ERROR,
            steps=tuple(_skipped(s) for s in drill.steps),
            timeline=(),
            ledger=None,
            message=message,
        )
        for skipped in result.steps:
            self._progress.step(drill, skipped)
        self._progress.drill_end(result)
        return result

    async def _drill(self, link: CellLink, drill: Drill, note: str) -> DrillResult:
        self._count += 1
        self._progress.drill_start(drill)
        try:
            result = await DrillRun(link, drill, f"{self._tag}{self._count}", self._progress).run()
        except Exception as err:  # the runner's own fault: an ERROR drill, never a traceback
            log.exception("drill %s: unexpected error", drill.name)
            result = self._error_result(drill, f"the runner failed: {err!r}")
        if note:
            result = _with_message(result, note)
        self._progress.drill_end(result)
        return result

    def _error_result(self, drill: Drill, message: str) -> DrillResult:
        return DrillResult(
            name=drill.name,
            file=drill.file,
            description=drill.description,
            started_at=_now_iso(),
            duration_ms=0.0,
            outcome=Outcome.ERROR,
            steps=tuple(_skipped(s) for s in drill.steps),
            timeline=(),
            ledger=None,
            message=message,
        )


def _with_message(result: DrillResult, note: str) -> DrillResult:
    from dataclasses import replace

    message = f"{result.message}; {note}" if result.message else note
    return replace(result, message=message)


def _skipped(step: Step, at_ms: float = 0.0) -> StepResult:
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
                    steps.append(_skipped(step, record.t_ms()))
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
