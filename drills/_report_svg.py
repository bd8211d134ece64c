"""A drill's timeline as inline SVG: one row per lane, the drill's actions, its expectations.

Drawn in the console's ISA-101 manner: calm greys for what is normal, colour only for the
abnormal (safety NOT OK, a refused command, a raised alarm, a failed expectation). Every mark
carries a `<title>` with the full detail, so a label cut short on the page loses nothing.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from ._report_text import (
    cause_time_ms,
    format_ms,
    is_expectation,
    printable,
    reaction_sentence,
    what_held,
)
from ._results import DrillResult, Lane, Outcome, StepResult, TimelineEvent

LANE_TITLES = {
    Lane.SAFETY: "Safety",
    Lane.ROBOT: "Robot mode",
    Lane.COMMAND: "Commands",
    Lane.ALARM: "Alarms",
    Lane.JOB: "Job",
    Lane.APPROVAL: "Approvals",
    Lane.OPCUA: "OPC UA (MES)",
    Lane.STEP: "Drill steps",
}
# Lanes that hold a state from one event to the next, drawn as segments.
STATE_LANES = frozenset({Lane.SAFETY, Lane.ROBOT, Lane.JOB})

WIDTH = 1200
GUTTER = 118  # lane names
RIGHT = 16
PLOT = WIDTH - GUTTER - RIGHT
AXIS_H = 30
BAR_H = 12
LEVEL_H = 13
MAX_LEVELS = 3
EXPECT_H = 24
CHAR_W = 6.0  # the mean advance of an 11 px sans-serif character, for laying labels out
MAX_LABEL = 30

_ABNORMAL: tuple[str, ...] = (
    *("not ok", "refused", "fault", "safety-stop", "e-stop", "estop", "abort", "raised"),
    *("disconnected", "failed", "error", "rejected", "expired", "trip", "lost", "down", "emcy"),
)
_NORMAL = ("cleared", "reset", "acknowledged", "ack", "restored", "executed", "approved", "up")
_ATTENTION = ("held", "interrupted", "suspended", "pending", "stop", "shelved", "power-off")


def tone(label: str) -> str:
    """The label's class: `abnormal` (red), `attention` (amber) or `normal` (grey)."""
    lower = label.lower()
    words = set(lower.replace("/", " ").replace("(", " ").split())
    if "not ok" in lower:
        return "abnormal"
    if words & set(_NORMAL) or lower.strip() in ("ok", "safety ok"):
        return "normal"
    if any(word in lower for word in _ABNORMAL):
        return "abnormal"
    if any(word in lower for word in _ATTENTION):
        return "attention"
    return "normal"


@dataclass(frozen=True, slots=True)
class _Scale:
    """Milliseconds to x, and the axis ticks."""

    start_ms: float
    end_ms: float
    tick_ms: float

    def x(self, t_ms: float) -> float:
        if not math.isfinite(t_ms):
            # "nan" in an SVG attribute is an error in the browser's console; put it at 0.
            return GUTTER
        span = self.end_ms - self.start_ms
        return GUTTER + (t_ms - self.start_ms) / span * PLOT

    def ticks(self) -> Iterable[float]:
        first = math.ceil(self.start_ms / self.tick_ms)
        last = math.floor(self.end_ms / self.tick_ms + 1e-9)
        return (n * self.tick_ms for n in range(first, last + 1))


def _scale(drill: DrillResult) -> _Scale:
    times = [0.0, drill.duration_ms]
    times += [event.t_ms for event in drill.timeline]
    for step in drill.steps:
        times += [step.started_ms, step.ended_ms]
        window = _window(drill, step)
        if window is not None:
            times.append(window[1])
    finite = [t for t in times if math.isfinite(t)]
    start, end = min(finite), max(finite)
    end = max(end, start + 1.0)
    raw = (end - start) / 8
    magnitude = 10 ** math.floor(math.log10(raw))
    tick = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    return _Scale(math.floor(start / tick) * tick, math.ceil(end / tick) * tick, tick)


def _window(drill: DrillResult, step: StepResult) -> tuple[float, float] | None:
    """The limit window of an expectation: from its cause (or its start) for `limit_ms`."""
    if not is_expectation(step) or step.limit_ms is None:
        return None
    start = step.started_ms if "throughout" in step.summary else cause_time_ms(drill, step)
    return start, start + step.limit_ms


def _e(text: object) -> str:
    return html.escape(printable(str(text)), quote=True)


def _n(value: float) -> str:
    return f"{value:.1f}".removesuffix(".0")


def _short(label: str) -> str:
    return label if len(label) <= MAX_LABEL else label[: MAX_LABEL - 1] + "…"


def _place_labels(xs: Sequence[float], labels: Sequence[str]) -> list[tuple[int, str, bool]]:
    """Per label: its level below the lane's line, its text ("" if no room), anchored at its end.

    Labels are stacked on up to MAX_LEVELS lines so none overlaps another; one with no room on
    any line is left out (its mark keeps the full text in its `<title>`).
    """
    ends = [-math.inf] * MAX_LEVELS
    placed: list[tuple[int, str, bool]] = []
    for x, label in zip(xs, labels, strict=True):
        text = _short(label)
        width = len(text) * CHAR_W
        at_end = x + 3 + width > WIDTH - RIGHT
        left = x - width - 3 if at_end else x + 3
        for level in range(MAX_LEVELS):
            if ends[level] + 6 <= left:
                ends[level] = left + width
                placed.append((level, text, at_end))
                break
        else:
            placed.append((0, "", at_end))
    return placed


def _event_title(event: TimelineEvent) -> str:
    title = f"{format_ms(event.t_ms)} · {LANE_TITLES[event.lane]}: {event.label}"
    if event.detail:
        title += "\n" + json.dumps(event.detail, ensure_ascii=False, sort_keys=True, default=str)
    return title


def _lane_rows(drill: DrillResult, scale: _Scale, top: float) -> tuple[list[str], float]:
    """The lanes' rows from y = TOP; returns the SVG pieces and the y below the last row."""
    parts: list[str] = []
    y = top
    for lane in Lane:
        events = sorted((e for e in drill.timeline if e.lane is lane), key=lambda e: e.t_ms)
        xs = [scale.x(e.t_ms) for e in events]
        placed = _place_labels(xs, [e.label for e in events])
        levels = max((lvl + 1 for lvl, text, _ in placed if text), default=1)
        height = 6 + BAR_H + levels * LEVEL_H + 4
        mid = y + 6 + BAR_H / 2
        parts.append(f'<g class="lane" data-lane="{lane.value}">')
        parts.append(
            f'<rect class="lane-bg" x="{GUTTER}" y="{_n(y)}" width="{PLOT}" height="{_n(height)}"/>'
        )
        parts.append(
            f'<text class="lane-name" x="{GUTTER - 8}" y="{_n(mid + 4)}">'
            f"{_e(LANE_TITLES[lane])}</text>"
        )
        parts.append(
            f'<line class="lane-line" x1="{GUTTER}" y1="{_n(mid)}" x2="{WIDTH - RIGHT}" '
            f'y2="{_n(mid)}"/>'
        )
        if lane in STATE_LANES:
            parts += _segments(events, scale, y + 6)
        hidden = sum(1 for _, text, _ in placed if not text)
        if hidden:
            # Say so, or a reader could take a crowded lane for a quiet one.
            parts.append(
                f'<text class="hidden-count" x="{GUTTER - 8}" y="{_n(mid + 16)}">'
                f"{hidden} unlabelled</text>"
            )
        if not events:
            parts.append(
                f'<text class="none" x="{GUTTER + 6}" y="{_n(mid + 4)}">nothing recorded</text>'
            )
        for event, x, (level, text, at_end) in zip(events, xs, placed, strict=True):
            parts.append(_event_mark(event, lane, x, mid, level, text, at_end, y))
        parts.append("</g>")
        y += height
    return parts, y


def _segments(events: Sequence[TimelineEvent], scale: _Scale, y: float) -> list[str]:
    """A state lane's bars: each state from its event to the next change (or the axis' end)."""
    changes = [e for e in events if _is_state_change(e)]
    parts = []
    for i, event in enumerate(changes):
        x1 = scale.x(event.t_ms)
        x2 = scale.x(changes[i + 1].t_ms) if i + 1 < len(changes) else scale.x(scale.end_ms)
        parts.append(
            f'<rect class="segment {tone(event.label)}" x="{_n(x1)}" y="{_n(y)}" '
            f'width="{_n(max(x2 - x1, 0.5))}" height="{BAR_H}"><title>{_e(event.label)} from '
            f"{_e(format_ms(event.t_ms))}</title></rect>"
        )
    return parts


def _is_state_change(event: TimelineEvent) -> bool:
    # The safety lane also carries the mock's raw SAFETY_STATUS bits; only the console's
    # OK / NOT OK starts a new segment there.
    if event.lane is Lane.SAFETY:
        label = event.label.upper().removeprefix("SAFETY ").strip()
        return label.startswith(("OK", "NOT OK"))
    return True


def _event_tone(event: TimelineEvent) -> str:
    # The drill's own actions name faults ("inject estop") without being abnormal themselves.
    if event.lane is Lane.STEP:
        lower = event.label.lower()
        return "abnormal" if "failed" in lower or "error" in lower else "normal"
    return tone(event.label)


def _event_mark(
    event: TimelineEvent,
    lane: Lane,
    x: float,
    mid: float,
    level: int,
    text: str,
    at_end: bool,
    row_top: float,
) -> str:
    kind = _event_tone(event)
    if lane in STATE_LANES:
        shape = (
            f'<line class="tick" x1="{_n(x)}" y1="{_n(mid - BAR_H / 2 - 3)}" x2="{_n(x)}" '
            f'y2="{_n(mid + BAR_H / 2 + 2)}"/>'
        )
    elif "refused" in event.label.lower():
        # A refused command is a diamond: told apart from an executed one without colour.
        shape = f'<path class="dot" d="M{_n(x)} {_n(mid - 5)} l5 5 l-5 5 l-5 -5 z"/>'
    else:
        shape = f'<circle class="dot" cx="{_n(x)}" cy="{_n(mid)}" r="4"/>'
    label = ""
    if text:
        ty = row_top + 6 + BAR_H + (level + 1) * LEVEL_H
        anchor = ' text-anchor="end"' if at_end else ""
        tx = x - 3 if at_end else x + 3
        label = f'<text class="label" x="{_n(tx)}" y="{_n(ty)}"{anchor}>{_e(text)}</text>'
    return (
        f'<g class="mark {kind}" data-lane="{lane.value}"><title>{_e(_event_title(event))}</title>'
        f"{shape}{label}</g>"
    )


def _expectation_rows(drill: DrillResult, scale: _Scale, top: float) -> tuple[list[str], float]:
    parts: list[str] = []
    y = top
    for step in (s for s in drill.steps if is_expectation(s)):
        mid = y + EXPECT_H / 2
        parts.append(f'<g class="expectation {step.outcome.value}" data-step="{step.index}">')
        parts.append(
            f'<text class="lane-name" x="{GUTTER - 8}" y="{_n(mid + 4)}">step {step.index}</text>'
        )
        parts.append(
            f'<line class="lane-line" x1="{GUTTER}" y1="{_n(mid)}" x2="{WIDTH - RIGHT}" '
            f'y2="{_n(mid)}"/>'
        )
        parts.append(_expectation_mark(drill, step, scale, mid))
        parts.append("</g>")
        y += EXPECT_H
    return parts, y


def _expectation_mark(drill: DrillResult, step: StepResult, scale: _Scale, mid: float) -> str:
    window = _window(drill, step)
    cause_ms = cause_time_ms(drill, step)
    pieces: list[str] = []
    if window is not None:
        x1, x2 = scale.x(window[0]), scale.x(window[1])
        pieces.append(
            f'<rect class="window" x="{_n(x1)}" y="{_n(mid - 6)}" width="{_n(x2 - x1)}" '
            f'height="12"/>'
        )
    left_x = scale.x(window[0]) if window else scale.x(cause_ms)
    if step.outcome is Outcome.PASSED:
        held_ms = cause_ms + (step.reaction_ms or 0.0)
        if "throughout" in step.summary and window is not None:
            held_ms = window[1]
        xc, xh = scale.x(cause_ms), scale.x(held_ms)
        pieces.append(
            f'<line class="reaction" x1="{_n(xc)}" y1="{_n(mid)}" x2="{_n(xh)}" y2="{_n(mid)}"/>'
            f'<circle class="cause" cx="{_n(xc)}" cy="{_n(mid)}" r="3"/>'
            f'<circle class="held" cx="{_n(xh)}" cy="{_n(mid)}" r="4.5"/>'
        )
        if step.reaction_ms is not None:
            words = format_ms(step.reaction_ms)
            if step.limit_ms is not None:
                words += f" (limit {step.limit_ms} ms)"
        else:
            words = "held" if step.limit_ms is None else f"held for {step.limit_ms} ms"
        right_x, left_x = xh, min(left_x, xc)
    elif step.outcome in (Outcome.FAILED, Outcome.ERROR):
        xe = scale.x(step.ended_ms)
        pieces.append(f'<path class="miss" d="M{_n(xe - 5)} {_n(mid - 5)} l10 10 m0 -10 l-10 10"/>')
        limit = "" if step.limit_ms is None else f" within {step.limit_ms} ms"
        words = f"{step.outcome.value.upper()}: not held{limit}"
        right_x, left_x = xe, min(left_x, xe)
    else:
        right_x = left_x = scale.x(step.started_ms)
        words = step.outcome.value
    label = _side_label(f"{words} · {what_held(step)}", right_x + 8, left_x - 8, mid + 4)
    title = f"step {step.index}: {step.summary}\n"
    title += reaction_sentence(step) if step.outcome is Outcome.PASSED else step.message
    return (
        f'<g class="mark expect {step.outcome.value}"><title>{_e(title.strip())}</title>'
        f"{''.join(pieces)}{label}</g>"
    )


def _side_label(text: str, right_x: float, left_x: float, y: float) -> str:
    """TEXT beside a mark: right of RIGHT_X, else left of LEFT_X, else just before the mark
    (over its window), whichever fits first; cut short in the roomiest place if none does."""
    before_x = right_x - 16  # right_x is 8 past the mark; leave the mark itself clear
    places = [
        (WIDTH - RIGHT - right_x, right_x, ""),
        (left_x - GUTTER, left_x, ' text-anchor="end"'),
        (before_x - GUTTER - 4, before_x, ' text-anchor="end"'),
    ]
    width = len(text) * CHAR_W
    fitting = [place for place in places if place[0] >= width]
    room, x, anchor = fitting[0] if fitting else max(places)
    if width > room:
        text = text[: max(int(room / CHAR_W) - 1, 1)] + "…"
    return f'<text class="label" x="{_n(x)}" y="{_n(y)}"{anchor}>{_e(text)}</text>'


def _action_markers(drill: DrillResult, scale: _Scale, top: float, bottom: float) -> list[str]:
    """The drill's actions as vertical lines through every lane, numbered at the axis."""
    parts = []
    # A skipped action never happened: it has no place on the time axis.
    ran = (s for s in drill.steps if not is_expectation(s) and s.outcome is not Outcome.SKIPPED)
    for step in ran:
        x = scale.x(step.started_ms)
        title = f"step {step.index} at {format_ms(step.started_ms)}: {step.summary}"
        if step.message:
            title += f"\n{step.message}"
        parts.append(
            f'<g class="mark action {step.outcome.value}"><title>{_e(title)}</title>'
            f'<line class="action-line" x1="{_n(x)}" y1="{_n(top - 2)}" x2="{_n(x)}" '
            f'y2="{_n(bottom)}"/>'
            f'<circle class="action-dot" cx="{_n(x)}" cy="{_n(top - 9)}" r="7"/>'
            f'<text class="action-no" x="{_n(x)}" y="{_n(top - 5.5)}">{step.index}</text></g>'
        )
    return parts


def _end_marker(drill: DrillResult, scale: _Scale, top: float, bottom: float) -> str:
    """Where the drill ended: an expectation's window may reach past it."""
    x = scale.x(drill.duration_ms)
    title = f"drill ended after {format_ms(drill.duration_ms)}: {drill.outcome.value}"
    if drill.message:
        title += f"\n{drill.message}"
    return (
        f'<g class="mark end {drill.outcome.value}"><title>{_e(title)}</title>'
        f'<line class="end-line" x1="{_n(x)}" y1="{_n(top - 16)}" x2="{_n(x)}" y2="{_n(bottom)}"/>'
        f'<path class="end-flag" d="M{_n(x)} {_n(top - 16)} h-9 v8 h9 z"/></g>'
    )


def timeline_svg(drill: DrillResult, svg_id: str) -> str:
    """The drill's timeline as an `<svg class="timeline">` element (text)."""
    scale = _scale(drill)
    lanes_top = AXIS_H + 20
    lane_parts, lanes_bottom = _lane_rows(drill, scale, lanes_top)
    expect_parts, bottom = _expectation_rows(drill, scale, lanes_bottom + 8)
    height = bottom + 8
    axis = [
        f'<text class="axis-name" x="{GUTTER - 8}" y="{AXIS_H - 8}">ms</text>',
        f'<line class="axis" x1="{GUTTER}" y1="{AXIS_H}" x2="{WIDTH - RIGHT}" y2="{AXIS_H}"/>',
    ]
    for t in scale.ticks():
        x = scale.x(t)
        axis.append(
            f'<line class="grid" x1="{_n(x)}" y1="{AXIS_H}" x2="{_n(x)}" y2="{_n(bottom)}"/>'
            f'<text class="tick-label" x="{_n(x)}" y="{AXIS_H - 8}">{t:.10g}</text>'
        )
    expectations = [s for s in drill.steps if is_expectation(s)]
    held = sum(1 for s in expectations if s.outcome is Outcome.PASSED)
    name = f"Timeline of drill {drill.name}"
    summary = (
        f"{len(drill.timeline)} events on {len(Lane)} lanes over "
        f"{format_ms(drill.duration_ms)}; {len(expectations)} expectations, {held} held."
    )
    return "".join(
        [
            f'<svg class="timeline" id="{_e(svg_id)}" role="img" '
            f'aria-labelledby="{_e(svg_id)}-title {_e(svg_id)}-desc" '
            f'viewBox="0 0 {WIDTH} {_n(height)}" width="100%">',
            f'<title id="{_e(svg_id)}-title">{_e(name)}</title>',
            f'<desc id="{_e(svg_id)}-desc">{_e(summary)}</desc>',
            *axis,
            *lane_parts,
            *expect_parts,
            *_action_markers(drill, scale, lanes_top, lanes_bottom),
            _end_marker(drill, scale, lanes_top, bottom),
            "</svg>",
        ]
    )
