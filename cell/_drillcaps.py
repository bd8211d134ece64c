"""The DrillBench capability as typed values: what the launcher serves and the console holds.

The launcher hosts the drill bench (`cell._launcher_drills`) in `--sim` only; the web console
holds it and asks for runs of library drills by name. Frozen values in, frozen values out:
nothing outside this module touches a capnp builder or reader of `drills.capnp`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Protocol

from cell import _schema as schema
from cell._errors import rpc_call

# The only files of a run's report the bench hands out.
REPORT_FILES = ("index.html", "report.json", "junit.xml")
# Lines per `progress` answer at most, so a page that fell behind catches up in bounded steps.
PROGRESS_PAGE_LINES = 500


class LibraryUnavailable(Exception):
    """The drill runner could not list its library; the message says why."""


@dataclass(frozen=True, slots=True)
class DrillInfo:
    """One drill of the standard library."""

    name: str
    description: str


class StartRefusal(enum.Enum):
    """Why `start` did not start a run."""

    NONE = "none"
    BUSY = "busy"
    UNKNOWN_DRILL = "unknownDrill"
    UNAVAILABLE = "unavailable"


@dataclass(frozen=True, slots=True)
class StartAnswer:
    """A started run's id, or why none was started."""

    run_id: str
    refusal: StartRefusal
    detail: str = ""

    @property
    def started(self) -> bool:
        """Whether a run was started."""
        return self.refusal is StartRefusal.NONE


@dataclass(frozen=True, slots=True)
class ProgressPage:
    """A run's progress lines (JSON objects as text) from `first_index` on."""

    known: bool
    lines: tuple[str, ...] = ()
    first_index: int = 0
    next_index: int = 0
    finished: bool = False
    exit_code: int = 0


@dataclass(frozen=True, slots=True)
class ReportFile:
    """One file of a run's report, or why it cannot be had."""

    found: bool
    content: bytes = b""
    detail: str = ""


@dataclass(frozen=True, slots=True)
class CurrentRun:
    """The latest run since the cell started; `run_id` empty when there was none."""

    run_id: str
    running: bool
    names: tuple[str, ...]


class DrillBench(Protocol):
    """What the drill bench does, on either side of the capability."""

    async def library(self) -> tuple[DrillInfo, ...]:
        """The standard library; raises LibraryUnavailable when it cannot be read."""
        ...

    async def start(self, names: tuple[str, ...]) -> StartAnswer:
        """Start a run of library drills by name."""
        ...

    async def progress(self, run_id: str, since: int) -> ProgressPage:
        """Progress lines from index `since` on."""
        ...

    async def report(self, run_id: str, file: str) -> ReportFile:
        """One of the run's report files."""
        ...

    async def cancel(self, run_id: str) -> bool:
        """Stop the run; False when it is not running."""
        ...

    async def current(self) -> CurrentRun:
        """The latest run."""
        ...


class DrillBenchServer(schema.drills.DrillBench.Server):  # type: ignore[misc]
    """Serves a DrillBench implementation as the capability."""

    def __init__(self, bench: DrillBench) -> None:
        self._bench = bench

    async def library(self, _context: Any, **_: Any) -> None:
        """The library, as names and descriptions, or why it cannot be read."""
        try:
            drills = await self._bench.library()
        except LibraryUnavailable as err:
            _context.results.problem = str(err)
            return
        out = _context.results.init("drills", len(drills))
        for i, drill in enumerate(drills):
            out[i].name = drill.name
            out[i].description = drill.description

    async def start(self, names: Any, _context: Any, **_: Any) -> None:
        """Start a run, or say why not."""
        answer = await self._bench.start(tuple(str(n) for n in names))
        _context.results.runId = answer.run_id
        _context.results.refusal = answer.refusal.value
        _context.results.detail = answer.detail

    async def progress(self, runId: str, since: int, _context: Any, **_: Any) -> None:
        """A page of progress lines."""
        page = await self._bench.progress(str(runId), int(since))
        out = _context.results.init("page")
        out.known = page.known
        lines = out.init("lines", len(page.lines))
        for i, line in enumerate(page.lines):
            lines[i] = line
        out.firstIndex = page.first_index
        out.nextIndex = page.next_index
        out.finished = page.finished
        out.exitCode = page.exit_code

    async def report(self, runId: str, file: str, _context: Any, **_: Any) -> None:
        """One report file."""
        got = await self._bench.report(str(runId), str(file))
        _context.results.found = got.found
        _context.results.content = got.content
        _context.results.detail = got.detail

    async def cancel(self, runId: str, _context: Any, **_: Any) -> None:
        """Cancel the run."""
        _context.results.cancelled = await self._bench.cancel(str(runId))

    async def current(self, _context: Any, **_: Any) -> None:
        """The latest run."""
        run = await self._bench.current()
        _context.results.runId = run.run_id
        _context.results.running = run.running
        names = _context.results.init("names", len(run.names))
        for i, name in enumerate(run.names):
            names[i] = name


class DrillBenchClient:
    """The drill bench capability as typed calls (the console's side)."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def library(self) -> tuple[DrillInfo, ...]:
        """The standard library."""
        response = await self._cap.library()
        if response.problem:
            raise LibraryUnavailable(str(response.problem))
        return tuple(DrillInfo(str(d.name), str(d.description)) for d in response.drills)

    @rpc_call
    async def start(self, names: tuple[str, ...]) -> StartAnswer:
        """Start a run of library drills by name."""
        response = await self._cap.start(list(names))
        return StartAnswer(
            str(response.runId), StartRefusal(str(response.refusal)), str(response.detail)
        )

    @rpc_call
    async def progress(self, run_id: str, since: int) -> ProgressPage:
        """Progress lines from index `since` on."""
        page = (await self._cap.progress(run_id, since)).page
        return ProgressPage(
            known=bool(page.known),
            lines=tuple(str(line) for line in page.lines),
            first_index=int(page.firstIndex),
            next_index=int(page.nextIndex),
            finished=bool(page.finished),
            exit_code=int(page.exitCode),
        )

    @rpc_call
    async def report(self, run_id: str, file: str) -> ReportFile:
        """One of the run's report files."""
        response = await self._cap.report(run_id, file)
        return ReportFile(bool(response.found), bytes(response.content), str(response.detail))

    @rpc_call
    async def cancel(self, run_id: str) -> bool:
        """Stop the run; False when it is not running."""
        return bool((await self._cap.cancel(run_id)).cancelled)

    @rpc_call
    async def current(self) -> CurrentRun:
        """The latest run."""
        response = await self._cap.current()
        return CurrentRun(
            str(response.runId), bool(response.running), tuple(str(n) for n in response.names)
        )
