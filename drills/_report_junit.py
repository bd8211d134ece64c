"""junit.xml: one test case per drill, for CI.

The shape CI servers read (Jenkins, GitLab, GitHub test reporters): `<testsuites>` holding one
`<testsuite name="drills">`, a `<failure>` for a drill whose expectation did not hold and an
`<error>` for one that could not run, the step lines in `<system-out>`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

from ._report_text import (
    failure_text,
    first_bad_step,
    passed_count,
    printable,
    step_line,
)
from ._results import DrillResult, Outcome, RunResult


def run_junit(run: RunResult) -> str:
    """The run as a junit.xml document (text, with its XML declaration)."""
    failures = sum(1 for d in run.drills if d.outcome is Outcome.FAILED)
    errors = sum(1 for d in run.drills if d.outcome is Outcome.ERROR)
    total_s = sum(d.duration_ms for d in run.drills) / 1000
    suites = ET.Element(
        "testsuites",
        _attributes(
            name="cell drill run",
            tests=str(len(run.drills)),
            failures=str(failures),
            errors=str(errors),
            time=f"{total_s:.3f}",
        ),
    )
    suite = ET.SubElement(
        suites,
        "testsuite",
        _attributes(
            name="drills",
            tests=str(len(run.drills)),
            failures=str(failures),
            errors=str(errors),
            skipped="0",
            time=f"{total_s:.3f}",
            timestamp=run.started_at,
        ),
    )
    properties = ET.SubElement(suite, "properties")
    for key, value in sorted(run.cell.items()):
        ET.SubElement(properties, "property", _attributes(name=f"cell.{key}", value=str(value)))
    ET.SubElement(
        properties,
        "property",
        _attributes(name="drills.passed", value=f"{passed_count(run)} of {len(run.drills)}"),
    )
    for drill in run.drills:
        _add_case(suite, drill)
    ET.indent(suites)
    body = ET.tostring(suites, encoding="unicode")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + body + "\n"


def _add_case(suite: ET.Element, drill: DrillResult) -> None:
    case = ET.SubElement(
        suite,
        "testcase",
        _attributes(
            classname="drills",
            name=drill.name,
            file=drill.file,
            time=f"{drill.duration_ms / 1000:.3f}",
        ),
    )
    bad = first_bad_step(drill)
    if drill.outcome is Outcome.FAILED:
        failure = ET.SubElement(case, "failure", _attributes(message=_headline(drill)))
        failure.text = printable(failure_text(bad) if bad is not None else drill.message)
    elif drill.outcome is Outcome.ERROR:
        error = ET.SubElement(case, "error", _attributes(message=_headline(drill)))
        details = [drill.message] if drill.message else []
        if bad is not None:
            details.append(failure_text(bad))
        error.text = printable("\n".join(details))
    out = ET.SubElement(case, "system-out")
    lines = [f"{drill.name} ({drill.file}) started {drill.started_at}: {drill.outcome.value}"]
    lines += [step_line(step) for step in drill.steps]
    if drill.ledger is not None:
        ledger = drill.ledger
        verdict = "verified" if ledger.verified else f"NOT verified: {ledger.verify_reason}"
        lines.append(
            f"ledger seq {ledger.first_seq}..{ledger.last_seq} ({ledger.entries} entries), "
            + verdict
        )
    out.text = printable("\n".join(lines))


def _headline(drill: DrillResult) -> str:
    """`step 5: <why>` for the failing step, or the drill's own message."""
    bad = first_bad_step(drill)
    if bad is None:
        return drill.message or drill.outcome.value
    why = bad.message or bad.summary
    return f"step {bad.index}: {why}"


def _attributes(**values: str) -> dict[str, str]:
    return {key: printable(value) for key, value in values.items()}
