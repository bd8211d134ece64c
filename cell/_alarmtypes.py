"""Alarm value types (ISA-18.2 / IEC 62682): frozen, typed, free of any wire format."""

from __future__ import annotations

import csv
import enum
import io
from collections.abc import Iterable
from dataclasses import dataclass


class AlarmPriority(enum.Enum):
    """How urgently an operator must respond."""

    LOW = "low"
    MEDIUM = "medium"
    HIGH = "high"
    CRITICAL = "critical"

    @property
    def rank(self) -> int:
        """0 for low up to 3 for critical, for sorting."""
        return _PRIORITY_RANK[self]


_PRIORITY_RANK = {
    AlarmPriority.LOW: 0,
    AlarmPriority.MEDIUM: 1,
    AlarmPriority.HIGH: 2,
    AlarmPriority.CRITICAL: 3,
}


class AlarmState(enum.Enum):
    """The ISA-18.2 core states; shelved, suppressed and out of service are overlays."""

    NORMAL = "normal"
    UNACK_ACTIVE = "unack_active"
    ACK_ACTIVE = "ack_active"
    RETURNED_UNACK = "returned_unack"


class AlarmAction(enum.Enum):
    """The operator actions on an alarm; each is separate and audited."""

    ACK = "ack"
    SILENCE = "silence"
    SHELVE = "shelve"
    UNSHELVE = "unshelve"
    RESET = "reset"
    OUT_OF_SERVICE = "out_of_service"
    RETURN_TO_SERVICE = "return_to_service"


class ActionRefusal(enum.Enum):
    """Why an alarm action was not carried out."""

    UNKNOWN_ALARM = "unknown_alarm"
    ROLE = "role"
    REASON_REQUIRED = "reason_required"
    DURATION_TOO_LONG = "duration_too_long"
    NOTHING_TO_ACK = "nothing_to_ack"
    NOT_ANNUNCIATING = "not_annunciating"
    NOT_LATCHED = "not_latched"
    CONDITION_PRESENT = "condition_present"
    NOTHING_TO_RESET = "nothing_to_reset"
    ALREADY_SHELVED = "already_shelved"
    NOT_SHELVED = "not_shelved"
    ALREADY_OUT_OF_SERVICE = "already_out_of_service"
    NOT_OUT_OF_SERVICE = "not_out_of_service"
    # The call named another service than the holder the capability was granted to.
    FORGED = "forged"
    UNAVAILABLE = "unavailable"


@dataclass(frozen=True, slots=True)
class ActionResult:
    """The answer to an alarm action: done, or refused with a typed reason and words."""

    done: bool
    reason: str = ""
    refusal: ActionRefusal | None = None

    @classmethod
    def refused(cls, refusal: ActionRefusal, reason: str) -> ActionResult:
        """A refusal."""
        return cls(done=False, reason=reason, refusal=refusal)


@dataclass(frozen=True, slots=True)
class AlarmInfo:
    """One alarm point as an operator sees it."""

    key: str
    text: str
    priority: AlarmPriority
    state: AlarmState
    latched: bool
    shelved: bool
    suppressed: bool
    out_of_service: bool
    first_out: bool
    chattering: bool
    silenced: bool
    since_ns: int
    action: str
    shelved_until_ns: int = 0


def sort_for_operator(alarms: Iterable[AlarmInfo]) -> list[AlarmInfo]:
    """Highest priority first, then oldest first: the order an operator works through them."""
    return sorted(alarms, key=lambda a: (-a.priority.rank, a.since_ns, a.key))


@dataclass(frozen=True, slots=True)
class JournalEntry:
    """One transition of one alarm point, as the journal keeps it."""

    at_ns: int
    key: str
    priority: AlarmPriority
    state: AlarmState
    event: str
    value: str = ""
    person: str = ""
    comment: str = ""


@dataclass(frozen=True, slots=True)
class JournalQuery:
    """A journal search; zero times and empty strings mean "any"."""

    from_ns: int = 0
    to_ns: int = 0
    key: str = ""
    priority: AlarmPriority | None = None
    state: AlarmState | None = None
    limit: int = 1000


@dataclass(frozen=True, slots=True)
class AlarmKpis:
    """Alarm-system performance figures over a window (EEMUA 191 / ISA-18.2)."""

    window_s: float
    activations: int
    alarms_per_10min: float
    flood_time_s: float
    flood_time_pct: float
    chattering: int
    stale: int
    acks: int
    ack_latency_median_s: float
    ack_latency_p95_s: float
    top_ten: tuple[tuple[str, int], ...]
    priority_distribution: tuple[tuple[str, int], ...]


JOURNAL_CSV_COLUMNS = ("at_ns", "key", "priority", "state", "event", "value", "person", "comment")


def journal_csv(entries: Iterable[JournalEntry]) -> str:
    """The entries as CSV with a header row, for auditors and spreadsheets."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(JOURNAL_CSV_COLUMNS)
    for e in entries:
        texts = (e.key, e.priority.value, e.state.value, e.event, e.value, e.person, e.comment)
        writer.writerow([e.at_ns, *(_inert(text) for text in texts)])
    return out.getvalue()


def _inert(text: str) -> str:
    # A comment is typed by a person; a spreadsheet would run one starting with "=" as a formula.
    return "'" + text if text[:1] in ("=", "+", "-", "@", "\t", "\r") else text
