"""Fixtures for the audit ledger: clock -> paths -> ledger -> filled ledger."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from cell.audit import AuditEntry, Ledger, LedgerPaths, ledger_paths

START_NS = 1_750_000_000_000_000_000
FILLED_ENTRIES = 10


class FakeClock:
    """Wall clock that moves 1 ms per reading, or further when a test says so."""

    def __init__(self, start_ns: int = START_NS) -> None:
        self.now_ns = start_ns

    def __call__(self) -> int:
        self.now_ns += 1_000_000
        return self.now_ns

    def advance(self, ns: int) -> None:
        self.now_ns += ns


def _sample_entry(i: int, *, source: str = "approval") -> AuditEntry:
    """A realistic entry whose fields all depend on i, so rows differ."""
    return AuditEntry(
        action="approval.approve" if i % 2 else "plc.command.start",
        person=f"operator{i % 3}",
        parameters={"program": f"P{i:03d}", "comment": "ok to run", "speed_pct": 50 + i},
        result="accepted" if i % 4 else "rejected:late",
        cell_mode="auto",
        safety_revision=100 + i,
        approval_id=f"apr-{i}",
        source=source,
    )


def _tamper(db: Path, *statements: str) -> None:
    conn = sqlite3.connect(db)
    try:
        conn.execute("DROP TRIGGER IF EXISTS ledger_no_update")
        conn.execute("DROP TRIGGER IF EXISTS ledger_no_delete")
        for statement in statements:
            conn.execute(statement)
        conn.commit()
    finally:
        conn.close()


@pytest.fixture
def sample_entry() -> Callable[..., AuditEntry]:
    """Build a realistic entry whose fields all depend on i, so rows differ."""
    return _sample_entry


@pytest.fixture
def tamper() -> Callable[..., None]:
    """Edit a ledger behind the writer's back, as an attacker with file access would."""
    return _tamper


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def paths(tmp_path: Path) -> LedgerPaths:
    return ledger_paths(tmp_path / "state")


@pytest.fixture
def ledger(paths: LedgerPaths, clock: FakeClock) -> Iterator[Ledger]:
    with Ledger(paths.db, paths.key, clock, head_path=paths.head) as opened:
        yield opened


@pytest.fixture
def filled(ledger: Ledger, paths: LedgerPaths) -> LedgerPaths:
    """A closed ledger of FILLED_ENTRIES entries, each appended on its own."""
    for i in range(1, FILLED_ENTRIES + 1):
        ledger.append(_sample_entry(i))
    ledger.close()
    return paths
