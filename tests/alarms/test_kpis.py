"""KPIs over a hand-made journal, each figure worked out by hand in the comments."""

from __future__ import annotations

import pytest

from alarms._kpis import compute_kpis
from cell import AlarmPriority, AlarmState, JournalEntry

S = 1_000_000_000
T0 = 1_000_000 * S
A, U, N = AlarmState.ACK_ACTIVE, AlarmState.UNACK_ACTIVE, AlarmState.NORMAL
H, L, C = AlarmPriority.HIGH, AlarmPriority.LOW, AlarmPriority.CRITICAL


def row(
    at_s: float, key: str, event: str, state: AlarmState, priority: AlarmPriority = H
) -> JournalEntry:
    """One journal row, `at_s` seconds after T0."""
    return JournalEntry(int(T0 + at_s * S), key, priority, state, event)


def journal() -> list[JournalEntry]:
    """The hand-made journal the figures below are worked out on."""
    rows = [
        # A standing alarm from 25 h before the window: stale at its end.
        row(-25 * 3600, "old", "activate", U, L),
        row(-25 * 3600 + 10, "old", "ack", A, L),
        # A burst: 10 activations of "burst" at 0, 10, ..., 90 s, each acked 2 s later
        # except the last, acked 20 s later. Latencies: nine of 2 s and one of 20 s.
        *[row(10 * i, "burst", "activate", U) for i in range(10)],
        *[row(10 * i + (20 if i == 9 else 2), "burst", "ack", A) for i in range(10)],
        # "door" activates three times within 60 s (at 1000, 1020, 1040 s): chattering.
        *[row(1000 + 20 * i, "door", "activate", U, C) for i in range(3)],
        row(1050, "door", "clear", N, C),
    ]
    return rows


def test_kpis_by_hand() -> None:
    # Window: 0 .. 3600 s (one hour = six 10-minute periods).
    k = compute_kpis(journal(), T0, T0 + 3600 * S)
    assert k.activations == 13  # 10 burst + 3 door; "old" is before the window
    assert k.alarms_per_10min == pytest.approx(13 / 6)
    # Ten in the trailing 10 min from the 10th activation (90 s) until the first one leaves
    # the window at 600 s: 510 s in flood; the door's three later never make ten again.
    assert k.flood_time_s == pytest.approx(510)
    assert k.flood_time_pct == pytest.approx(100 * 510 / 3600)
    assert k.chattering == 2  # "burst": 3 in 20 s too; "door": 3 in 40 s
    assert k.stale == 1  # "old", active (acked) for over 24 h at the end
    assert k.acks == 10  # the ack of "old" is before the window
    assert k.ack_latency_median_s == pytest.approx(2)
    # Nearest rank: ceil(0.95 * 10) = 10th of the sorted ten = 20 s.
    assert k.ack_latency_p95_s == pytest.approx(20)
    assert k.top_ten == (("burst", 10), ("door", 3))
    assert dict(k.priority_distribution) == {"low": 0, "medium": 0, "high": 10, "critical": 3}


def test_an_empty_journal_has_zero_figures() -> None:
    k = compute_kpis([], T0, T0 + 600 * S)
    assert (k.activations, k.flood_time_s, k.stale, k.ack_latency_p95_s) == (0, 0, 0, 0)
    with pytest.raises(ValueError):
        compute_kpis([], T0, T0)
