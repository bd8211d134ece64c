"""Keyed hash-chained audit ledger in SQLite: the writer, the verifier and search.

The MAC of entry n covers every stored field except the MAC itself, so an auditor holding the key
can re-verify an export with nothing but this recipe:

    mac_n = HMAC-SHA256(key, canonical(["cell.audit/1", seq, time_ns, source, action, person,
                                        parameters, result, cell_mode, safety_revision,
                                        approval_id, prev_mac]))

`canonical(x)` is `json.dumps(x, ensure_ascii=True, separators=(",", ":"))` encoded as ASCII;
`parameters` is the stored JSON text of the entry's parameters (itself canonical: sorted keys,
the same separators, ASCII only); `prev_mac` of entry 1 is 64 zeros; MACs are lowercase hex.

The head file next to the key holds `HMAC(key, canonical(["cell.audit.head/1", seq, mac]))` for
the last entry, so deleting rows from the end of the ledger is detected too. The ledger is
tamper-evident, not tamper-proof: whoever can rewrite both the database and the head file (say,
by restoring an older copy of both) is only caught by checkpoints kept off this machine.
"""

from __future__ import annotations

import fcntl
import hmac
import json
import os
import secrets
import sqlite3
import stat
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Final, Self

StrPath = str | os.PathLike[str]

KEY_BYTES: Final = 32
GENESIS_MAC: Final = "0" * 64
_ENTRY_TAG: Final = "cell.audit/1"
_HEAD_TAG: Final = "cell.audit.head/1"
_HEAD_FORMAT: Final = "cell.audit.head/1"
_SCHEMA_VERSION: Final = 1
_HEAD_MISSING: Final = "head file missing"
_HEAD_FORGED: Final = "head file MAC mismatch (forged, or written with another key)"

# Column order is the MAC preimage order (after the tag); `mac` is last and not covered.
COLUMNS: Final = (
    "seq",
    "time_ns",
    "source",
    "action",
    "person",
    "parameters",
    "result",
    "cell_mode",
    "safety_revision",
    "approval_id",
    "prev_mac",
    "mac",
)
_MAC_COVERED: Final = len(COLUMNS) - 1
_SELECT_COLUMNS: Final = ", ".join(COLUMNS)
_INSERT: Final = (
    f"INSERT INTO ledger ({_SELECT_COLUMNS}) VALUES ({', '.join('?' for _ in COLUMNS)})"
)

# Migration i takes the schema from user_version i to i + 1; statements run in one transaction.
_MIGRATIONS: Final[tuple[tuple[str, ...], ...]] = (
    (
        """
        CREATE TABLE ledger (
            seq INTEGER PRIMARY KEY,
            time_ns INTEGER NOT NULL,
            source TEXT NOT NULL,
            action TEXT NOT NULL,
            person TEXT NOT NULL,
            parameters TEXT NOT NULL,
            result TEXT NOT NULL,
            cell_mode TEXT NOT NULL,
            safety_revision INTEGER NOT NULL,
            approval_id TEXT NOT NULL,
            prev_mac TEXT NOT NULL,
            mac TEXT NOT NULL
        ) STRICT
        """,
        "CREATE INDEX ledger_time ON ledger (time_ns)",
        "CREATE INDEX ledger_person ON ledger (person)",
        "CREATE INDEX ledger_action ON ledger (action)",
        "CREATE INDEX ledger_source ON ledger (source)",
        # The triggers only stop accidents (anyone can drop them); the MAC chain catches the rest.
        """
        CREATE TRIGGER ledger_no_update BEFORE UPDATE ON ledger
        BEGIN SELECT RAISE(ABORT, 'the audit ledger is append-only'); END
        """,
        """
        CREATE TRIGGER ledger_no_delete BEFORE DELETE ON ledger
        BEGIN SELECT RAISE(ABORT, 'the audit ledger is append-only'); END
        """,
    ),
)

# allow_nan stays on for the row encoder: stored values never hold NaN, and a tampered value
# must yield a MAC mismatch rather than an exception.
_ROW_ENCODER: Final = json.JSONEncoder(ensure_ascii=True, separators=(",", ":"))
_PARAMETERS_ENCODER: Final = json.JSONEncoder(
    ensure_ascii=True, separators=(",", ":"), sort_keys=True, allow_nan=False
)


class LedgerError(Exception):
    """The ledger cannot be opened, read or written (not: the ledger was found tampered)."""


class KeyFileError(LedgerError):
    """The MAC key file is missing, unsafe (group/world accessible) or malformed."""


class LedgerNotFoundError(LedgerError, FileNotFoundError):
    """The ledger database file does not exist."""


class LedgerLockedError(LedgerError):
    """Another writer already holds this ledger open."""


class LedgerIntegrityError(LedgerError):
    """The writer refuses to append to a ledger whose end does not check out."""

    def __init__(self, report: VerifyReport) -> None:
        where = f" at entry {report.first_bad_seq}" if report.first_bad_seq is not None else ""
        super().__init__(
            f"refusing to append to a ledger that fails its check{where}: {report.reason}; "
            "keep the files as evidence, run `cell audit verify`, and start a new ledger"
        )
        self.report = report  # what the check found, for the alarm text


@dataclass(frozen=True, slots=True)
class AuditEntry:
    """One thing that happened, as a service hands it to the ledger."""

    action: str  # what was done, dotted: "approval.approve", "plc.command.start"
    person: str  # who asked or signed; "" when no human was involved
    parameters: Mapping[str, object]  # JSON-serialisable details (program, old/new value, reason)
    result: str  # "accepted", "rejected:late", "ok", ...
    cell_mode: str  # the cell's mode when it happened ("auto", "manual", "maintenance")
    safety_revision: int  # revision of the safety snapshot the decision was based on
    approval_id: str = ""  # the approval this acts on or creates; "" when none
    source: str = ""  # the service that recorded it; a ServiceLedgerWriter always sets it


@dataclass(frozen=True, slots=True)
class LedgerRecord:
    """One stored ledger entry with its place in the chain."""

    seq: int  # 1-based, gapless
    time_ns: int  # wall clock when appended, ns since the Unix epoch
    action: str
    person: str
    parameters: Mapping[str, object]
    result: str
    cell_mode: str
    safety_revision: int
    approval_id: str
    source: str
    prev_mac: str  # hex MAC of entry seq - 1 (64 zeros for entry 1)
    mac: str  # hex HMAC-SHA256 over this entry, see the module docstring


@dataclass(frozen=True, slots=True)
class LedgerStatistics:
    """Diagnostics of an open ledger, for the console and /metrics."""

    entries: int
    last_seq: int
    db_bytes: int


@dataclass(frozen=True, slots=True)
class VerifyReport:
    """The verdict on a ledger: intact, or the first entry that fails and why."""

    ok: bool
    entries: int  # rows present in the ledger
    first_bad_seq: int | None  # first entry that is wrong or missing; None when ok or unknown
    reason: str  # "ok", "mac mismatch", "sequence gap: entry 5 missing", "tail truncated: ..."


@dataclass(frozen=True, slots=True)
class LedgerPaths:
    """Where one ledger's files live, so every caller uses the same layout."""

    db: Path
    key: Path
    head: Path


def ledger_paths(state_dir: StrPath) -> LedgerPaths:
    """Return the ledger file layout under a state directory (`<state_dir>/audit/...`)."""
    audit_dir = Path(state_dir) / "audit"
    key = audit_dir / "ledger.key"
    return LedgerPaths(db=audit_dir / "ledger.sqlite3", key=key, head=default_head_path(key))


def default_head_path(key_path: StrPath) -> Path:
    """Return where the head file lives when not given: next to the key, suffix `.head`."""
    return Path(key_path).with_suffix(".head")


@dataclass(frozen=True, slots=True)
class _Head:
    seq: int
    mac: str


def _row_mac(key: bytes, covered: Sequence[object]) -> str:
    preimage = _ROW_ENCODER.encode([_ENTRY_TAG, *covered]).encode("ascii")
    return hmac.digest(key, preimage, "sha256").hex()


def _head_mac(key: bytes, seq: int, mac: str) -> str:
    preimage = _ROW_ENCODER.encode([_HEAD_TAG, seq, mac]).encode("ascii")
    return hmac.digest(key, preimage, "sha256").hex()


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _key_from_fd(fd: int, path: Path) -> bytes:
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        raise KeyFileError(f"audit key {path} is not a regular file")
    if info.st_mode & 0o077:
        raise KeyFileError(
            f"audit key {path} is accessible by group or others "
            f"(mode {stat.S_IMODE(info.st_mode):04o}); it must be 0600 or stricter. "
            "Treat the key as exposed: restrict it and tell the auditors"
        )
    key = os.read(fd, KEY_BYTES + 1)
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"audit key {path} must hold exactly {KEY_BYTES} bytes")
    return key


def _open_key(path: Path) -> tuple[int, bytes]:
    """Open and check the key file; the caller owns (and must close) the returned fd."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError as err:
        raise KeyFileError(f"audit key {path} is missing") from err
    except OSError as err:
        raise KeyFileError(f"audit key {path} cannot be opened: {err.strerror}") from err
    try:
        return fd, _key_from_fd(fd, path)
    except BaseException:
        os.close(fd)
        raise


def _load_key(path: Path) -> bytes:
    fd, key = _open_key(path)
    os.close(fd)
    return key


def _create_key(path: Path) -> None:
    # O_EXCL with the final mode: the key is never, even briefly, readable by others.
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return  # another process created it first; the caller opens and checks it
    try:
        os.write(fd, secrets.token_bytes(KEY_BYTES))
        os.fsync(fd)
    finally:
        os.close(fd)
    _fsync_dir(path.parent)


def _read_head(path: Path, key: bytes) -> _Head | str:
    """Return the head, or a sentence saying why there is no trustworthy one."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return _HEAD_MISSING
    except OSError as err:
        return f"head file unreadable: {err.strerror}"
    try:
        data = json.loads(raw)
        seq, mac, head_mac = data["seq"], data["mac"], data["head_mac"]
        format_ok = data.get("format") == _HEAD_FORMAT
    except (ValueError, KeyError, TypeError, AttributeError):
        return "head file corrupt"
    if (
        not format_ok
        or type(seq) is not int
        or seq < 0
        or not isinstance(mac, str)
        or not isinstance(head_mac, str)
    ):
        return "head file corrupt"
    if not hmac.compare_digest(_head_mac(key, seq, mac).encode(), head_mac.encode()):
        return _HEAD_FORGED
    return _Head(seq=seq, mac=mac)


def _write_head(path: Path, key: bytes, seq: int, mac: str) -> None:
    data = {"format": _HEAD_FORMAT, "seq": seq, "mac": mac, "head_mac": _head_mac(key, seq, mac)}
    tmp = path.with_name(path.name + ".tmp")
    # Write aside and rename, so a crash leaves the old head or the new one, never half of one.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, (json.dumps(data) + "\n").encode("ascii"))
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class _ChainCheck:
    """Streaming verifier: feed rows in seq order, then ask for the verdict."""

    def __init__(
        self,
        key: bytes,
        head: _Head | str,
        *,
        first_seq: int = 1,
        prev_mac: str | None = GENESIS_MAC,
    ) -> None:
        self._key = key
        self._head = head
        self._expected_seq = first_seq
        self._prev_mac = prev_mac  # None: the first row's predecessor is not being checked
        self._last_seq = first_seq - 1
        self._entries = 0
        self._failure: tuple[int | None, str] | None = None
        self._head_row_mac: str | None = None

    def _fail(self, seq: int | None, reason: str) -> None:
        if self._failure is None:
            self._failure = (seq, reason)

    def feed(self, row: Sequence[object]) -> None:
        """Check one row; after the first failure rows are only counted."""
        self._entries += 1
        if self._failure is not None:
            return
        expected = self._expected_seq
        seq = row[0]
        if type(seq) is not int:
            self._fail(expected, "malformed entry")
            return
        if seq != expected:
            if seq < expected:
                self._fail(seq, f"unexpected entry {seq} before entry {expected}")
            elif seq == expected + 1:
                self._fail(expected, f"sequence gap: entry {expected} missing")
            else:
                self._fail(expected, f"sequence gap: entries {expected}-{seq - 1} missing")
            return
        try:
            mac = _row_mac(self._key, row[:_MAC_COVERED])
        except (TypeError, ValueError):
            self._fail(seq, "malformed entry")
            return
        stored_mac = row[_MAC_COVERED]
        if mac != stored_mac:
            self._fail(seq, "mac mismatch")
            return
        if self._prev_mac is not None and row[_MAC_COVERED - 1] != self._prev_mac:
            self._fail(seq, f"chain broken: prev_mac does not match entry {seq - 1}")
            return
        if isinstance(self._head, _Head) and seq == self._head.seq:
            self._head_row_mac = mac
        self._prev_mac = mac
        self._last_seq = seq
        self._expected_seq = seq + 1

    def fail_unreadable(self, err: sqlite3.Error) -> None:
        """Record that the database could not be read past the rows fed so far."""
        self._fail(self._expected_seq, f"database unreadable: {err}")

    def finish(self) -> VerifyReport:
        """Return the verdict, comparing the chain's end against the head."""
        head = self._head
        if self._failure is not None:
            seq, reason = self._failure
            if reason == "mac mismatch" and seq == 1 and head == _HEAD_FORGED:
                reason = "mac mismatch (the head fails too: wrong key?)"
            return VerifyReport(False, self._entries, seq, reason)
        if isinstance(head, str):
            return VerifyReport(False, self._entries, None, head)
        if head.seq > self._last_seq:
            return VerifyReport(
                False,
                self._entries,
                self._last_seq + 1,
                f"tail truncated: head says {head.seq}, ledger ends at {self._last_seq}",
            )
        # A head behind the end is fine (a crash between commit and head update); a head that
        # names a different entry means the chain was rebuilt or swapped.
        if head.seq >= 1 and self._head_row_mac != head.mac:
            return VerifyReport(
                False,
                self._entries,
                head.seq,
                f"head mismatch: entry {head.seq} is not the one the head file recorded",
            )
        return VerifyReport(True, self._entries, None, "ok")


def _check_schema_version(conn: sqlite3.Connection) -> None:
    version = int(conn.execute("PRAGMA user_version").fetchone()[0])
    if version > _SCHEMA_VERSION:
        raise LedgerError(
            f"ledger schema version {version} is newer than this software ({_SCHEMA_VERSION})"
        )


@contextmanager
def _open_readonly(db_path: Path) -> Iterator[sqlite3.Connection]:
    if not db_path.is_file():
        raise LedgerNotFoundError(f"audit ledger {db_path} not found")
    try:
        conn = sqlite3.connect(
            db_path.absolute().as_uri() + "?mode=ro", uri=True, isolation_level=None
        )
    except sqlite3.Error as err:
        raise LedgerError(f"audit ledger {db_path} cannot be opened: {err}") from err
    try:
        yield conn
    finally:
        conn.close()


def _stream_check(
    db_path: Path,
    key_path: Path,
    head_path: Path | None,
    on_row: Callable[[tuple[object, ...]], None],
) -> VerifyReport:
    """Walk every row once in seq order, verifying as it goes and handing each row to on_row."""
    if not db_path.is_file() and not key_path.exists():
        raise LedgerNotFoundError(f"audit ledger {db_path} not found")
    key = _load_key(key_path)
    # The head is read before the database snapshot: it is only ever written after a commit,
    # so a writer appending meanwhile can make it lag the snapshot but never lead it.
    head = _read_head(head_path if head_path is not None else default_head_path(key_path), key)
    if not db_path.is_file() and isinstance(head, _Head) and head.seq > 0:
        return VerifyReport(False, 0, 1, f"ledger missing: head says {head.seq} entries")
    check = _ChainCheck(key, head)
    with _open_readonly(db_path) as conn:
        try:
            _check_schema_version(conn)
            for row in conn.execute(f"SELECT {_SELECT_COLUMNS} FROM ledger ORDER BY seq"):
                check.feed(row)
                on_row(row)
        except sqlite3.DatabaseError as err:
            check.fail_unreadable(err)
    return check.finish()


def verify(
    db_path: StrPath, key_path: StrPath, *, head_path: StrPath | None = None
) -> VerifyReport:
    """Check every entry's MAC, the chain, the sequence and the head; streams, read-only."""
    return _stream_check(
        Path(db_path),
        Path(key_path),
        Path(head_path) if head_path is not None else None,
        lambda row: None,
    )


def _parameters_from_json(seq: int, text: str) -> Mapping[str, object]:
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise LedgerError(f"entry {seq} has unreadable parameters; run `cell audit verify`")
    return MappingProxyType(value)


def _record_from_row(row: Sequence[object]) -> LedgerRecord:
    (seq, time_ns, source, action, person, parameters, result, cell_mode) = row[:8]
    (safety_revision, approval_id, prev_mac, mac) = row[8:]
    # The STRICT table guarantees these types unless someone rebuilt it; say so instead of
    # handing out a record that lies about its types.
    if not (
        type(seq) is int
        and type(time_ns) is int
        and type(safety_revision) is int
        and isinstance(source, str)
        and isinstance(action, str)
        and isinstance(person, str)
        and isinstance(parameters, str)
        and isinstance(result, str)
        and isinstance(cell_mode, str)
        and isinstance(approval_id, str)
        and isinstance(prev_mac, str)
        and isinstance(mac, str)
    ):
        raise LedgerError(f"malformed ledger row {row[0]!r}; run `cell audit verify`")
    return LedgerRecord(
        seq=seq,
        time_ns=time_ns,
        action=action,
        person=person,
        parameters=_parameters_from_json(seq, parameters),
        result=result,
        cell_mode=cell_mode,
        safety_revision=safety_revision,
        approval_id=approval_id,
        source=source,
        prev_mac=prev_mac,
        mac=mac,
    )


def _glob_literal(text: str) -> str:
    # GLOB is case-sensitive and index-friendly, unlike LIKE; bracket its wildcards.
    return "".join(f"[{c}]" if c in "*?[" else c for c in text)


def search(
    db_path: StrPath,
    *,
    start_ns: int | None = None,
    end_ns: int | None = None,
    person: str | None = None,
    action_prefix: str | None = None,
    source: str | None = None,
    limit: int = 100,
    offset: int = 0,
    newest_first: bool = False,
) -> list[LedgerRecord]:
    """Return stored entries matching every given filter (time in [start_ns, end_ns)), by seq."""
    if limit < 0 or offset < 0:
        raise ValueError("limit and offset must not be negative")
    clauses: list[str] = []
    values: list[object] = []
    if start_ns is not None:
        clauses.append("time_ns >= ?")
        values.append(start_ns)
    if end_ns is not None:
        clauses.append("time_ns < ?")
        values.append(end_ns)
    if person is not None:
        clauses.append("person = ?")
        values.append(person)
    if action_prefix:
        clauses.append("action GLOB ?")
        values.append(_glob_literal(action_prefix) + "*")
    if source is not None:
        clauses.append("source = ?")
        values.append(source)
    where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
    order = "DESC" if newest_first else "ASC"
    sql = f"SELECT {_SELECT_COLUMNS} FROM ledger {where} ORDER BY seq {order} LIMIT ? OFFSET ?"
    with _open_readonly(Path(db_path)) as conn:
        try:
            _check_schema_version(conn)
            rows = conn.execute(sql, (*values, limit, offset)).fetchall()
        except sqlite3.Error as err:
            raise LedgerError(f"audit ledger {db_path} cannot be searched: {err}") from err
    return [_record_from_row(row) for row in rows]


def _require_str(name: str, value: object, *, allow_empty: bool = True) -> str:
    if not isinstance(value, str):
        raise TypeError(f"audit entry {name} must be a str, not {type(value).__name__}")
    if not allow_empty and not value:
        raise ValueError(f"audit entry {name} must not be empty")
    # "" + value: a str enum member becomes its plain value, as JSON and SQLite would see it.
    return "" + value


def _require_int(name: str, value: object) -> int:
    # bool is an int subclass but would be stored as 1/0 and MAC'd as true/false: refuse it.
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"audit entry {name} must be an int, not {type(value).__name__}")
    return int(value)


class Ledger:
    """The single writer of one audit ledger: appends entries to a keyed hash chain."""

    def __init__(
        self,
        db_path: StrPath,
        key_path: StrPath,
        clock_ns: Callable[[], int],
        *,
        head_path: StrPath | None = None,
    ) -> None:
        self._db_path = Path(db_path)
        self._key_path = Path(key_path)
        self._head_path = (
            Path(head_path) if head_path is not None else default_head_path(self._key_path)
        )
        self._clock_ns = clock_ns
        self._lock = threading.Lock()  # serialises appends, so exactly one chain head exists
        self._conn: sqlite3.Connection | None = None
        self._key_fd: int | None = None  # held open and flock'ed: one writer per ledger
        self._key = b""
        self._last_seq = 0
        self._last_mac = GENESIS_MAC
        self._entries = 0
        try:
            self._open()
        except BaseException:
            self._release()
            raise

    def _open(self) -> None:
        for directory in {self._db_path.parent, self._key_path.parent, self._head_path.parent}:
            directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        try:
            conn = sqlite3.connect(self._db_path, isolation_level=None, check_same_thread=False)
            self._conn = conn
            if conn.execute("PRAGMA journal_mode = WAL").fetchone()[0] != "wal":
                raise LedgerError(f"audit ledger {self._db_path} cannot use WAL journaling")
            conn.execute("PRAGMA synchronous = FULL")
            _check_schema_version(conn)
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
            has_rows = (
                version >= 1 and conn.execute("SELECT 1 FROM ledger LIMIT 1").fetchone() is not None
            )
        except sqlite3.Error as err:
            raise LedgerError(f"audit ledger {self._db_path} cannot be opened: {err}") from err
        if not self._key_path.exists():
            if has_rows or self._head_path.exists():
                # A new key would make every existing entry unverifiable: refuse, loudly.
                raise KeyFileError(
                    f"audit key {self._key_path} is missing but the ledger {self._db_path} "
                    "already has entries or a head file; restore the key instead of making one"
                )
            _create_key(self._key_path)
        self._key_fd, self._key = _open_key(self._key_path)
        try:
            fcntl.flock(self._key_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            raise LedgerLockedError(
                f"audit ledger {self._db_path} is already open by another writer"
            ) from err
        try:
            self._migrate(conn, version)
            self._check_tail(conn)
        except sqlite3.Error as err:
            raise LedgerError(f"audit ledger {self._db_path} cannot be opened: {err}") from err

    @staticmethod
    def _migrate(conn: sqlite3.Connection, version: int) -> None:
        if version >= _SCHEMA_VERSION:
            return
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statements in _MIGRATIONS[version:]:
                for statement in statements:
                    conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {_SCHEMA_VERSION}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    def _check_tail(self, conn: sqlite3.Connection) -> None:
        """Refuse to extend a chain whose end was cut or swapped; appending would hide it."""
        head = _read_head(self._head_path, self._key)
        last_seq, entries = conn.execute(
            "SELECT coalesce(max(seq), 0), count(*) FROM ledger"
        ).fetchone()
        if isinstance(head, str):
            if entries == 0 and head == _HEAD_MISSING:
                _write_head(self._head_path, self._key, 0, GENESIS_MAC)
                return
            raise LedgerIntegrityError(VerifyReport(False, entries, None, head))
        if head.seq > last_seq:
            raise LedgerIntegrityError(
                VerifyReport(
                    False,
                    entries,
                    last_seq + 1,
                    f"tail truncated: head says {head.seq}, ledger ends at {last_seq}",
                )
            )
        # Only the rows from the head on are re-checked here; a full verify is `verify()`'s job.
        start = max(head.seq, 1)
        check = _ChainCheck(
            self._key, head, first_seq=start, prev_mac=GENESIS_MAC if start == 1 else None
        )
        last_mac = GENESIS_MAC
        for row in conn.execute(
            f"SELECT {_SELECT_COLUMNS} FROM ledger WHERE seq >= ? ORDER BY seq", (start,)
        ):
            check.feed(row)
            last_mac = row[_MAC_COVERED]
        report = check.finish()
        if not report.ok:
            raise LedgerIntegrityError(replace(report, entries=entries))
        self._last_seq, self._last_mac, self._entries = last_seq, last_mac, entries
        if head.seq != last_seq:
            _write_head(self._head_path, self._key, last_seq, last_mac)

    def _release(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._key_fd is not None:
            os.close(self._key_fd)  # also drops the writer lock
            self._key_fd = None
        self._key = b""

    def _require_open(self) -> sqlite3.Connection:
        if self._conn is None:
            raise LedgerError(f"audit ledger {self._db_path} is closed")
        return self._conn

    def _seal(
        self, entry: AuditEntry, seq: int, prev_mac: str
    ) -> tuple[LedgerRecord, tuple[object, ...]]:
        parameters = _PARAMETERS_ENCODER.encode(dict(entry.parameters))
        covered: tuple[object, ...] = (
            seq,
            _require_int("time_ns", self._clock_ns()),
            _require_str("source", entry.source, allow_empty=False),
            _require_str("action", entry.action, allow_empty=False),
            _require_str("person", entry.person),
            parameters,
            _require_str("result", entry.result),
            _require_str("cell_mode", entry.cell_mode),
            _require_int("safety_revision", entry.safety_revision),
            _require_str("approval_id", entry.approval_id),
            prev_mac,
        )
        row = (*covered, _row_mac(self._key, covered))
        return _record_from_row(row), row

    def append(self, entry: AuditEntry) -> LedgerRecord:
        """Append one entry; it is on disk (database and head) before this returns."""
        return self.append_many((entry,))[0]

    def append_many(self, entries: Iterable[AuditEntry]) -> list[LedgerRecord]:
        """Append entries in one transaction, all or none; durable before this returns."""
        with self._lock:
            conn = self._require_open()
            records: list[LedgerRecord] = []
            rows: list[tuple[object, ...]] = []
            seq, mac = self._last_seq, self._last_mac
            for entry in entries:
                record, row = self._seal(entry, seq + 1, mac)
                records.append(record)
                rows.append(row)
                seq, mac = record.seq, record.mac
            if not rows:
                return records
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    conn.executemany(_INSERT, rows)
                    conn.execute("COMMIT")
                except BaseException:
                    if conn.in_transaction:
                        conn.execute("ROLLBACK")
                    raise
            except sqlite3.Error as err:
                raise LedgerError(f"audit ledger {self._db_path} append failed: {err}") from err
            self._last_seq, self._last_mac = seq, mac
            self._entries += len(rows)
            try:
                _write_head(self._head_path, self._key, seq, mac)
            except OSError as err:
                # The entries are committed; the next append or open brings the head up to date.
                raise LedgerError(
                    f"audit entries up to {seq} were committed but the head file "
                    f"{self._head_path} could not be updated: {err.strerror}"
                ) from err
            return records

    def writer_for(self, source: str) -> ServiceLedgerWriter:
        """Return a writer that stamps `source` on every entry it appends."""
        return ServiceLedgerWriter(self, source)

    def statistics(self) -> LedgerStatistics:
        """Return entry count, last sequence number and database size."""
        with self._lock:
            conn = self._require_open()
            page_count = int(conn.execute("PRAGMA page_count").fetchone()[0])
            page_size = int(conn.execute("PRAGMA page_size").fetchone()[0])
            return LedgerStatistics(
                entries=self._entries, last_seq=self._last_seq, db_bytes=page_count * page_size
            )

    def close(self) -> None:
        """Close the database and release the writer lock; safe to call twice."""
        with self._lock:
            self._release()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class ServiceLedgerWriter:
    """Appends on behalf of one service; the service's name overrides any source given."""

    def __init__(self, ledger: Ledger, source: str) -> None:
        self._ledger = ledger
        self._source = _require_str("source", source, allow_empty=False)

    @property
    def source(self) -> str:
        """The service name stamped on every entry."""
        return self._source

    def append(self, entry: AuditEntry) -> LedgerRecord:
        """Append one entry as this service."""
        return self._ledger.append(replace(entry, source=self._source))

    def append_many(self, entries: Iterable[AuditEntry]) -> list[LedgerRecord]:
        """Append entries as this service, in one transaction."""
        return self._ledger.append_many(replace(e, source=self._source) for e in entries)
