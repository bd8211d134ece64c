"""The drill reports: `report.json`, `junit.xml` and a self-contained `index.html`.

All three are written from a `RunResult` and nothing else. `report.json` is the record: the
console's drills page and the runner's tests read it back, so `run_from_json(run_to_json(run))`
gives back an equal `RunResult`. The two others are views of it, for CI and for the people who
sign off a site acceptance test.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._report_html import run_html
from ._report_junit import run_junit
from ._results import (
    DrillResult,
    Lane,
    LedgerRange,
    Outcome,
    RunResult,
    StepResult,
    TimelineEvent,
)

REPORT_FORMAT = "cell-drill-report/1"
REPORT_JSON = "report.json"
JUNIT_XML = "junit.xml"
INDEX_HTML = "index.html"


class ReportFormatError(ValueError):
    """A report.json that is not one this code writes (another format, or a field missing)."""


def write_report(run: RunResult, directory: Path) -> None:
    """Write report.json, junit.xml and index.html into DIRECTORY (created if missing)."""
    directory.mkdir(parents=True, exist_ok=True)
    record = json.dumps(run_to_json(run), indent=2, ensure_ascii=False, allow_nan=False)
    # The record first: if writing the views fails, what happened is still on disk.
    _write_atomically(directory / REPORT_JSON, record + "\n")
    _write_atomically(directory / JUNIT_XML, run_junit(run))
    _write_atomically(directory / INDEX_HTML, run_html(run))


def _write_atomically(path: Path, text: str) -> None:
    """Write to a temporary file beside PATH, then rename: a reader sees the old file or the new."""
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
            # mkstemp makes the file private; a report is for anyone who may read the folder.
            os.fchmod(file.fileno(), 0o644)
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


# ----------------------------------------------------------------------------- to JSON


def run_to_json(run: RunResult) -> dict[str, Any]:
    """The run as report.json holds it: fixed keys in field order, enums as their values."""
    return {
        "format": REPORT_FORMAT,
        "passed": run.passed,  # derived, for readers that do not recompute it; ignored on read
        "started_at": run.started_at,
        "finished_at": run.finished_at,
        "cell": _jsonable(run.cell),
        "drills": [_drill_to_json(drill) for drill in run.drills],
    }


def _drill_to_json(drill: DrillResult) -> dict[str, Any]:
    return {
        "name": drill.name,
        "file": drill.file,
        "description": drill.description,
        "started_at": drill.started_at,
        "duration_ms": drill.duration_ms,
        "outcome": drill.outcome.value,
        "message": drill.message,
        "steps": [_step_to_json(step) for step in drill.steps],
        "timeline": [_event_to_json(event) for event in drill.timeline],
        "ledger": None if drill.ledger is None else _ledger_to_json(drill.ledger),
    }


def _step_to_json(step: StepResult) -> dict[str, Any]:
    return {
        "index": step.index,
        "line": step.line,
        "kind": step.kind,
        "summary": step.summary,
        "outcome": step.outcome.value,
        "started_ms": step.started_ms,
        "ended_ms": step.ended_ms,
        "expected": None if step.expected is None else _jsonable(step.expected),
        "observed": None if step.observed is None else _jsonable(step.observed),
        "reaction_ms": step.reaction_ms,
        "limit_ms": step.limit_ms,
        "cause": step.cause,
        "message": step.message,
    }


def _event_to_json(event: TimelineEvent) -> dict[str, Any]:
    return {
        "t_ms": event.t_ms,
        "lane": event.lane.value,
        "label": event.label,
        "detail": _jsonable(event.detail),
    }


def _ledger_to_json(ledger: LedgerRange) -> dict[str, Any]:
    return {
        "first_seq": ledger.first_seq,
        "last_seq": ledger.last_seq,
        "entries": ledger.entries,
        "verified": ledger.verified,
        "verify_reason": ledger.verify_reason,
    }


def _jsonable(value: object) -> Any:
    """VALUE as JSON can hold it: what the cell sent stays as it was, anything else as text.

    Observed values come from the cell and the mock; a report must still be written when one of
    them is not plain JSON (a tuple, bytes, an enum), so those become lists and text.
    """
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, Mapping):
        return {str(key): _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    return str(value)


# ----------------------------------------------------------------------------- from JSON


def run_from_json(data: Mapping[str, Any]) -> RunResult:
    """The run a report.json holds; raises ReportFormatError for another format or a bad field."""
    if data.get("format") != REPORT_FORMAT:
        raise ReportFormatError(f"not a {REPORT_FORMAT} report: format is {data.get('format')!r}")
    return RunResult(
        started_at=_text(data, "started_at"),
        finished_at=_text(data, "finished_at"),
        cell=_object(data, "cell"),
        drills=tuple(_drill_from_json(item) for item in _objects(data, "drills")),
    )


def _drill_from_json(data: Mapping[str, Any]) -> DrillResult:
    ledger = data.get("ledger")
    return DrillResult(
        name=_text(data, "name"),
        file=_text(data, "file"),
        description=_text(data, "description"),
        started_at=_text(data, "started_at"),
        duration_ms=_number(data, "duration_ms"),
        outcome=_outcome(data),
        steps=tuple(_step_from_json(item) for item in _objects(data, "steps")),
        timeline=tuple(_event_from_json(item) for item in _objects(data, "timeline")),
        ledger=None if ledger is None else _ledger_from_json(_as_object(ledger, "ledger")),
        message=_text(data, "message"),
    )


def _step_from_json(data: Mapping[str, Any]) -> StepResult:
    return StepResult(
        index=_integer(data, "index"),
        line=_integer(data, "line"),
        kind=_text(data, "kind"),
        summary=_text(data, "summary"),
        outcome=_outcome(data),
        started_ms=_number(data, "started_ms"),
        ended_ms=_number(data, "ended_ms"),
        expected=_optional_object(data, "expected"),
        observed=_optional_object(data, "observed"),
        reaction_ms=None if data.get("reaction_ms") is None else _number(data, "reaction_ms"),
        limit_ms=None if data.get("limit_ms") is None else _integer(data, "limit_ms"),
        cause=_text(data, "cause"),
        message=_text(data, "message"),
    )


def _event_from_json(data: Mapping[str, Any]) -> TimelineEvent:
    lane = _text(data, "lane")
    try:
        parsed_lane = Lane(lane)
    except ValueError:
        raise ReportFormatError(f"unknown timeline lane {lane!r}") from None
    return TimelineEvent(
        t_ms=_number(data, "t_ms"),
        lane=parsed_lane,
        label=_text(data, "label"),
        detail=_object(data, "detail"),
    )


def _ledger_from_json(data: Mapping[str, Any]) -> LedgerRange:
    first, last = data.get("first_seq"), data.get("last_seq")
    verified = data.get("verified")
    if not isinstance(verified, bool):
        raise ReportFormatError(f"ledger.verified must be true or false, not {verified!r}")
    return LedgerRange(
        first_seq=None if first is None else _integer(data, "first_seq"),
        last_seq=None if last is None else _integer(data, "last_seq"),
        entries=_integer(data, "entries"),
        verified=verified,
        verify_reason=_text(data, "verify_reason"),
    )


def _outcome(data: Mapping[str, Any]) -> Outcome:
    value = _text(data, "outcome")
    try:
        return Outcome(value)
    except ValueError:
        raise ReportFormatError(f"unknown outcome {value!r}") from None


def _text(data: Mapping[str, Any], key: str) -> str:
    value = data.get(key)
    if not isinstance(value, str):
        raise ReportFormatError(f"{key} must be text, not {value!r}")
    return value


def _number(data: Mapping[str, Any], key: str) -> float:
    value = data.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ReportFormatError(f"{key} must be a number, not {value!r}")
    # An integral float is written as `14.0` and read back as a float; an int stays an int.
    return value


def _integer(data: Mapping[str, Any], key: str) -> int:
    value = data.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ReportFormatError(f"{key} must be a whole number, not {value!r}")
    return value


def _object(data: Mapping[str, Any], key: str) -> dict[str, Any]:
    return _as_object(data.get(key), key)


def _optional_object(data: Mapping[str, Any], key: str) -> dict[str, Any] | None:
    value = data.get(key)
    return None if value is None else _as_object(value, key)


def _as_object(value: object, key: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ReportFormatError(f"{key} must be an object, not {value!r}")
    return value


def _objects(data: Mapping[str, Any], key: str) -> list[dict[str, Any]]:
    value = data.get(key)
    if not isinstance(value, list):
        raise ReportFormatError(f"{key} must be a list, not {value!r}")
    return [_as_object(item, f"{key}[{i}]") for i, item in enumerate(value)]
