"""Audit ledger value types as readers see them: frozen, typed, free of any wire format."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

# The ledger service answers at most this many records to one search, whatever was asked.
AUDIT_SEARCH_MAX = 5000


@dataclass(frozen=True, slots=True)
class AuditQuery:
    """A ledger search; zero times and empty strings mean "any".

    Times are wall-clock ns, `from_ns` included and `to_ns` excluded; `action_prefix` matches the
    start of the action name (`job.` finds every job transition).
    """

    from_ns: int = 0
    to_ns: int = 0
    person: str = ""
    action_prefix: str = ""
    source: str = ""
    limit: int = 200


@dataclass(frozen=True, slots=True)
class AuditRecord:
    """One stored ledger entry: who did what, when, through which service, with what result."""

    seq: int
    time_ns: int
    source: str
    action: str
    person: str
    parameters: Mapping[str, object] = field(default_factory=dict)
    result: str = ""
    cell_mode: str = ""
    safety_revision: int = 0
    approval_id: str = ""


@dataclass(frozen=True, slots=True)
class AuditVerdict:
    """The ledger service's verdict on the whole chain: intact, or the first entry that fails."""

    ok: bool
    entries: int
    # None when the ledger is intact, or when no single entry is to blame.
    first_bad_seq: int | None
    reason: str
