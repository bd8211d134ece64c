"""`python -m drills` (and `cell drill`): run, list, check, reference.

Exit status: 0 every drill passed; 1 a drill failed or errored; 2 malformed drill files (every
problem printed before anything is started), a usage error, or a cell that is not simulated.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from drills._cellproc import CellRefused
from drills._model import Drill, DrillFileError
from drills._results import DrillResult, Outcome, RunResult, StepResult
from drills._runner import RunOptions, run_drills

log = logging.getLogger("drills")

EXIT_PASSED, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cell drill", description="Fault drills against a simulated cell."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log what the runner does")
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="run drill files (or --all, the standard library)")
    run.add_argument(
        "paths",
        nargs="*",
        metavar="FILE|DIR|NAME",
        help="drill files, folders of them, or names of drills in the library",
    )
    run.add_argument("--all", action="store_true", help="run the standard library")
    run.add_argument("--cell", metavar="URL", help="a running simulated cell's console URL")
    run.add_argument(
        "--state-dir", type=Path, metavar="DIR", help="that cell's state folder (its run.json)"
    )
    run.add_argument("--report", type=Path, metavar="DIR", help="write the report here")
    run.add_argument("--progress", choices=("text", "json"), default="text")
    run.add_argument("--plc-protocol", choices=("modbus", "opcua"), default="modbus")
    listing = commands.add_parser("list", help="the standard library's drills")
    listing.add_argument("--json", action="store_true", help="as JSON")
    check = commands.add_parser("check", help="parse drill files only")
    check.add_argument("paths", nargs="+", metavar="FILE")
    reference = commands.add_parser("reference", help="the drill-file reference (docs)")
    reference.add_argument("--write", type=Path, metavar="FILE", help="splice it into FILE")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status."""
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(levelname)s %(name)s: %(message)s",
    )
    # asyncua logs every revised session value, and a lost connection (a drill killing the MES
    # gateway) with tracebacks; the drill's own steps say what happened.
    logging.getLogger("asyncua").setLevel(logging.INFO if args.verbose else logging.CRITICAL)
    try:
        if args.command == "run":
            return _run(args)
        if args.command == "list":
            return _list(args.json)
        if args.command == "check":
            return _check(args.paths)
        return _reference(args.write)
    except DrillFileError as err:
        for problem in err.problems:
            print(problem, file=sys.stderr)
        return EXIT_USAGE
    except CellRefused as err:
        print(f"cell drill: refused: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_FAILED
    except BrokenPipeError:
        # The reader went away (`| head`): nothing more to say, and nowhere to say it.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_FAILED
    except Exception as err:  # never a traceback to the user; the log has it with -v
        log.debug("unexpected error", exc_info=True)
        print(f"cell drill: error: {err!r}", file=sys.stderr)
        return EXIT_FAILED


def _load(paths: Sequence[Path]) -> list[Drill]:
    from drills._parse import load_drills

    return list(load_drills(list(paths)))


def _is_name(word: str) -> bool:
    """Whether a command-line word can be a drill's name rather than a path."""
    return "/" not in word and not word.endswith(".toml")


def _library() -> list[Drill]:
    from drills._library import library

    return list(library())


def _run(args: argparse.Namespace) -> int:
    if not args.paths and not args.all:
        print("cell drill run: give drill files or folders, or --all", file=sys.stderr)
        return EXIT_USAGE
    # A word that is no file names a drill of the library (the console's page runs them so).
    paths = [Path(p) for p in args.paths if Path(p).exists() or not _is_name(p)]
    names = [p for p in args.paths if not Path(p).exists() and _is_name(p)]
    # Every file is checked before anything starts (DrillFileError: exit 2, nothing touched).
    drills = _load(paths) if paths else []
    if names or args.all:
        library = {d.name: d for d in _library()}
        unknown = [n for n in names if n not in library]
        if unknown:
            for name in unknown:
                print(
                    f"cell drill run: {name}: no such file, and no drill of that name in the "
                    "library (cell drill list)",
                    file=sys.stderr,
                )
            return EXIT_USAGE
        chosen = list(library) if args.all else names
        named = {d.name for d in drills}
        drills += [library[n] for n in dict.fromkeys(chosen) if n not in named]
    if not drills:
        print("cell drill run: no drill files found", file=sys.stderr)
        return EXIT_USAGE
    if args.report is not None:
        args.report.mkdir(parents=True, exist_ok=True)
    options = RunOptions(
        cell_url=args.cell,
        state_dir=args.state_dir,
        report_dir=args.report,
        plc_protocol=args.plc_protocol,
    )
    progress: JsonProgress | TextProgress = (
        JsonProgress(sys.stdout) if args.progress == "json" else TextProgress(sys.stdout)
    )
    result = asyncio.run(run_drills(drills, options, progress))
    report = None
    if args.report is not None:
        report = str(args.report)
        try:
            from drills._report import write_report

            write_report(result, args.report)
        except Exception as err:  # the run's verdict stands; say why there is no report
            log.error("report not written to %s: %r", args.report, err)
            report = None
    progress.run_end(result, report)
    return EXIT_PASSED if result.passed else EXIT_FAILED


def _list(as_json: bool) -> int:
    drills = _library()
    rows = [{"name": d.name, "file": d.file, "description": d.description} for d in drills]
    if as_json:
        print(json.dumps(rows, indent=2))
    else:
        width = max((len(r["name"]) for r in rows), default=0)
        for row in rows:
            print(f"{row['name']:<{width}}  {row['file']}  {row['description']}")
    return EXIT_PASSED


def _check(paths: Sequence[str]) -> int:
    drills = _load([Path(p) for p in paths])
    for drill in drills:
        print(f"{drill.file}: {drill.name}: {len(drill.steps)} steps, ok")
    return EXIT_PASSED


def _reference(write: Path | None) -> int:
    from drills._reference import render_reference, splice_reference

    if write is None:
        print(render_reference())
        return EXIT_PASSED
    write.write_text(splice_reference(write.read_text()))
    return EXIT_PASSED


# ----------------------------------------------------------------------------- progress


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f} ms"


class TextProgress:
    """One line per step as it ends; failures with what was expected and what was seen."""

    def __init__(self, out: TextIO) -> None:
        self._out = out
        self._steps: dict[str, int] = {}

    def _line(self, text: str) -> None:
        print(text, file=self._out, flush=True)

    def run_start(self, drills: Sequence[Drill], cell: dict[str, Any]) -> None:
        """The run's header."""
        where = "a fresh simulated cell" if cell.get("fresh") else "the cell"
        self._line(f"{len(drills)} drill(s) on {where} at {cell.get('url')}")

    def drill_start(self, drill: Drill) -> None:
        """A drill's header."""
        self._steps[drill.name] = len(drill.steps)
        self._line(f"{drill.name}: {drill.description}")

    def step(self, drill: Drill, result: StepResult) -> None:
        """`e-stop mid-cycle  3/7  expect ...  PASSED in 14 ms (limit 1000 ms)`."""
        head = f"{drill.name}  {result.index}/{len(drill.steps)}  {result.summary}  "
        outcome = result.outcome.value.upper()
        if result.outcome is Outcome.PASSED and result.reaction_ms is not None:
            tail = f"{outcome} in {_ms(result.reaction_ms)} (limit {result.limit_ms} ms)"
        elif result.outcome is Outcome.PASSED:
            tail = f"{outcome} ({result.message})"
        elif result.outcome is Outcome.FAILED:
            tail = (
                f"{outcome}: expected {json.dumps(result.expected)}, "
                f"observed {json.dumps(result.observed)}: {result.message}"
            )
        elif result.outcome is Outcome.ERROR:
            tail = f"{outcome}: {result.message}"
        else:
            tail = outcome
        self._line(head + tail)

    def drill_end(self, result: DrillResult) -> None:
        """The drill's verdict."""
        skipped = sum(1 for s in result.steps if s.outcome is Outcome.SKIPPED)
        extra = f", {skipped} step(s) skipped" if skipped else ""
        message = f": {result.message}" if result.message else ""
        self._line(
            f"{result.name}  {result.outcome.value.upper()} in {result.duration_ms / 1000:.1f} s"
            f"{extra}{message}"
        )

    def run_end(self, run: RunResult, report: str | None) -> None:
        """The run's verdict."""
        counts = {o: sum(1 for d in run.drills if d.outcome is o) for o in Outcome}
        where = f"; report in {report}" if report else ""
        self._line(
            f"{len(run.drills)} drill(s): {counts[Outcome.PASSED]} passed, "
            f"{counts[Outcome.FAILED]} failed, {counts[Outcome.ERROR]} errors{where}"
        )


class JsonProgress:
    """The JSON lines of `drills._results` (PROGRESS_EVENTS), one per line, flushed."""

    def __init__(self, out: TextIO) -> None:
        self._out = out

    def _emit(self, event: dict[str, Any]) -> None:
        self._out.write(json.dumps(event) + "\n")
        self._out.flush()

    def run_start(self, drills: Sequence[Drill], cell: dict[str, Any]) -> None:
        """`run-start`."""
        self._emit({"event": "run-start", "drills": [d.name for d in drills], "cell": cell})

    def drill_start(self, drill: Drill) -> None:
        """`drill-start`."""
        self._emit({"event": "drill-start", "drill": drill.name, "steps": len(drill.steps)})

    def step(self, drill: Drill, result: StepResult) -> None:
        """`step`."""
        self._emit(
            {
                "event": "step",
                "drill": drill.name,
                "index": result.index,
                "kind": result.kind,
                "summary": result.summary,
                "outcome": result.outcome.value,
                "reaction_ms": result.reaction_ms,
                "limit_ms": result.limit_ms,
                "message": result.message,
            }
        )

    def drill_end(self, result: DrillResult) -> None:
        """`drill-end`."""
        self._emit(
            {
                "event": "drill-end",
                "drill": result.name,
                "outcome": result.outcome.value,
                "duration_ms": result.duration_ms,
                "message": result.message,
            }
        )

    def run_end(self, run: RunResult, report: str | None) -> None:
        """`run-end`."""
        self._emit({"event": "run-end", "passed": run.passed, "report": report})
