"""The words the reports share: times, the reaction sentence, one line per step.

junit.xml and index.html must say the same thing about a step, so both take it from here.
"""

from __future__ import annotations

import json
import re
from datetime import UTC, datetime

from ._results import DrillResult, Outcome, RunResult, StepResult

# XML 1.0 has no place for most control characters, and a report must survive a cell that
# sends one (a log line, a corrupt frame shown as text): they become U+FFFD.
_NOT_XML_CHAR = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ufffe\uffff]")
_STEP_NUMBER = re.compile(r"\bstep (\d+)\b")
_WITHIN_TAIL = re.compile(r"\s+(within|throughout|for)\s+\d+(\.\d+)?\s*ms\s*$")


def printable(text: str) -> str:
    """TEXT without the control characters XML and HTML cannot hold."""
    return _NOT_XML_CHAR.sub("\ufffd", text)


def format_ms(value_ms: float) -> str:
    """A time in milliseconds as a person reads it: `14 ms`, `0.4 ms`, `1000 ms`."""
    if abs(value_ms) < 10 and value_ms != int(value_ms):
        return f"{value_ms:.1f} ms"
    return f"{round(value_ms):d} ms"


def format_duration(value_ms: float) -> str:
    """A drill's length: milliseconds below a second, else seconds with two decimals."""
    return format_ms(value_ms) if value_ms < 1000 else f"{value_ms / 1000:.2f} s"


def format_wall(iso_utc: str) -> str:
    """An ISO 8601 time as `2026-12-18 14:25:02.123 UTC`; the text as given if it is not one."""
    try:
        moment = datetime.fromisoformat(iso_utc)
    except ValueError:
        return iso_utc
    if moment.tzinfo is not None:
        moment = moment.astimezone(UTC)
    text = moment.strftime("%Y-%m-%d %H:%M:%S")
    if moment.microsecond:
        text += f".{moment.microsecond // 1000:03d}"
    return text + (" UTC" if moment.tzinfo is not None else "")


def is_expectation(step: StepResult) -> bool:
    """Whether STEP is an expectation (its kind is `expect.…`), not an action."""
    return step.kind.startswith("expect")


def what_held(step: StepResult) -> str:
    """What an expectation asked for, without its timing: `safety ok=false`."""
    text = _WITHIN_TAIL.sub("", step.summary.strip())
    return text.removeprefix("expect ").strip() or step.kind


def reaction_sentence(step: StepResult) -> str:
    """`inject estop → safety ok=false in 14 ms; limit 1000 ms` for an expectation that held.

    The runner's own sentence (`message`) wins when it wrote one.
    """
    if step.message:
        return step.message
    if step.reaction_ms is None and step.limit_ms is not None:
        # Held at every look (`throughout`): there is no reaction to time, only the span.
        return f"{what_held(step)} held throughout {step.limit_ms} ms"
    cause = step.cause or "step start"
    sentence = f"{cause} → {what_held(step)}"
    if step.reaction_ms is not None:
        sentence += f" in {format_ms(step.reaction_ms)}"
    if step.limit_ms is not None:
        sentence += f"; limit {step.limit_ms} ms"
    return sentence


def step_line(step: StepResult) -> str:
    """One line for junit's system-out: `  4 expect.safety  passed  … — <sentence>`."""
    line = f"{step.index:3d} line {step.line:<4d} {step.outcome.value:<7} {step.summary}"
    if step.outcome is Outcome.PASSED:
        return f"{line} — {reaction_sentence(step)}"
    if step.message:
        return f"{line} — {step.message}"
    return line


def as_json_text(value: object) -> str:
    """An expected or observed value as indented JSON (`null` when there is none)."""
    return json.dumps(value, indent=2, ensure_ascii=False, sort_keys=True, default=str)


def differences(step: StepResult) -> list[str]:
    """Per key the file asked for, what was seen instead: `state: expected "Ended", observed
    "Interrupted"`; empty when nothing comparable was observed."""
    if not step.expected or step.observed is None:
        return []
    found = []
    for key, wanted in step.expected.items():
        seen = step.observed.get(key)
        if seen != wanted:
            found.append(f"{key}: expected {_compact(wanted)}, observed {_compact(seen)}")
    return found


def _compact(value: object) -> str:
    return json.dumps(value, ensure_ascii=False, sort_keys=True, default=str)


def first_bad_step(drill: DrillResult) -> StepResult | None:
    """The step that failed or errored first, if any."""
    for step in drill.steps:
        if step.outcome in (Outcome.FAILED, Outcome.ERROR):
            return step
    return None


def failure_text(step: StepResult) -> str:
    """A failed step for a reader: where, what was asked, what was seen, and why."""
    parts = [
        f"step {step.index} (line {step.line}): {step.summary}",
        f"expected: {as_json_text(step.expected)}",
        f"observed: {as_json_text(step.observed)}",
        *differences(step),
    ]
    if step.message:
        parts.append(step.message)
    return "\n".join(parts)


def passed_count(run: RunResult) -> int:
    """How many drills of RUN passed."""
    return sum(1 for drill in run.drills if drill.outcome is Outcome.PASSED)


def cause_time_ms(drill: DrillResult, step: StepResult) -> float:
    """When the action an expectation reacted to began (its `t_ms`).

    The result names the cause as text (`inject estop`, perhaps `inject estop (step 2)`): the
    step it numbers, else the latest action before the expectation whose summary begins with
    that text, else the latest action before it, else the expectation's own start (an
    expectation that opens a drill reacts to nothing).
    """
    earlier = [s for s in drill.steps if s.index < step.index and not is_expectation(s)]
    numbered = _STEP_NUMBER.search(step.cause)
    if numbered is not None:
        for action in drill.steps:
            if action.index == int(numbered.group(1)):
                return action.started_ms
    if step.cause:
        for action in reversed(earlier):
            if action.summary.startswith(step.cause) or step.cause.startswith(action.summary):
                return action.started_ms
    if earlier and step.reaction_ms is not None:
        return earlier[-1].started_ms
    return step.started_ms
