"""Opening the approval service's SQLite databases: WAL, synchronous=FULL, numbered migrations."""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path

BUSY_TIMEOUT_MS = 5000


class StoreError(Exception):
    """A database of the approval service cannot be opened or used; the message says which."""


def open_database(path: Path, migrations: Sequence[Sequence[str]]) -> sqlite3.Connection:
    """Open (creating if needed) a database and bring its schema to `len(migrations)`.

    Migration n (0-based) takes `PRAGMA user_version` from n to n+1. A database newer than this
    code is refused rather than guessed at.
    """
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if not path.exists():
        # Created owner-only before SQLite opens it: it holds password hashes and approvals.
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT, 0o600))
    try:
        conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    except sqlite3.Error as err:
        raise StoreError(f"{path} cannot be opened: {err}") from err
    try:
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        if conn.execute("PRAGMA journal_mode = WAL").fetchone()[0] != "wal":
            raise StoreError(f"{path} cannot use WAL journaling")
        # A lost approval or session row matters: every commit reaches the disk.
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")
        _migrate(conn, path, migrations)
    except sqlite3.Error as err:
        conn.close()
        raise StoreError(f"{path} cannot be opened: {err}") from err
    except BaseException:
        conn.close()
        raise
    return conn


def _migrate(conn: sqlite3.Connection, path: Path, migrations: Sequence[Sequence[str]]) -> None:
    version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    target = len(migrations)
    if version > target:
        raise StoreError(
            f"{path} has schema version {version}, newer than this program knows ({target})"
        )
    if version == target:
        return
    with transaction(conn):
        for statements in migrations[version:]:
            for statement in statements:
                conn.execute(statement)
        conn.execute(f"PRAGMA user_version = {target}")


@contextlib.contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """One write transaction, taken at once (IMMEDIATE) so two writers never interleave."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")
