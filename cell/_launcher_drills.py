"""The launcher's drill bench: runs library drills by name as a child process, in `--sim` only.

The drill runner (`python -m drills run`) injects faults through the mock PLC's control socket
and may kill services: authority no service holds. So the launcher runs it, as its own child,
and the web console holds only `DrillBench` (`cell._drillcaps`): which drills of the library to
run (names from `python -m drills list --json`, never a path or an argument; the runner is
handed the file it listed for each name), one run at a time,
their progress lines (polled, bounded in memory) and the three files of their reports. A cancel
or the launcher's stop ends the runner (SIGINT, then SIGKILL after a grace).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import os
import re
import secrets
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cell._childproc import die_with_parent
from cell._config import Settings
from cell._drillcaps import (
    PROGRESS_PAGE_LINES,
    REPORT_FILES,
    CurrentRun,
    DrillBenchServer,
    DrillInfo,
    LibraryUnavailable,
    ProgressPage,
    ReportFile,
    StartAnswer,
    StartRefusal,
)
from cell._launcher_runfile import console_url

log = logging.getLogger("cell.launcher.drills")

RUNNER_MODULE = "drills"
REPORTS_FOLDER = "drill-reports"
# How long `drills list --json` may take (it parses every library file).
LIBRARY_TIMEOUT_S = 30.0
# A progress line longer than this is not kept (a step line is a few hundred bytes).
MAX_LINE_BYTES = 64 * 1024
# Lines kept per run, and runs kept: older lines are dropped (`firstIndex` says so).
MAX_KEPT_LINES = 5_000
MAX_KEPT_RUNS = 8
MAX_NAMES = 64
# A report file larger than this is not sent over the capability (an HTML timeline is ~100 KB).
MAX_REPORT_BYTES = 8 * 1024 * 1024
# After SIGINT the runner may put the cell back (clear its faults) before SIGKILL. SIGINT, not
# SIGTERM: Python turns it into KeyboardInterrupt, so the runner's clean-up code runs.
CANCEL_GRACE_S = 5.0
# Run ids: UTC time and a random suffix; the only form `report` accepts, so never a path.
RUN_ID = re.compile(r"^[0-9]{8}T[0-9]{6}Z-[0-9a-f]{6}$")

Record = Callable[[str, str, dict[str, object]], Awaitable[None]]
FollowStderr = Callable[[str, asyncio.StreamReader], None]


@dataclass
class _Run:
    """One run of the runner: its process and the progress lines it printed."""

    run_id: str
    names: tuple[str, ...]
    # The runner's own file for each name, as `list --json` gave it.
    files: tuple[str, ...]
    report_dir: Path
    process: asyncio.subprocess.Process | None = None
    lines: collections.deque[str] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_KEPT_LINES)
    )
    # The index of lines[0]: how many lines were dropped before it.
    first_index: int = 0
    exit_code: int = 0
    finished: bool = False
    cancelled: bool = False
    done: asyncio.Event = field(default_factory=asyncio.Event)

    @property
    def next_index(self) -> int:
        """The index the next line will get."""
        return self.first_index + len(self.lines)

    def keep(self, line: str) -> None:
        """Append a line, dropping the oldest past MAX_KEPT_LINES."""
        if len(self.lines) == self.lines.maxlen:
            self.first_index += 1
        self.lines.append(line)


class DrillHost:
    """Runs library drills by name against this simulated cell, one run at a time."""

    def __init__(
        self,
        *,
        console_url: str,
        state_dir: Path,
        runner: Sequence[str] = (sys.executable, "-m", RUNNER_MODULE),
        record: Record | None = None,
        follow_stderr: FollowStderr | None = None,
        cancel_grace_s: float = CANCEL_GRACE_S,
    ) -> None:
        self._console_url = console_url
        self._state_dir = state_dir
        self._reports = state_dir / REPORTS_FOLDER
        self._runner = tuple(runner)
        self._record = record
        self._follow_stderr = follow_stderr
        self._cancel_grace_s = cancel_grace_s
        self._library: tuple[DrillInfo, ...] | None = None
        self._files: dict[str, str] = {}
        self._runs: collections.OrderedDict[str, _Run] = collections.OrderedDict()
        self._latest: _Run | None = None
        self._starting = asyncio.Lock()
        self._tasks: set[asyncio.Task[None]] = set()
        self._closed = False
        self._dropped_lines = 0

    # ----------------------------------------------------------------- the bench

    async def library(self) -> tuple[DrillInfo, ...]:
        """The standard library, as the runner lists it (read once, then kept)."""
        if self._library is None:
            listed = await self._read_library()
            self._files = {drill.name: file for drill, file in listed}
            self._library = tuple(drill for drill, _ in listed)
        return self._library

    async def start(self, names: tuple[str, ...]) -> StartAnswer:
        """Start the runner on the named library drills; refuse when busy or a name is unknown."""
        async with self._starting:
            if self._closed:
                return StartAnswer("", StartRefusal.UNAVAILABLE, "the cell is stopping")
            if self._latest is not None and not self._latest.finished:
                return StartAnswer(
                    "",
                    StartRefusal.BUSY,
                    f"run {self._latest.run_id} is going on; one run at a time",
                )
            if not names:
                return StartAnswer("", StartRefusal.UNKNOWN_DRILL, "name at least one drill")
            if len(names) > MAX_NAMES:
                return StartAnswer(
                    "", StartRefusal.UNKNOWN_DRILL, f"at most {MAX_NAMES} drills a run"
                )
            try:
                known = {drill.name for drill in await self.library()}
            except LibraryUnavailable as err:
                return StartAnswer("", StartRefusal.UNAVAILABLE, str(err))
            unknown = [name for name in names if name not in known]
            if unknown:
                shown = ", ".join(repr(name[:80]) for name in unknown[:5])
                return StartAnswer(
                    "", StartRefusal.UNKNOWN_DRILL, f"not in the drill library: {shown}"
                )
            run_id = _new_run_id()
            files = tuple(self._files[name] for name in names)
            run = _Run(run_id, names, files, self._reports / run_id)
            try:
                await self._spawn(run)
            except OSError as err:
                return StartAnswer(
                    "", StartRefusal.UNAVAILABLE, f"the drill runner could not start: {err}"
                )
            self._keep_run(run)
        await self._ledger("drill.run_start", "started", {"run": run.run_id, "drills": list(names)})
        return StartAnswer(run.run_id, StartRefusal.NONE)

    async def progress(self, run_id: str, since: int) -> ProgressPage:
        """The run's lines from index `since` on (at most PROGRESS_PAGE_LINES)."""
        run = self._runs.get(run_id)
        if run is None:
            return ProgressPage(known=False)
        start = max(since, run.first_index)
        # Read the flag before the lines: a run that is finished now has every line in place.
        finished = run.finished
        offset = start - run.first_index
        lines = tuple(list(run.lines)[offset : offset + PROGRESS_PAGE_LINES])
        next_index = start + len(lines)
        return ProgressPage(
            known=True,
            lines=lines,
            first_index=start,
            next_index=next_index,
            finished=finished and next_index >= run.next_index,
            exit_code=run.exit_code if finished else 0,
        )

    async def report(self, run_id: str, file: str) -> ReportFile:
        """One of a run's report files: only REPORT_FILES, only of a run id's own folder."""
        if file not in REPORT_FILES:
            allowed = ", ".join(REPORT_FILES)
            return ReportFile(False, detail=f"no such report file (one of {allowed})")
        if not RUN_ID.match(run_id):
            return ReportFile(False, detail="no such run")
        path = self._reports / run_id / file
        try:
            # No link followed: the folder is the runner's, the file must be a plain one in it.
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except FileNotFoundError:
            running = run_id in self._runs and not self._runs[run_id].finished
            return ReportFile(
                False, detail="the run is still going on" if running else "no such report"
            )
        except OSError as err:
            return ReportFile(False, detail=f"cannot read the report: {err.strerror}")
        with os.fdopen(fd, "rb") as handle:
            content = handle.read(MAX_REPORT_BYTES + 1)
        if len(content) > MAX_REPORT_BYTES:
            return ReportFile(False, detail=f"the report is over {MAX_REPORT_BYTES} bytes")
        return ReportFile(True, content)

    async def cancel(self, run_id: str) -> bool:
        """End the run: SIGINT, SIGKILL after the grace. False when it is not running."""
        run = self._runs.get(run_id)
        if run is None or run.finished or run.process is None:
            return False
        run.cancelled = True
        await self._end(run)
        return True

    async def current(self) -> CurrentRun:
        """The latest run since the cell started."""
        run = self._latest
        if run is None:
            return CurrentRun("", False, ())
        return CurrentRun(run.run_id, not run.finished, run.names)

    async def aclose(self, grace_s: float | None = None) -> None:
        """End a run that is going on (SIGINT, SIGKILL after `grace_s`) and stop reading;
        idempotent."""
        self._closed = True
        if self._latest is not None and not self._latest.finished:
            await self._end(self._latest, grace_s)
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    def statistics(self) -> dict[str, object]:
        """The latest run, for diagnostics."""
        run = self._latest
        return {
            "latest_run": run.run_id if run else None,
            "running": bool(run and not run.finished),
            "runner_pid": run.process.pid if run and run.process and not run.finished else None,
            "dropped_lines": self._dropped_lines,
        }

    # ----------------------------------------------------------------- the runner

    async def _read_library(self) -> tuple[tuple[DrillInfo, str], ...]:
        try:
            process = await asyncio.create_subprocess_exec(
                *self._runner,
                "list",
                "--json",
                stdin=asyncio.subprocess.DEVNULL,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
                preexec_fn=die_with_parent,
            )
        except OSError as err:
            raise LibraryUnavailable(f"the drill runner could not start: {err}") from err
        try:
            out, err_text = await asyncio.wait_for(process.communicate(), LIBRARY_TIMEOUT_S)
        except TimeoutError as err:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()
            raise LibraryUnavailable(
                f"the drill runner did not list its library within {LIBRARY_TIMEOUT_S:g} s"
            ) from err
        if process.returncode != 0:
            last = err_text.decode(errors="replace").strip().splitlines()[-1:] or [""]
            raise LibraryUnavailable(
                f"the drill runner could not list its library (exit {process.returncode}): "
                f"{last[0][:300]}"
            )
        try:
            listed = json.loads(out)
            drills = tuple(
                (DrillInfo(str(item["name"]), str(item.get("description", ""))), str(item["file"]))
                for item in listed
            )
        except (ValueError, TypeError, KeyError) as err:
            problem = f"the drill runner's library list is not readable: {err}"
            raise LibraryUnavailable(problem) from err
        return drills

    async def _spawn(self, run: _Run) -> None:
        self._reports.mkdir(mode=0o700, parents=True, exist_ok=True)
        argv = [
            *self._runner,
            "run",
            "--cell",
            self._console_url,
            "--state-dir",
            str(self._state_dir),
            "--report",
            str(run.report_dir),
            "--progress",
            "json",
            # The library's files for the names, after `--`: never read as an option.
            "--",
            *run.files,
        ]
        run.process = await asyncio.create_subprocess_exec(
            *argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE
            if self._follow_stderr is not None
            else asyncio.subprocess.DEVNULL,
            preexec_fn=die_with_parent,
            # Its own process group, so a cancel reaches whatever it started too.
            start_new_session=True,
        )
        if self._follow_stderr is not None and run.process.stderr is not None:
            self._follow_stderr("drills", run.process.stderr)
        log.info("drill run started", extra={"run": run.run_id, "pid": run.process.pid})
        self._spawn_task(self._follow(run))

    async def _follow(self, run: _Run) -> None:
        """Keep the runner's progress lines until it exits, then note how it ended."""
        process = run.process
        assert process is not None and process.stdout is not None
        try:
            await self._read_lines(run, process.stdout)
        finally:
            code = await process.wait()
            run.exit_code = code
            run.finished = True
            run.done.set()
            outcome = "cancelled" if run.cancelled else ("passed" if code == 0 else "failed")
            log.info(
                "drill run ended", extra={"run": run.run_id, "exit_code": code, "outcome": outcome}
            )
            with contextlib.suppress(Exception):
                await self._ledger("drill.run_end", outcome, {"run": run.run_id, "exit_code": code})

    async def _read_lines(self, run: _Run, stdout: asyncio.StreamReader) -> None:
        pending = b""
        cutting = False  # inside a line that is already too long: skip to its end
        while True:
            chunk = await stdout.read(64 * 1024)
            if not chunk:
                break
            pending += chunk
            while True:
                end = pending.find(b"\n")
                if end < 0:
                    break
                line, pending = pending[:end], pending[end + 1 :]
                if cutting:
                    cutting = False
                    continue
                self._take(run, line)
            if len(pending) > MAX_LINE_BYTES:
                if not cutting:
                    self._drop(run, f"a progress line over {MAX_LINE_BYTES} bytes")
                cutting = True
                pending = b""
        if pending and not cutting:
            self._take(run, pending)

    def _take(self, run: _Run, line: bytes) -> None:
        if len(line) > MAX_LINE_BYTES:
            self._drop(run, f"a progress line over {MAX_LINE_BYTES} bytes")
            return
        text = line.decode("utf-8", errors="replace").strip()
        if not text:
            return
        try:
            value = json.loads(text)
        except ValueError:
            value = None
        if not isinstance(value, dict) or not isinstance(value.get("event"), str):
            self._drop(run, "a progress line that is not a JSON object with an event")
            return
        run.keep(json.dumps(value, ensure_ascii=True, separators=(",", ":")))

    def _drop(self, run: _Run, what: str) -> None:
        self._dropped_lines += 1
        log.warning("drill run %s: dropped %s", run.run_id, what)

    async def _end(self, run: _Run, grace_s: float | None = None) -> None:
        process = run.process
        if process is None:
            return
        grace_s = self._cancel_grace_s if grace_s is None else grace_s
        for signum, wait_s in ((signal.SIGINT, grace_s), (signal.SIGKILL, 2.0)):
            if process.returncode is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signum)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(run.done.wait(), wait_s)
        if not run.done.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(run.done.wait(), 1.0)

    # ----------------------------------------------------------------- helpers

    def _keep_run(self, run: _Run) -> None:
        self._runs[run.run_id] = run
        self._latest = run
        while len(self._runs) > MAX_KEPT_RUNS:
            self._runs.popitem(last=False)

    async def _ledger(self, action: str, result: str, parameters: dict[str, object]) -> None:
        if self._record is not None:
            await self._record(action, result, parameters)

    def _spawn_task(self, coro: Awaitable[None]) -> None:
        task: asyncio.Task[None] = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)


def _new_run_id() -> str:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return f"{stamp}-{secrets.token_hex(3)}"


def drill_host_for(
    settings: Settings, python: str, record: Record, follow_stderr: FollowStderr
) -> DrillHost | None:
    """The launcher's drill bench: in --sim only, where the runner is its child."""
    if not settings.sim:
        return None
    return DrillHost(
        console_url=console_url(settings),
        state_dir=settings.state_path,
        runner=(python, "-m", RUNNER_MODULE),
        record=record,
        follow_stderr=follow_stderr,
    )


def own_server(capability: str, drills: DrillHost | None) -> DrillBenchServer:
    """A server of what the launcher serves itself: the drill bench, in --sim only."""
    if capability != "drillBench" or drills is None:
        raise LookupError(f"the launcher serves no {capability} in this cell")
    return DrillBenchServer(drills)
