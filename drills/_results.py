"""What a drill run leaves behind: per step the expected and observed values and the measured
reaction, a timeline of what the cell did, and the ledger range it covers.

The runner (`_runner.py`) fills these in; the reports (`report.json`, `junit.xml`, `index.html`)
and the progress lines are written from them and nothing else. Times are milliseconds since the
drill began (`t_ms`, monotonic), plus one wall-clock start per drill for the auditor.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any


class Outcome(enum.Enum):
    """How a step or a drill ended."""

    DONE = "done"  # an action that was carried out
    PASSED = "passed"  # an expectation that held
    FAILED = "failed"  # an expectation that did not hold
    ERROR = "error"  # an action that could not be carried out, or the drill could not run
    SKIPPED = "skipped"  # a step after a failure or error (never counted as passed)


class Lane(enum.Enum):
    """The rows of the timeline."""

    SAFETY = "safety"  # the console's safety OK/NOT OK and reasons; the mock's SAFETY_STATUS bits
    ROBOT = "robot"  # ROBOT_MODE from the mock
    COMMAND = "command"  # the mock's command journal: executed, or refused with its result
    ALARM = "alarm"  # alarms raised, acknowledged, cleared, reset
    JOB = "job"  # job states and substates
    APPROVAL = "approval"  # approval requests and their states
    OPCUA = "opcua"  # job status events seen by the runner's OPC UA client
    STEP = "step"  # the drill's own actions and expectation verdicts


@dataclass(frozen=True, slots=True)
class TimelineEvent:
    """One thing that happened, on one lane, at `t_ms`."""

    t_ms: float
    lane: Lane
    label: str  # short, e.g. "NOT OK", "safety-stop", "START refused (2)", "estop_tripped raised"
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class StepResult:
    """One step as it ran."""

    index: int
    line: int
    kind: str  # the step's key: "inject", "wait_ms", "expect.safety", ...
    summary: str  # one line: `inject estop circuit=0`, `expect safety ok=false within 1000 ms`
    outcome: Outcome
    started_ms: float
    ended_ms: float
    expected: dict[str, Any] | None = None  # expectations: what the file asked for
    observed: dict[str, Any] | None = None  # what was seen last (or when it first held)
    reaction_ms: float | None = None  # from the cause's start to when it first held
    limit_ms: int | None = None
    cause: str = ""  # the action it reacted to, e.g. "inject estop" (step 2)
    message: str = ""  # why it failed or errored; the reaction sentence when it passed


@dataclass(frozen=True, slots=True)
class LedgerRange:
    """The ledger entries written while the drill ran, and the chain's verdict after it."""

    first_seq: int | None
    last_seq: int | None
    entries: int
    verified: bool
    verify_reason: str


@dataclass(frozen=True, slots=True)
class DrillResult:
    """One drill as it ran."""

    name: str
    file: str
    description: str
    started_at: str  # ISO 8601 UTC wall time of t_ms = 0
    duration_ms: float
    outcome: Outcome  # PASSED, FAILED or ERROR
    steps: tuple[StepResult, ...]
    timeline: tuple[TimelineEvent, ...]
    ledger: LedgerRange | None
    message: str = ""  # for ERROR: why the drill could not run (setup, cell restore)


@dataclass(frozen=True, slots=True)
class RunResult:
    """A `cell drill run`: which cell, which drills, the verdict."""

    started_at: str
    finished_at: str
    cell: dict[str, Any]  # {"url", "fresh": bool, "plc_protocol", "version"}
    drills: tuple[DrillResult, ...]

    @property
    def passed(self) -> bool:
        """Whether every drill passed."""
        return bool(self.drills) and all(d.outcome is Outcome.PASSED for d in self.drills)


# Progress lines (`--progress json`, and the console's drills page), one JSON object each:
#   {"event": "run-start", "drills": [name, ...], "cell": {...}}
#   {"event": "drill-start", "drill": name, "steps": N}
#   {"event": "step", "drill": name, "index": i, "kind": ..., "summary": ..., "outcome": ...,
#    "reaction_ms": x|null, "limit_ms": n|null, "message": ...}
#   {"event": "drill-end", "drill": name, "outcome": ..., "duration_ms": x, "message": ...}
#   {"event": "run-end", "passed": bool, "report": DIR|null}
PROGRESS_EVENTS = ("run-start", "drill-start", "step", "drill-end", "run-end")
