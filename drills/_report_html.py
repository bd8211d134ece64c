"""index.html: the run for the people who sign it off, one self-contained page.

No script, no font, no image, no URL: the page is read months later on a laptop with no network,
and printed for the acceptance file. Everything that came from a drill file or the cell is
escaped; it is text, never markup.
"""

from __future__ import annotations

import html

from ._report_css import REPORT_CSS
from ._report_svg import timeline_svg
from ._report_text import (
    as_json_text,
    differences,
    format_duration,
    format_ms,
    format_wall,
    is_expectation,
    passed_count,
    printable,
    reaction_sentence,
)
from ._results import DrillResult, LedgerRange, Outcome, RunResult, StepResult

NOT_A_SAFETY_FUNCTION = (
    "The cell supervisor is not a safety function: the safety PLC, the robot controller's safety "
    "board and the hard-wired e-stop circuit remain the only safety layer. These drills ran "
    "against a simulated cell (the mock PLC and its simulated robot), not against plant hardware; "
    "they show how the supervisor, its console and its MES interface react to faults."
)

# The page may style itself and nothing more, wherever it is opened: were a value from a drill
# file ever to slip past the escaping, it could still run no script and fetch nothing.
PAGE_CSP = (
    "default-src 'none'; style-src 'unsafe-inline'; img-src data:; base-uri 'none'; "
    "form-action 'none'"
)

_KNOWN_CELL_KEYS = ("url", "fresh", "plc_protocol", "version")


def _e(text: object) -> str:
    return html.escape(printable(str(text)), quote=True)


def _outcome(outcome: Outcome) -> str:
    word = outcome.value.upper() if outcome in (Outcome.FAILED, Outcome.ERROR) else outcome.value
    return f'<span class="outcome {outcome.value}">{_e(word)}</span>'


def _anchor(index: int) -> str:
    return f"drill-{index}"


def run_html(run: RunResult) -> str:
    """The run as one HTML5 page (text)."""
    passed = passed_count(run)
    verdict = "PASSED" if run.passed else "FAILED"
    count = f"{passed} of {len(run.drills)} drills passed"
    head = (
        "<!DOCTYPE html>\n"
        '<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f'<meta http-equiv="Content-Security-Policy" content="{PAGE_CSP}">\n'
        f"<title>{_e(f'Drill report: {verdict}, {count}, {format_wall(run.started_at)}')}</title>\n"
        f"<style>\n{REPORT_CSS}</style>\n</head>\n"
    )
    body = [
        "<body>",
        '<header class="run">',
        "<h1>Fault drill report</h1>",
        f'<p class="verdict {verdict.lower()}" id="verdict"><strong>{verdict}</strong> · '
        f"{_e(count)}</p>",
        _run_facts(run),
        f'<p class="notice" role="note">{_e(NOT_A_SAFETY_FUNCTION)}</p>',
        "</header>",
        "<main>",
        _summary_table(run),
        *(_drill_section(drill, i) for i, drill in enumerate(run.drills, start=1)),
        "</main>",
        "<footer><p>Report format <code>cell-drill-report/1</code>. The same run is in "
        "<code>report.json</code> (the record) and <code>junit.xml</code> (for CI) beside this "
        "page. Times on the timelines are milliseconds since each drill began (monotonic); wall "
        "times are UTC.</p></footer>",
        "</body>",
        "</html>",
    ]
    return head + "\n".join(body) + "\n"


def _run_facts(run: RunResult) -> str:
    cell = run.cell
    fresh = cell.get("fresh")
    instance = (
        "a fresh cell, started for this run"
        if fresh is True
        else "an existing cell, already running"
        if fresh is False
        else "not recorded"
    )
    rows = [
        ("Run started", format_wall(run.started_at)),
        ("Run finished", format_wall(run.finished_at)),
        ("Cell", str(cell.get("url", "not recorded"))),
        ("Cell instance", instance),
        ("PLC protocol", str(cell.get("plc_protocol", "not recorded"))),
        ("Supervisor version", str(cell.get("version", "not recorded"))),
    ]
    rows += [(key, str(value)) for key, value in cell.items() if key not in _KNOWN_CELL_KEYS]
    items = "".join(f"<div><dt>{_e(k)}</dt><dd>{_e(v)}</dd></div>" for k, v in rows)
    return f'<dl class="facts">{items}</dl>'


def _summary_table(run: RunResult) -> str:
    rows = []
    for i, drill in enumerate(run.drills, start=1):
        expectations = [s for s in drill.steps if is_expectation(s)]
        held = sum(1 for s in expectations if s.outcome is Outcome.PASSED)
        rows.append(
            f'<tr class="{drill.outcome.value}">'
            f'<td><a href="#{_anchor(i)}">{_e(drill.name)}</a></td>'
            f"<td>{_outcome(drill.outcome)}</td>"
            f'<td class="num">{_e(format_duration(drill.duration_ms))}</td>'
            f'<td class="num">{len(drill.steps)}</td>'
            f'<td class="num">{held} of {len(expectations)}</td>'
            f"<td>{_e(drill.file)}</td></tr>"
        )
    if not rows:
        rows.append('<tr><td colspan="6">No drill ran.</td></tr>')
    return (
        '<section class="summary" aria-labelledby="summary-title">'
        '<h2 id="summary-title">Drills</h2>'
        '<table class="drills"><thead><tr><th scope="col">Drill</th><th scope="col">Outcome</th>'
        '<th scope="col" class="num">Duration</th><th scope="col" class="num">Steps</th>'
        '<th scope="col" class="num">Expectations held</th><th scope="col">File</th></tr>'
        f"</thead><tbody>{''.join(rows)}</tbody></table></section>"
    )


def _drill_section(drill: DrillResult, index: int) -> str:
    anchor = _anchor(index)
    facts = [
        ("What the plant should see", drill.description or "(no description)"),
        ("File", drill.file),
        ("Started", format_wall(drill.started_at)),
        ("Duration", format_duration(drill.duration_ms)),
    ]
    items = "".join(f"<div><dt>{_e(k)}</dt><dd>{_e(v)}</dd></div>" for k, v in facts)
    items += f"<div><dt>Outcome</dt><dd>{_outcome(drill.outcome)}</dd></div>"
    message = (
        f'<p class="drill-message {drill.outcome.value}">{_e(drill.message)}</p>'
        if drill.message
        else ""
    )
    return (
        f'<section class="drill {drill.outcome.value}" id="{anchor}" '
        f'aria-labelledby="{anchor}-title">'
        f'<h2 id="{anchor}-title"><span class="drill-no">{index}</span> {_e(drill.name)} '
        f"{_outcome(drill.outcome)}</h2>"
        f'<dl class="facts drill-facts">{items}</dl>{message}'
        '<figure class="timeline-figure">'
        f"{timeline_svg(drill, anchor + '-timeline')}"
        "<figcaption>Numbered circles: the drill's actions; flag: where the drill ended. "
        "Lower rows: each expectation, from its cause to when it held (dot), inside its limit "
        "window (light band); ✕: not held. "
        "Red marks the abnormal, amber what needs attention, grey the normal; hover a mark for "
        "its detail.</figcaption></figure>"
        f"{_steps_table(drill, anchor)}"
        f"{_ledger(drill.ledger)}"
        "</section>"
    )


def _steps_table(drill: DrillResult, anchor: str) -> str:
    rows = []
    for step in drill.steps:
        reaction = "" if step.reaction_ms is None else _e(format_ms(step.reaction_ms))
        limit = "" if step.limit_ms is None else _e(f"{step.limit_ms} ms")
        note = ""
        if is_expectation(step) and step.outcome is Outcome.PASSED:
            note = f'<p class="sentence">{_e(reaction_sentence(step))}</p>'
        elif step.message and step.outcome is not Outcome.FAILED:
            note = f'<p class="step-message">{_e(step.message)}</p>'
        rows.append(
            f'<tr class="step {step.outcome.value}" id="{anchor}-step-{step.index}">'
            f'<td class="num">{step.index}</td><td class="num">{step.line}</td>'
            f"<td><code>{_e(step.kind)}</code></td>"
            f"<td>{_e(step.summary)}{note}</td>"
            f"<td>{_outcome(step.outcome)}</td>"
            f'<td class="num">{reaction}</td><td class="num">{limit}</td></tr>'
        )
        if step.outcome is Outcome.FAILED or (
            step.outcome is Outcome.ERROR and (step.expected or step.observed)
        ):
            rows.append(_failure_row(step, anchor))
    if not rows:
        rows.append('<tr><td colspan="7">No step ran.</td></tr>')
    return (
        f'<h3 id="{anchor}-steps">Steps</h3>'
        '<table class="steps"><thead><tr><th scope="col" class="num">#</th>'
        '<th scope="col" class="num">Line</th><th scope="col">Kind</th>'
        '<th scope="col">Step</th><th scope="col">Outcome</th>'
        '<th scope="col" class="num">Reaction</th><th scope="col" class="num">Limit</th></tr>'
        f"</thead><tbody>{''.join(rows)}</tbody></table>"
    )


def _failure_row(step: StepResult, anchor: str) -> str:
    why = f'<p class="step-message">{_e(step.message)}</p>' if step.message else ""
    differs = "".join(f"<li>{_e(line)}</li>" for line in differences(step))
    if differs:
        why += f'<ul class="differences">{differs}</ul>'
    return (
        f'<tr class="failure" id="{anchor}-step-{step.index}-failure"><td colspan="7">'
        f"<p><strong>Step {step.index}</strong> (line {step.line}) did not hold: "
        f"{_e(step.summary)}</p>{why}"
        '<div class="compare">'
        f'<div class="expected"><h4>Expected</h4><pre>{_e(as_json_text(step.expected))}</pre></div>'
        f'<div class="observed"><h4>Observed</h4><pre>{_e(as_json_text(step.observed))}</pre></div>'
        "</div></td></tr>"
    )


def _ledger(ledger: LedgerRange | None) -> str:
    if ledger is None:
        body = "<p>No ledger range was recorded for this drill.</p>"
    else:
        if ledger.first_seq is None:
            span = "no entry was written while the drill ran"
        else:
            span = f"seq {ledger.first_seq} to {ledger.last_seq}"
        verdict = (
            '<span class="outcome passed">verified</span>'
            + (f" ({_e(ledger.verify_reason)})" if ledger.verify_reason else "")
            if ledger.verified
            else f'<span class="outcome failed">NOT VERIFIED</span>: {_e(ledger.verify_reason)}'
        )
        body = (
            '<dl class="facts ledger-facts">'
            f"<div><dt>Entries</dt><dd>{_e(span)}</dd></div>"
            f"<div><dt>Count</dt><dd>{ledger.entries}</dd></div>"
            f"<div><dt>Chain verification</dt><dd>{verdict}</dd></div></dl>"
        )
    return f'<h3>Audit ledger</h3><div class="ledger">{body}</div>'
