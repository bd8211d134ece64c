"""Alarm-system KPIs (EEMUA 191 / ISA-18.2), computed from journal rows alone.

Definitions, so the figures can be checked by hand:

- an activation is a journal row with event `activate` (a point going UnackActive);
- alarms per 10 min = activations in the window / (window length / 600 s);
- time in flood = the time t in the window at which the activations in (t - 600 s, t] number 10
  or more; its share of the window is `flood_time_pct`;
- chattering = points with 3 or more activations inside some 60 s, or a `chattering` row (the
  engine counts raw condition edges, which latching and delays hide from the activations);
- stale = points active (UnackActive or AckActive) at the end of the window whose activation was
  more than 24 h before it; rows before the window count for this one;
- ack latency = for each `ack` of an UnackActive alarm, the time since its activation; the
  median and the 95th percentile (nearest rank);
- top ten = the ten points with the most activations, most first, ties by key;
- priority distribution = activations per priority.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter, defaultdict
from collections.abc import Iterable

from cell import AlarmKpis, AlarmPriority, AlarmState, JournalEntry

_NS = 1_000_000_000
FLOOD_WINDOW_S = 600.0
FLOOD_ACTIVATIONS = 10
CHATTER_WINDOW_S = 60.0
CHATTER_ACTIVATIONS = 3
STALE_AFTER_S = 24 * 3600.0
_ACTIVE = (AlarmState.UNACK_ACTIVE, AlarmState.ACK_ACTIVE)


def compute_kpis(rows: Iterable[JournalEntry], from_ns: int, to_ns: int) -> AlarmKpis:
    """The KPIs over [from_ns, to_ns]; `rows` may start earlier (for the stale count)."""
    if to_ns <= from_ns:
        raise ValueError("the KPI window must end after it starts")
    ordered = sorted((r for r in rows if r.at_ns <= to_ns), key=lambda r: r.at_ns)
    window = [r for r in ordered if r.at_ns >= from_ns]
    activations = [r for r in window if r.event == "activate"]
    window_s = (to_ns - from_ns) / _NS
    flood_s = _flood_time_s([r.at_ns for r in activations], from_ns, to_ns)
    latencies = _ack_latencies_s(ordered, from_ns)
    counts = Counter(r.key for r in activations)
    by_priority = Counter(r.priority for r in activations)
    return AlarmKpis(
        window_s=window_s,
        activations=len(activations),
        alarms_per_10min=len(activations) / (window_s / FLOOD_WINDOW_S),
        flood_time_s=flood_s,
        flood_time_pct=100.0 * flood_s / window_s,
        chattering=len(_chattering_keys(window)),
        stale=_stale_count(ordered, to_ns),
        acks=len(latencies),
        ack_latency_median_s=statistics.median(latencies) if latencies else 0.0,
        ack_latency_p95_s=_nearest_rank(latencies, 0.95),
        top_ten=tuple(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:10]),
        priority_distribution=tuple((p.value, by_priority.get(p, 0)) for p in AlarmPriority),
    )


def _flood_time_s(activations_ns: list[int], from_ns: int, to_ns: int) -> float:
    # The count over the trailing 10 minutes steps up at each activation and down 600 s later;
    # sweep those steps and add up the stretches where it is at flood level.
    span_ns = int(FLOOD_WINDOW_S * _NS)
    steps = sorted([(t, 1) for t in activations_ns] + [(t + span_ns, -1) for t in activations_ns])
    level = 0
    flood_ns = 0
    since = from_ns
    for at, change in steps:
        at = min(max(at, from_ns), to_ns)
        if level >= FLOOD_ACTIVATIONS:
            flood_ns += at - since
        level += change
        since = at
    if level >= FLOOD_ACTIVATIONS:
        flood_ns += to_ns - since
    return flood_ns / _NS


def _chattering_keys(window: list[JournalEntry]) -> set[str]:
    keys = {r.key for r in window if r.event == "chattering"}
    times: dict[str, list[int]] = defaultdict(list)
    for r in window:
        if r.event == "activate":
            times[r.key].append(r.at_ns)
    span_ns = int(CHATTER_WINDOW_S * _NS)
    for key, at in times.items():
        if any(at[i + CHATTER_ACTIVATIONS - 1] - at[i] < span_ns for i in range(len(at) - 2)):
            keys.add(key)
    return keys


def _stale_count(ordered: list[JournalEntry], to_ns: int) -> int:
    last: dict[str, JournalEntry] = {}
    activated: dict[str, int] = {}
    for r in ordered:
        last[r.key] = r
        if r.event == "activate":
            activated[r.key] = r.at_ns
    stale_ns = int(STALE_AFTER_S * _NS)
    return sum(
        1
        for key, r in last.items()
        if r.state in _ACTIVE and key in activated and to_ns - activated[key] > stale_ns
    )


def _ack_latencies_s(ordered: list[JournalEntry], from_ns: int) -> list[float]:
    activated: dict[str, int] = {}
    out: list[float] = []
    for r in ordered:
        if r.event == "activate":
            activated[r.key] = r.at_ns
        elif r.event == "ack" and r.key in activated and r.at_ns >= from_ns:
            out.append((r.at_ns - activated.pop(r.key)) / _NS)
    return out


def _nearest_rank(values: list[float], fraction: float) -> float:
    if not values:
        return 0.0
    ordered = sorted(values)
    return ordered[max(0, math.ceil(fraction * len(ordered)) - 1)]
