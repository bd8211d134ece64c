"""The approvals database: every request and its state machine, durable across a crash.

`<state_dir>/approval/approvals.sqlite3`, WAL, synchronous=FULL. A state change is a
compare-and-set (`UPDATE ... WHERE state IN (...)`), and a trigger refuses any transition the
state machine does not have, so even a bug in this process cannot move an executed or failed
approval back to `approved`:

    pending -> approved | rejected | expired | cancelled
    approved -> executing | cancelled | failed
    executing -> executed | failed

The database also keeps the high-water mark of CommandFrame sequence numbers, so frames stay
strictly increasing across restarts of the approval service.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from cell._approvaltypes import ApprovalAction, ApprovalRecord, ApprovalRequest, ApprovalState
from cell._types import Actor, CellMode, RobotMode, SafetyReason, SafetySnapshot, StopCause
from cell.approval._db import open_database, transaction

_TRANSITIONS: dict[ApprovalState, frozenset[ApprovalState]] = {
    ApprovalState.PENDING: frozenset(
        {
            ApprovalState.APPROVED,
            ApprovalState.REJECTED,
            ApprovalState.EXPIRED,
            ApprovalState.CANCELLED,
        }
    ),
    ApprovalState.APPROVED: frozenset(
        {ApprovalState.EXECUTING, ApprovalState.CANCELLED, ApprovalState.FAILED}
    ),
    ApprovalState.EXECUTING: frozenset({ApprovalState.EXECUTED, ApprovalState.FAILED}),
}


def _transition_guard() -> str:
    allowed = " OR ".join(
        f"(OLD.state = '{old.value}' AND NEW.state = '{new.value}')"
        for old, targets in _TRANSITIONS.items()
        for new in sorted(targets, key=lambda s: s.value)
    )
    return (
        "CREATE TRIGGER approvals_state_machine BEFORE UPDATE OF state ON approvals "
        f"WHEN OLD.state != NEW.state AND NOT ({allowed}) "
        "BEGIN SELECT RAISE(ABORT, 'approval state transition not allowed'); END"
    )


_MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        """CREATE TABLE approvals (
            approval_id TEXT PRIMARY KEY,
            action TEXT NOT NULL,
            job_order_id TEXT NOT NULL,
            program INTEGER NOT NULL,
            runs INTEGER NOT NULL,
            requester_service TEXT NOT NULL,
            requester_person TEXT NOT NULL,
            requester_terminal TEXT NOT NULL,
            via TEXT NOT NULL,
            state TEXT NOT NULL,
            requested_at_ns INTEGER NOT NULL,
            expires_at_ns INTEGER NOT NULL,
            safety_then_json TEXT NOT NULL,
            robot_mode_then TEXT NOT NULL,
            decided_by TEXT NOT NULL DEFAULT '',
            decided_at_ns INTEGER NOT NULL DEFAULT 0,
            decided_terminal TEXT NOT NULL DEFAULT '',
            meaning TEXT NOT NULL DEFAULT '',
            comment TEXT NOT NULL DEFAULT '',
            reason TEXT NOT NULL DEFAULT ''
        )""",
        "CREATE INDEX approvals_by_state ON approvals(state, expires_at_ns)",
        "CREATE INDEX approvals_by_time ON approvals(requested_at_ns)",
        _transition_guard(),
        "CREATE TABLE counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL)",
        "INSERT INTO counters (name, value) VALUES ('frame_seq', 0)",
    ),
    # The drive actions name their drive: {"drive": NAME}.
    ("ALTER TABLE approvals ADD COLUMN parameters_json TEXT NOT NULL DEFAULT '{}'",),
)

_COLUMNS = (
    "approval_id, action, job_order_id, program, runs, requester_service, requester_person, "
    "requester_terminal, via, state, requested_at_ns, expires_at_ns, safety_then_json, "
    "robot_mode_then, decided_by, decided_at_ns, decided_terminal, meaning, comment, reason, "
    "parameters_json"
)
# The fields a transition may set besides the state.
_DECISION_FIELDS = frozenset(
    {"decided_by", "decided_at_ns", "decided_terminal", "meaning", "comment", "reason"}
)


def approvals_db_path(state_dir: Path) -> Path:
    """Where the approvals database of a cell lives."""
    return state_dir / "approval" / "approvals.sqlite3"


def safety_to_json(snapshot: SafetySnapshot) -> str:
    """A safety snapshot as stored with a request."""
    values: dict[str, Any] = dataclasses.asdict(snapshot)
    values["reasons"] = [reason.value for reason in snapshot.reasons]
    values["stop_cause"] = snapshot.stop_cause.value
    values["mode"] = snapshot.mode.value
    return json.dumps(values, sort_keys=True)


def safety_from_json(text: str) -> SafetySnapshot:
    """Read what `safety_to_json` wrote; anything unreadable reads as not ok."""
    values = json.loads(text)
    known = {reason.value: reason for reason in SafetyReason}
    reasons = tuple(
        known.get(name, SafetyReason.STATUS_INVALID) for name in values.get("reasons", [])
    )
    return SafetySnapshot(
        revision=int(values["revision"]),
        ok=bool(values["ok"]) and not reasons,
        reasons=reasons,
        stop_cause=StopCause(values["stop_cause"]),
        mode=CellMode(values["mode"]),
        age_ms=int(values["age_ms"]),
        source=str(values["source"]),
        taken_at_ns=int(values["taken_at_ns"]),
        event_counter=int(values["event_counter"]),
        link_up=bool(values["link_up"]),
        checked_at_mono_ns=int(values.get("checked_at_mono_ns", 0)),
        detail=str(values.get("detail", "")),
    )


def _parameters_from_json(text: str) -> dict[str, str]:
    values = json.loads(text or "{}")
    if not isinstance(values, dict):
        return {}
    return {str(key): str(value) for key, value in values.items()}


def _record_from_row(row: tuple[Any, ...]) -> ApprovalRecord:
    return ApprovalRecord(
        approval_id=row[0],
        request=ApprovalRequest(
            action=ApprovalAction(row[1]),
            job_order_id=row[2],
            program=row[3],
            runs=row[4],
            requester=Actor(service=row[5], person=row[6], terminal=row[7]),
            via=row[8],
            parameters=_parameters_from_json(row[20]),
        ),
        state=ApprovalState(row[9]),
        requested_at_ns=row[10],
        expires_at_ns=row[11],
        safety_then=safety_from_json(row[12]),
        robot_mode_then=RobotMode(row[13]),
        decided_by=row[14],
        decided_at_ns=row[15],
        decided_terminal=row[16],
        meaning=row[17],
        comment=row[18],
        reason=row[19],
    )


class ApprovalStore:
    """Requests and their states in SQLite; every write is durable when the call returns."""

    def __init__(self, path: Path) -> None:
        self._path = path
        self._conn = open_database(path, _MIGRATIONS)

    def close(self) -> None:
        """Close the database; safe to call twice."""
        self._conn.close()

    def insert(self, record: ApprovalRecord) -> None:
        """Store a new request."""
        request = record.request
        self._conn.execute(
            f"INSERT INTO approvals ({_COLUMNS}) VALUES "
            "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                record.approval_id,
                request.action.value,
                request.job_order_id,
                request.program,
                request.runs,
                request.requester.service,
                request.requester.person,
                request.requester.terminal,
                request.via,
                record.state.value,
                record.requested_at_ns,
                record.expires_at_ns,
                safety_to_json(record.safety_then),
                record.robot_mode_then.value,
                record.decided_by,
                record.decided_at_ns,
                record.decided_terminal,
                record.meaning,
                record.comment,
                record.reason,
                json.dumps(dict(request.parameters), sort_keys=True),
            ),
        )

    def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request, or None."""
        row = self._conn.execute(
            f"SELECT {_COLUMNS} FROM approvals WHERE approval_id = ?", (approval_id,)
        ).fetchone()
        return None if row is None else _record_from_row(row)

    def in_states(self, states: Iterable[ApprovalState]) -> list[ApprovalRecord]:
        """Every request in one of `states`, oldest first."""
        names = [state.value for state in states]
        marks = ", ".join("?" for _ in names)
        rows = self._conn.execute(
            f"SELECT {_COLUMNS} FROM approvals WHERE state IN ({marks}) "
            "ORDER BY requested_at_ns, approval_id",
            names,
        ).fetchall()
        return [_record_from_row(row) for row in rows]

    def history(self, limit: int) -> list[ApprovalRecord]:
        """The newest requests in any state, newest first."""
        rows = self._conn.execute(
            f"SELECT {_COLUMNS} FROM approvals ORDER BY requested_at_ns DESC, approval_id DESC "
            "LIMIT ?",
            (max(0, limit),),
        ).fetchall()
        return [_record_from_row(row) for row in rows]

    def next_expiry_ns(self) -> int | None:
        """When the first pending request expires; None when nothing is pending."""
        row = self._conn.execute(
            "SELECT min(expires_at_ns) FROM approvals WHERE state = ?",
            (ApprovalState.PENDING.value,),
        ).fetchone()
        return None if row[0] is None else int(row[0])

    def transition(
        self,
        approval_id: str,
        from_states: Iterable[ApprovalState],
        to_state: ApprovalState,
        **fields: object,
    ) -> ApprovalRecord | None:
        """Move a request to `to_state` if it is in one of `from_states`; None if it was not."""
        unknown = set(fields) - _DECISION_FIELDS
        if unknown:
            raise ValueError(f"a transition cannot set {sorted(unknown)}")
        names = [state.value for state in from_states]
        marks = ", ".join("?" for _ in names)
        sets = "".join(f", {name} = ?" for name in fields)
        with transaction(self._conn):
            changed = self._conn.execute(
                f"UPDATE approvals SET state = ?{sets} WHERE approval_id = ? "
                f"AND state IN ({marks})",
                (to_state.value, *fields.values(), approval_id, *names),
            ).rowcount
            if not changed:
                return None
            row = self._conn.execute(
                f"SELECT {_COLUMNS} FROM approvals WHERE approval_id = ?", (approval_id,)
            ).fetchone()
        return _record_from_row(row)

    def reserve_frame_seqs(self, count: int) -> int:
        """Reserve `count` frame sequence numbers durably; returns the first of them."""
        with transaction(self._conn):
            row = self._conn.execute(
                "UPDATE counters SET value = value + ? WHERE name = 'frame_seq' RETURNING value",
                (count,),
            ).fetchone()
        return int(row[0]) - count + 1
