"""The identity store: users with their roles and password hashes, sessions, and the outbox of
user changes.

The store is a SQLite database owned by the approval process (`<state_dir>/approval/
identity.sqlite3`); the `cell user` command line opens it too, and records each change it makes
in an outbox table that the running service drains into the audit ledger (the ledger has one
writer, so the command line cannot append to it itself). Session tokens are random and only their
SHA-256 is stored, so reading the database gives no usable token.
"""

from __future__ import annotations

import getpass
import hashlib
import json
import secrets
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from argon2 import PasswordHasher

from cell._approvaltypes import Role, UserInfo
from cell.approval._accounts import (
    InvalidUserError,
    UnknownUserError,
    UserExistsError,
    check_new_password,
    normalize_user_name,
    valid_user_name,
)
from cell.approval._db import open_database, transaction

_MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        """CREATE TABLE users (
            username TEXT PRIMARY KEY,
            password_hash TEXT NOT NULL,
            roles TEXT NOT NULL,
            disabled INTEGER NOT NULL DEFAULT 0,
            created_at_ns INTEGER NOT NULL,
            updated_at_ns INTEGER NOT NULL
        )""",
        """CREATE TABLE sessions (
            token_sha256 TEXT PRIMARY KEY,
            username TEXT NOT NULL REFERENCES users(username) ON DELETE CASCADE,
            terminal TEXT NOT NULL,
            created_at_ns INTEGER NOT NULL,
            last_seen_ns INTEGER NOT NULL
        )""",
        "CREATE INDEX sessions_by_user ON sessions(username)",
        """CREATE TABLE user_events (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            at_ns INTEGER NOT NULL,
            action TEXT NOT NULL,
            username TEXT NOT NULL,
            parameters_json TEXT NOT NULL,
            ledgered INTEGER NOT NULL DEFAULT 0
        )""",
    ),
)


def identity_db_path(state_dir: Path) -> Path:
    """Where the identity store of a cell lives."""
    return state_dir / "approval" / "identity.sqlite3"


def _roles_text(roles: frozenset[Role]) -> str:
    return ",".join(sorted(role.value for role in roles))


def _roles_from_text(text: str) -> frozenset[Role]:
    known = {role.value: role for role in Role}
    return frozenset(known[name] for name in text.split(",") if name in known)


def _token_digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass(frozen=True, slots=True)
class UserEvent:
    """A user change made by the command line, not yet in the ledger."""

    event_id: int
    at_ns: int
    action: str
    username: str
    parameters: dict[str, object]


@dataclass(frozen=True, slots=True)
class SessionRow:
    """A stored session with its user's roles and status now."""

    username: str
    terminal: str
    created_at_ns: int
    last_seen_ns: int
    roles: frozenset[Role]
    disabled: bool


class IdentityStore:
    """The users and sessions database. Synchronous: the CLI uses it directly."""

    def __init__(
        self, path: Path, hasher: PasswordHasher, wall_ns: Callable[[], int], actor: str = ""
    ) -> None:
        self._path = path
        self._hasher = hasher
        self._wall_ns = wall_ns
        # Who makes changes through this store, for the outbox ("cli:<os user>", "service").
        self._actor = actor or f"cli:{_os_user()}"
        self._conn = open_database(path, _MIGRATIONS)

    @property
    def hasher(self) -> PasswordHasher:
        """The password hasher this store hashes with."""
        return self._hasher

    def close(self) -> None:
        """Close the database; safe to call twice."""
        self._conn.close()

    # -- users -----------------------------------------------------------------------------

    def add_user(
        self,
        name: str,
        password: str,
        roles: frozenset[Role],
        *,
        check_password: bool = True,
        person: str = "",
    ) -> UserInfo:
        """Create a user; raises UserExistsError or InvalidUserError.

        `person` is the administrator making the change, when one does (for the ledger).
        """
        username = self._valid_name(name)
        if not roles:
            raise InvalidUserError("a user needs at least one role (--role)")
        if check_password:
            check_new_password(password)
        password_hash = self._hasher.hash(password)
        now = self._wall_ns()
        try:
            with transaction(self._conn):
                self._conn.execute(
                    "INSERT INTO users (username, password_hash, roles, disabled, created_at_ns,"
                    " updated_at_ns) VALUES (?, ?, ?, 0, ?, ?)",
                    (username, password_hash, _roles_text(roles), now, now),
                )
                self._event(
                    "identity.user_add",
                    username,
                    {"roles": sorted(r.value for r in roles)},
                    now,
                    person,
                )
        except sqlite3.IntegrityError as err:
            raise UserExistsError(f"user {username!r} already exists") from err
        return UserInfo(username, roles, False, now, now)

    def set_password(self, name: str, password: str, *, person: str = "") -> int:
        """Replace a user's password; their sessions end (how many is returned)."""
        username = normalize_user_name(name)
        check_new_password(password)
        password_hash = self._hasher.hash(password)
        now = self._wall_ns()
        with transaction(self._conn):
            changed = self._conn.execute(
                "UPDATE users SET password_hash = ?, updated_at_ns = ? WHERE username = ?",
                (password_hash, now, username),
            ).rowcount
            if not changed:
                raise UnknownUserError(f"no user {username!r}")
            ended = self._end_sessions(username)
            self._event("identity.user_passwd", username, {"sessions_ended": ended}, now, person)
        return ended

    def set_disabled(self, name: str, disabled: bool, *, person: str = "") -> bool:
        """Disable (ending every session) or enable a user; whether anything changed."""
        username = normalize_user_name(name)
        now = self._wall_ns()
        with transaction(self._conn):
            row = self._conn.execute(
                "SELECT disabled FROM users WHERE username = ?", (username,)
            ).fetchone()
            if row is None:
                raise UnknownUserError(f"no user {username!r}")
            if bool(row[0]) == disabled:
                return False
            self._conn.execute(
                "UPDATE users SET disabled = ?, updated_at_ns = ? WHERE username = ?",
                (int(disabled), now, username),
            )
            ended = self._end_sessions(username) if disabled else 0
            action = "identity.user_disable" if disabled else "identity.user_enable"
            self._event(action, username, {"sessions_ended": ended}, now, person)
        return True

    def set_roles(self, name: str, roles: frozenset[Role], *, person: str = "") -> bool:
        """Replace a user's roles (read at every session check); whether anything changed."""
        username = normalize_user_name(name)
        if not roles:
            raise InvalidUserError("a user needs at least one role")
        now = self._wall_ns()
        with transaction(self._conn):
            row = self._conn.execute(
                "SELECT roles FROM users WHERE username = ?", (username,)
            ).fetchone()
            if row is None:
                raise UnknownUserError(f"no user {username!r}")
            before = _roles_from_text(row[0])
            if before == roles:
                return False
            self._conn.execute(
                "UPDATE users SET roles = ?, updated_at_ns = ? WHERE username = ?",
                (_roles_text(roles), now, username),
            )
            self._event(
                "identity.user_roles",
                username,
                {
                    "roles": sorted(r.value for r in roles),
                    "roles_before": sorted(r.value for r in before),
                },
                now,
                person,
            )
        return True

    def users(self) -> list[UserInfo]:
        """Every user, by name."""
        rows = self._conn.execute(
            "SELECT username, roles, disabled, created_at_ns, updated_at_ns FROM users "
            "ORDER BY username"
        ).fetchall()
        return [UserInfo(r[0], _roles_from_text(r[1]), bool(r[2]), r[3], r[4]) for r in rows]

    def user(self, name: str) -> UserInfo | None:
        """One user, or None."""
        row = self._conn.execute(
            "SELECT username, roles, disabled, created_at_ns, updated_at_ns FROM users "
            "WHERE username = ?",
            (normalize_user_name(name),),
        ).fetchone()
        if row is None:
            return None
        return UserInfo(row[0], _roles_from_text(row[1]), bool(row[2]), row[3], row[4])

    def user_count(self) -> int:
        """How many users exist, enabled or not."""
        return int(self._conn.execute("SELECT count(*) FROM users").fetchone()[0])

    def password_hash(self, username: str) -> str | None:
        """The stored hash of one user; stays inside this process."""
        row = self._conn.execute(
            "SELECT password_hash FROM users WHERE username = ?", (username,)
        ).fetchone()
        return None if row is None else str(row[0])

    def replace_hash(self, username: str, old_hash: str, new_hash: str) -> None:
        """Upgrade a hash made with older parameters, unless the password changed meanwhile."""
        self._conn.execute(
            "UPDATE users SET password_hash = ? WHERE username = ? AND password_hash = ?",
            (new_hash, username, old_hash),
        )

    def _valid_name(self, name: str) -> str:
        return valid_user_name(name)

    # -- sessions --------------------------------------------------------------------------

    def create_session(self, username: str, terminal: str, now_ns: int) -> str:
        """Open a session; returns the token, whose hash alone is stored."""
        token = secrets.token_urlsafe(32)
        self._conn.execute(
            "INSERT INTO sessions (token_sha256, username, terminal, created_at_ns, last_seen_ns)"
            " VALUES (?, ?, ?, ?, ?)",
            (_token_digest(token), username, terminal[:128], now_ns, now_ns),
        )
        return token

    def find_session(self, token: str) -> SessionRow | None:
        """The stored session behind a token, with its user's roles and status now."""
        row = self._conn.execute(
            "SELECT s.username, s.terminal, s.created_at_ns, s.last_seen_ns, u.roles, u.disabled"
            " FROM sessions s JOIN users u ON u.username = s.username WHERE s.token_sha256 = ?",
            (_token_digest(token),),
        ).fetchone()
        if row is None:
            return None
        return SessionRow(row[0], row[1], row[2], row[3], _roles_from_text(row[4]), bool(row[5]))

    def touch_session(self, token: str, now_ns: int) -> None:
        """Note that a session was used now (its inactivity expiry moves on)."""
        self._conn.execute(
            "UPDATE sessions SET last_seen_ns = ? WHERE token_sha256 = ?",
            (now_ns, _token_digest(token)),
        )

    def end_session(self, token: str) -> str:
        """End one session; the user name it belonged to, or "" when there was none."""
        digest = _token_digest(token)
        row = self._conn.execute(
            "DELETE FROM sessions WHERE token_sha256 = ? RETURNING username", (digest,)
        ).fetchone()
        return "" if row is None else str(row[0])

    def end_sessions_before(self, created_before_ns: int, seen_before_ns: int) -> int:
        """Delete every session past its absolute or its inactivity expiry."""
        return self._conn.execute(
            "DELETE FROM sessions WHERE created_at_ns < ? OR last_seen_ns < ?",
            (created_before_ns, seen_before_ns),
        ).rowcount

    def session_count(self, username: str | None = None) -> int:
        """How many sessions are stored, of one user or of everyone."""
        if username is None:
            return int(self._conn.execute("SELECT count(*) FROM sessions").fetchone()[0])
        return int(
            self._conn.execute(
                "SELECT count(*) FROM sessions WHERE username = ?", (username,)
            ).fetchone()[0]
        )

    def _end_sessions(self, username: str) -> int:
        return self._conn.execute("DELETE FROM sessions WHERE username = ?", (username,)).rowcount

    # -- outbox ----------------------------------------------------------------------------

    def _event(
        self, action: str, username: str, parameters: dict[str, object], now: int, person: str
    ) -> None:
        # `person` (the administrator, for changes made from the console) becomes the ledger
        # entry's person; `by` says through which door the change came.
        noted = parameters | {"by": self._actor} | ({"person": person} if person else {})
        self._conn.execute(
            "INSERT INTO user_events (at_ns, action, username, parameters_json) "
            "VALUES (?, ?, ?, ?)",
            (now, action, username, json.dumps(noted, sort_keys=True)),
        )

    def unledgered_events(self, limit: int = 100) -> list[UserEvent]:
        """User changes not yet recorded in the ledger, oldest first."""
        rows = self._conn.execute(
            "SELECT id, at_ns, action, username, parameters_json FROM user_events "
            "WHERE ledgered = 0 ORDER BY id LIMIT ?",
            (limit,),
        ).fetchall()
        return [UserEvent(r[0], r[1], r[2], r[3], dict(json.loads(r[4]))) for r in rows]

    def mark_ledgered(self, event_id: int) -> None:
        """One user change is in the ledger now."""
        self._conn.execute("UPDATE user_events SET ledgered = 1 WHERE id = ?", (event_id,))


def _os_user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"
