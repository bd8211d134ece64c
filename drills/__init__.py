"""Fault drills against a simulated cell: drill files, the runner, the reports.

A client of the cell from the outside, like a commissioning engineer's laptop: it speaks the
console's HTTP API, OPC UA as the MES, and the mock PLC's control socket. Nothing of the
supervisor imports it; `cell drill ...` runs `python -m drills ...`.
"""

from drills._library import library, library_dir
from drills._model import Drill, DrillFileError, Problem
from drills._parse import load_drill, load_drills
from drills._report import run_from_json, run_to_json, write_report
from drills._results import DrillResult, Outcome, RunResult, StepResult

__all__ = [
    "Drill",
    "DrillFileError",
    "DrillResult",
    "Outcome",
    "Problem",
    "RunResult",
    "StepResult",
    "library",
    "library_dir",
    "load_drill",
    "load_drills",
    "run_from_json",
    "run_to_json",
    "write_report",
]
