"""Driving a run: which cell (a running one, or fresh ones), the drills one after the other on it,
the cell made clean again between them (`_drillrun.py` runs one drill)."""

from __future__ import annotations

import contextlib
import logging
import secrets
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from drills._cellproc import CellHandle, CellStartError, attach, fresh_cell
from drills._drillrun import DrillRun, Progress, skipped_step
from drills._link import CellLink
from drills._model import Drill
from drills._observe_console import ConsoleError
from drills._observe_mock import MockError
from drills._restore import restore
from drills._results import DrillResult, Outcome, RunResult

__all__ = ["Progress", "RunOptions", "run_drills"]

log = logging.getLogger(__name__)

# What makes a cell unusable for the drills still to run (they become ERROR drills).
_CELL_ERRORS = (CellStartError, ConsoleError, MockError, OSError, TimeoutError, ValueError)


@dataclass(frozen=True, slots=True)
class RunOptions:
    """Where to run: a running cell (`cell_url` and/or `state_dir`) or a fresh one (neither)."""

    cell_url: str | None = None
    state_dir: Path | None = None
    report_dir: Path | None = None
    plc_protocol: str = "modbus"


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
    # Every cell is opened and closed by the block that uses it: nothing to close here.
    results += await runner.run_shared(shared)
    for drill in own:
        results.append(await runner.run_own(drill))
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
            CellLink(cell) as link,
        ):
            yield link

    async def run_shared(self, drills: list[Drill]) -> list[DrillResult]:
        """Drills one after the other on one cell; a cell that cannot be cleaned is replaced."""
        results: list[DrillResult] = []
        remaining = list(drills)
        note = ""
        while remaining:
            try:
                async with self._shared_link() as link:
                    self._announce(link.cell, drills)
                    ran_here = 0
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
                        if not restored.ok and ran_here == 0 and link.cell.fresh:
                            # A cell just started that cannot be made clean: another would
                            # fare no better, so this drill cannot run (and the run goes on).
                            remaining.pop(0)
                            results.append(
                                self._error(
                                    drill,
                                    f"a fresh cell could not be made clean ({restored.problem})",
                                )
                            )
                            continue
                        if not restored.ok:
                            note = (
                                f"the cell could not be restored ({restored.problem}); "
                                "the next drills run on a fresh cell"
                            )
                            log.warning(note)
                            self._attached = None
                            break
                        remaining.pop(0)
                        ran_here += 1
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
            async with CellLink(self._attached) as link:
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
        result = self._error_result(drill, message)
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
            steps=tuple(skipped_step(s) for s in drill.steps),
            timeline=(),
            ledger=None,
            message=message,
        )


def _with_message(result: DrillResult, note: str) -> DrillResult:
    message = f"{result.message}; {note}" if result.message else note
    return replace(result, message=message)
