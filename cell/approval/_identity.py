"""Users, roles, password hashes and sessions: the identity store and the service around it.

The store is a SQLite database owned by the approval process (`<state_dir>/approval/
identity.sqlite3`); the `cell user` command line opens it too, and records each change it makes
in an outbox table that the running service drains into the audit ledger (the ledger has one
writer, so the command line cannot append to it itself).

Passwords are hashed with argon2id (argon2-cffi's RFC 9106 low-memory profile: 64 MiB, t=3,
p=4); the simulator, whose passwords are all published, hashes at a low cost instead (8 MiB, one
pass), and a login never replaces a stronger hash with a weaker one. Session tokens are random
and only their SHA-256 is stored, so reading the database gives no usable token. Every login,
failed login and logout goes to the ledger.

A password is checked for one use (`CredentialUse`): a login, a signature or a revocation.
Failed logins are limited per user name and for the whole cell; wrong passwords at signing and
at revoking are limited per person, each apart from logins and from the other, with no overall
lock, and each use hashes in slots of its own: a flood at the login page can neither lock nor
delay a signer or a supervisor revoking a lease.
"""

from __future__ import annotations

import asyncio
import enum
import getpass
import hashlib
import json
import logging
import re
import secrets
import sqlite3
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from argon2 import PasswordHasher, extract_parameters
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from cell._approvaltypes import LoginResult, Role, Session, UserInfo
from cell._clock import Clock
from cell._types import AuditEntryDraft
from cell.approval._db import open_database, transaction

log = logging.getLogger(__name__)

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]

WRONG_CREDENTIALS = "wrong user name or password"
NO_USERS = "no users exist yet: create an admin with `cell user add --role admin NAME`"
LEDGER_DOWN = "the audit ledger cannot record this right now; nothing was done, try again"
USER_NAME_RULE = "1 to 64 characters: lower-case letters, digits, '.', '_' or '-', not first"
MIN_PASSWORD_LENGTH = 8
MAX_PASSWORD_LENGTH = 1024
MAX_USER_NAME_LENGTH = 64
_USER_NAME = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
_TOKEN_MAX_LENGTH = 128
# A session's last-seen time is written at most this often, so a page load is not an fsync.
_TOUCH_GRANULARITY_NS = 15 * 1_000_000_000

# The simulated cell's users; created at service start only when `settings.sim` is true.
SIM_USERS: tuple[tuple[str, str, frozenset[Role]], ...] = (
    ("op1", "op1-sim", frozenset({Role.OPERATOR})),
    ("op2", "op2-sim", frozenset({Role.OPERATOR})),
    ("sup1", "sup1-sim", frozenset({Role.SUPERVISOR})),
    ("admin", "admin-sim", frozenset({Role.ADMIN})),
    ("viewer", "viewer-sim", frozenset({Role.VIEWER})),
    ("mes", "mes-sim", frozenset({Role.MES})),
)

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


def default_hasher() -> PasswordHasher:
    """The production hasher: argon2id, 64 MiB, 3 passes, 4 lanes (RFC 9106 low-memory)."""
    return PasswordHasher()


def sim_hasher() -> PasswordHasher:
    """The simulator's hasher: argon2id, 8 MiB, 1 pass, 1 lane.

    Every simulated user's password is published (`op1-sim`, ...), so a costly hash would guard
    nothing and cost about a second at every start of a simulated cell and a tenth of one at
    every login and signature.
    """
    return PasswordHasher(time_cost=1, memory_cost=8 * 1024, parallelism=1)


def _weaker_than(stored: str, hasher: PasswordHasher) -> bool:
    """Whether `hasher` would make a stronger hash than the stored one (so replacing it is an
    upgrade); a stored hash stronger in any parameter is kept."""
    params = extract_parameters(stored)
    return (
        params.memory_cost <= hasher.memory_cost
        and params.time_cost <= hasher.time_cost
        and params.parallelism <= hasher.parallelism
        and params.hash_len <= hasher.hash_len
    )


def normalize_user_name(name: str) -> str:
    """The one spelling of a user name: trimmed and lower-case, so `Op1` cannot pass for `op1`."""
    return name.strip().lower()


def parse_roles(names: Iterable[str]) -> frozenset[Role]:
    """Roles by name; raises InvalidUserError naming the unknown one."""
    roles = set()
    for name in names:
        try:
            roles.add(Role(name.strip().lower()))
        except ValueError:
            known = ", ".join(role.value for role in Role)
            raise InvalidUserError(f"unknown role {name!r} (known: {known})") from None
    return frozenset(roles)


def _roles_text(roles: frozenset[Role]) -> str:
    return ",".join(sorted(role.value for role in roles))


def _roles_from_text(text: str) -> frozenset[Role]:
    known = {role.value: role for role in Role}
    return frozenset(known[name] for name in text.split(",") if name in known)


def _token_digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class IdentityError(Exception):
    """A user-management request cannot be carried out; the message says why, in one line."""


class InvalidUserError(IdentityError):
    """A user name, role or password breaks the rules."""


class UserExistsError(IdentityError):
    """There is already a user with that name."""


class UnknownUserError(IdentityError):
    """There is no user with that name."""


def valid_user_name(name: str) -> str:
    """The normalized name of a new user; raises InvalidUserError when it breaks the rule."""
    username = normalize_user_name(name)
    if not _USER_NAME.fullmatch(username):
        raise InvalidUserError(f"user name {name!r} is not allowed: {USER_NAME_RULE}")
    return username


def check_new_password(password: str) -> None:
    """Refuse a password too short or too long to be set (sim passwords are exempt)."""
    if len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidUserError(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    if len(password) > MAX_PASSWORD_LENGTH:
        raise InvalidUserError(f"the password must have at most {MAX_PASSWORD_LENGTH} characters")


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


class AuthFailure(enum.Enum):
    """Why credentials were not accepted; for the ledger, never shown to a guesser."""

    NONE = "none"
    NO_USERS = "no_users"
    UNKNOWN_USER = "unknown_user"
    WRONG_PASSWORD = "wrong_password"
    DISABLED = "disabled"
    LOCKED = "locked"  # this name, for this use of the password, after its own failures
    LOCKED_OVERALL = "locked_overall"  # every login, after too many failures on the cell


class CredentialUse(enum.Enum):
    """What a password is checked for. Each use has its own failure limits and hash slots, so
    failures or a queue at the login page never hold up a signature or a revocation."""

    LOGIN = "login"  # console and OPC UA logins: anyone can try any name
    SIGNATURE = "signature"  # approve or reject, by the person of a session
    REVOCATION = "revocation"  # ending a cycle lease early, by the person of a session


@dataclass(frozen=True, slots=True)
class Authentication:
    """The verdict on a user name and password: who, with which roles, or why not."""

    username: str
    failure: AuthFailure
    reason: str = ""  # what the person is told
    roles: frozenset[Role] = frozenset()

    @property
    def ok(self) -> bool:
        """True when the password was right for an enabled user."""
        return self.failure is AuthFailure.NONE


@dataclass(frozen=True, slots=True)
class LoginLimits:
    """How many failed logins are tolerated, per user name and for the whole cell."""

    max_failures: int = 5
    window_s: float = 300.0
    first_lock_s: float = 30.0
    max_lock_s: float = 900.0
    overall_max_failures: int = 50
    overall_lock_s: float = 60.0
    tracked_names: int = 1000


@dataclass(frozen=True, slots=True)
class SignatureLimits:
    """How many wrong passwords one person may give when signing, and apart from that when
    revoking, before that alone is locked for them. There is no overall lock: it would let
    anyone who can reach the service stop everyone from signing or revoking."""

    max_failures: int = 5
    window_s: float = 300.0
    first_lock_s: float = 30.0
    max_lock_s: float = 900.0
    tracked_names: int = 1000


@dataclass(frozen=True, slots=True)
class SessionPolicy:
    """How long a session lives: idle time, refreshed by each touching check, and a hard limit."""

    inactivity_s: float = 15 * 60.0
    absolute_s: float = 12 * 3600.0


# What a person is told when a limit refuses them; a name is locked whether it exists or not,
# so none of these reveals an account.
_LOCKED_TEXT: Mapping[tuple[CredentialUse, AuthFailure], str] = {
    (CredentialUse.LOGIN, AuthFailure.LOCKED): (
        "too many failed logins for this user name; try again in {wait_s} s"
    ),
    (CredentialUse.LOGIN, AuthFailure.LOCKED_OVERALL): (
        "too many failed logins on this cell, so every login is refused; try again in {wait_s} s"
    ),
    (CredentialUse.SIGNATURE, AuthFailure.LOCKED): (
        "too many wrong passwords at signing, so signing is locked for {name}; "
        "try again in {wait_s} s"
    ),
    (CredentialUse.REVOCATION, AuthFailure.LOCKED): (
        "too many wrong passwords at revoking, so revoking is locked for {name}; "
        "try again in {wait_s} s"
    ),
}


@dataclass
class _NameFailures:
    failures: deque[int] = field(default_factory=deque)
    locked_until_ns: int = 0
    locks: int = 0


def _seconds_until(until_ns: int, now_ns: int) -> int:
    if until_ns <= now_ns:
        return 0
    return max(1, -(-(until_ns - now_ns) // 1_000_000_000))


class NameLimiter:
    """Counts failed attempts per name tried (known or not); each lock of a name in a row lasts
    twice as long as the one before. Monotonic time."""

    def __init__(self, limits: LoginLimits | SignatureLimits, attempts: str) -> None:
        self._limits = limits
        self._attempts = attempts  # what is counted, for the log: "failed logins", ...
        self._names: dict[str, _NameFailures] = {}
        self._window_ns = round(limits.window_s * 1e9)

    def lockout(self, name: str, now_ns: int) -> tuple[AuthFailure, int]:
        """(LOCKED, seconds to wait) while `name` is locked; (NONE, 0) when it may try now."""
        entry = self._names.get(name)
        wait_s = 0 if entry is None else _seconds_until(entry.locked_until_ns, now_ns)
        return (AuthFailure.LOCKED, wait_s) if wait_s else (AuthFailure.NONE, 0)

    def retry_after_s(self, name: str, now_ns: int) -> int:
        """Seconds until `name` may try again; 0 when it may now."""
        return self.lockout(name, now_ns)[1]

    def failed(self, name: str, now_ns: int) -> None:
        """Count one failed attempt; lock the name when its limit is reached."""
        limits = self._limits
        entry = self._names.setdefault(name, _NameFailures())
        _trim(entry.failures, now_ns - self._window_ns)
        entry.failures.append(now_ns)
        if len(entry.failures) >= limits.max_failures:
            entry.locks += 1
            lock_s = min(limits.first_lock_s * 2 ** (entry.locks - 1), limits.max_lock_s)
            entry.locked_until_ns = now_ns + round(lock_s * 1e9)
            entry.failures.clear()
            log.warning("name %r locked for %.0f s after %s", name, lock_s, self._attempts)
        if len(self._names) > limits.tracked_names:
            self._forget_quiet(now_ns)

    def succeeded(self, name: str) -> None:
        """A right password: the name's count and its lock history start over."""
        self._names.pop(name, None)

    def _forget_quiet(self, now_ns: int) -> None:
        # Bounded memory under a spray of made-up names: drop names neither locked nor recent.
        for name in list(self._names):
            entry = self._names[name]
            _trim(entry.failures, now_ns - self._window_ns)
            if not entry.failures and entry.locked_until_ns <= now_ns:
                del self._names[name]


class LoginLimiter:
    """Counts failed logins per user name tried (known or not) and overall; monotonic time."""

    def __init__(self, limits: LoginLimits) -> None:
        self._limits = limits
        self._names = NameLimiter(limits, "failed logins")
        self._overall: deque[int] = deque()
        self._overall_locked_until_ns = 0
        self._window_ns = round(limits.window_s * 1e9)

    def lockout(self, name: str, now_ns: int) -> tuple[AuthFailure, int]:
        """The lock that keeps `name` waiting longest (LOCKED for the name, LOCKED_OVERALL for
        every name) and the seconds to wait; (NONE, 0) when it may try now."""
        name_lock = self._names.lockout(name, now_ns)
        overall_s = _seconds_until(self._overall_locked_until_ns, now_ns)
        if overall_s and overall_s >= name_lock[1]:
            return AuthFailure.LOCKED_OVERALL, overall_s
        return name_lock

    def retry_after_s(self, name: str, now_ns: int) -> int:
        """Seconds until `name` may try again; 0 when it may now."""
        return self.lockout(name, now_ns)[1]

    def failed(self, name: str, now_ns: int) -> None:
        """Count one failed attempt; lock the name (or everything) when the limit is reached."""
        self._names.failed(name, now_ns)
        _trim(self._overall, now_ns - self._window_ns)
        self._overall.append(now_ns)
        if len(self._overall) >= self._limits.overall_max_failures:
            lock_s = self._limits.overall_lock_s
            self._overall_locked_until_ns = now_ns + round(lock_s * 1e9)
            self._overall.clear()
            log.warning("all logins refused for %.0f s: too many failures", lock_s)

    def succeeded(self, name: str) -> None:
        """A correct login: the name's count and its lock history start over."""
        self._names.succeeded(name)


def _trim(times: deque[int], before_ns: int) -> None:
    while times and times[0] < before_ns:
        times.popleft()


class IdentityService:
    """Logins, sessions and password checks for signatures and revocations, each use with its
    own rate limits and hash slots, and the ledger."""

    def __init__(
        self,
        store: IdentityStore,
        clock: Clock,
        record: Recorder,
        *,
        limits: LoginLimits | None = None,
        signature_limits: SignatureLimits | None = None,
        sessions: SessionPolicy | None = None,
        hash_slots: int = 2,
        signature_hash_slots: int = 1,
    ) -> None:
        self._store = store
        self._clock = clock
        self._record = record
        # Anyone can send logins for any name; signatures and revocations come from a person
        # already logged in. Their failures are counted apart, so a stranger at the login page
        # can lock neither a signer nor a supervisor about to revoke a lease.
        signing = signature_limits or SignatureLimits()
        self._limiters: dict[CredentialUse, LoginLimiter | NameLimiter] = {
            CredentialUse.LOGIN: LoginLimiter(limits or LoginLimits()),
            CredentialUse.SIGNATURE: NameLimiter(signing, "wrong passwords at signing"),
            CredentialUse.REVOCATION: NameLimiter(signing, "wrong passwords at revoking"),
        }
        self._sessions = sessions or SessionPolicy()
        # Each argon2 check takes 64 MiB and ~80 ms of a core; a flood must queue, not fan out.
        # Signatures and revocations have slots of their own, so they never queue behind it.
        self._hash_slots = {
            CredentialUse.LOGIN: asyncio.Semaphore(hash_slots),
            CredentialUse.SIGNATURE: asyncio.Semaphore(signature_hash_slots),
            CredentialUse.REVOCATION: asyncio.Semaphore(signature_hash_slots),
        }
        self._dummy_hash = ""
        # Housekeeping and the user-admin calls both drain the outbox; one at a time, so no
        # change is copied into the ledger twice.
        self._draining = asyncio.Lock()
        self._logins = 0
        self._failed_logins = 0
        self._failed_checks = dict.fromkeys(CredentialUse, 0)

    def statistics(self) -> dict[str, int]:
        """Counters for diagnostics."""
        return {
            "users": self._store.user_count(),
            "sessions": self._store.session_count(),
            "logins": self._logins,
            "failed_logins": self._failed_logins,
            "failed_signature_checks": self._failed_checks[CredentialUse.SIGNATURE],
            "failed_revocation_checks": self._failed_checks[CredentialUse.REVOCATION],
        }

    # -- start-up --------------------------------------------------------------------------

    def ensure_sim_users(self) -> list[str]:
        """Create the simulated cell's users that are missing; the names created."""
        created = []
        for name, password, roles in SIM_USERS:
            if self._store.user(name) is None:
                self._store.add_user(name, password, roles, check_password=False)
                created.append(name)
        return created

    def prepare_users(self, sim: bool) -> list[str]:
        """At service start: the sim users when (and only when) `sim`; warn when nobody exists."""
        created = self.ensure_sim_users() if sim else []
        # Made now, so not even the first unknown name answers slower than a known one.
        self._dummy_hash = self._store.hasher.hash(secrets.token_hex(16))
        if created:
            log.info(
                "sim: created the simulated cell's users %s (their passwords are published and "
                "hashed at the simulator's low cost)",
                ", ".join(created),
            )
        if not self.has_users():
            log.warning("no users exist, so nobody can log in or sign: %s", NO_USERS)
        return created

    def has_users(self) -> bool:
        """Whether anyone could log in at all."""
        return self._store.user_count() > 0

    async def ledger_user_changes(self) -> int:
        """Copy the outbox's user changes into the ledger; how many were copied.

        The command line's changes have no person (the OS user is in `by`); an administrator's
        from the console name them as the entry's person.
        """
        copied = 0
        async with self._draining:
            for event in self._store.unledgered_events():
                parameters = dict(event.parameters)
                person = str(parameters.pop("person", ""))
                await self._record(
                    AuditEntryDraft(
                        action=event.action,
                        result="ok",
                        person=person,
                        parameters={"username": event.username, "at_ns": event.at_ns} | parameters,
                    )
                )
                self._store.mark_ledgered(event.event_id)
                copied += 1
        return copied

    # -- credentials -----------------------------------------------------------------------

    async def authenticate(
        self, username: str, password: str, *, use: CredentialUse
    ) -> Authentication:
        """Check a user name and password for one use, rate-limited by that use's limiter and
        hashed in that use's slots; records nothing in the ledger.

        For a signature or a revocation, `username` is the person of the session that signs.
        """
        name = normalize_user_name(username)[: MAX_USER_NAME_LENGTH + 1]
        if not self.has_users():
            return Authentication(name, AuthFailure.NO_USERS, NO_USERS)
        limiter = self._limiters[use]
        # The lock is checked inside the hash slot, so a burst of parallel guesses cannot all
        # pass the check before the first of them is counted.
        async with self._hash_slots[use]:
            lock, wait_s = limiter.lockout(name, self._clock.monotonic_ns())
            if wait_s:
                text = _LOCKED_TEXT[(use, lock)].format(name=name, wait_s=wait_s)
                return Authentication(name, lock, text)
            stored = self._store.password_hash(name)
            # An unknown name costs the same hash as a known one, so timing reveals nothing.
            matches = len(password) <= MAX_PASSWORD_LENGTH and await self._verify(
                stored or await self._dummy(), password
            )
            if stored is None or not matches:
                limiter.failed(name, self._clock.monotonic_ns())
                self._failed_checks[use] += 1
                failure = AuthFailure.UNKNOWN_USER if stored is None else AuthFailure.WRONG_PASSWORD
                return Authentication(name, failure, WRONG_CREDENTIALS)
        limiter.succeeded(name)
        user = self._store.user(name)
        if user is None:
            return Authentication(name, AuthFailure.UNKNOWN_USER, WRONG_CREDENTIALS)
        if user.disabled:
            # Said plainly only after the right password: a guesser learns nothing from it.
            return Authentication(name, AuthFailure.DISABLED, f"user {name!r} is disabled")
        self._upgrade_hash(name, stored, password)
        return Authentication(name, AuthFailure.NONE, roles=user.roles)

    async def _verify(self, password_hash: str, password: str) -> bool:
        # Called holding a hash slot.
        hasher = self._store.hasher
        try:
            return bool(await asyncio.to_thread(hasher.verify, password_hash, password))
        except VerifyMismatchError:
            return False
        except (VerificationError, InvalidHashError) as err:
            log.error("a stored password hash cannot be checked: %s", err)
            return False

    async def _dummy(self) -> str:
        # Called holding a hash slot.
        if not self._dummy_hash:
            secret = secrets.token_hex(16)
            self._dummy_hash = await asyncio.to_thread(self._store.hasher.hash, secret)
        return self._dummy_hash

    def _upgrade_hash(self, username: str, stored: str, password: str) -> None:
        hasher = self._store.hasher
        try:
            if hasher.check_needs_rehash(stored) and _weaker_than(stored, hasher):
                self._store.replace_hash(username, stored, hasher.hash(password))
        except (InvalidHashError, sqlite3.Error) as err:
            log.warning("could not upgrade the hash of %r: %s", username, err)

    async def account_roles(self, username: str) -> frozenset[Role]:
        """The roles of an enabled account; empty for an unknown or disabled one."""
        return self.roles_of(normalize_user_name(username)) or frozenset()

    def roles_of(self, username: str) -> frozenset[Role] | None:
        """The roles of an enabled user; None for an unknown or disabled one."""
        user = self._store.user(username)
        if user is None or user.disabled:
            return None
        return user.roles

    # -- sessions --------------------------------------------------------------------------

    async def login(self, username: str, password: str, terminal: str) -> LoginResult:
        """Check the credentials and open a session; every outcome goes to the ledger."""
        terminal = terminal[:128]
        auth = await self.authenticate(username, password, use=CredentialUse.LOGIN)
        if not auth.ok:
            self._failed_logins += 1
            if auth.failure is AuthFailure.NO_USERS:
                log.warning("a login was tried but no users exist; %s", NO_USERS)
            await self._record_quietly(
                AuditEntryDraft(
                    action="identity.login_failed",
                    result=auth.failure.value,
                    person=auth.username[:MAX_USER_NAME_LENGTH],
                    parameters={"reason": auth.failure.value, "terminal": terminal},
                )
            )
            return LoginResult(ok=False, reason=auth.reason)
        now_ns = self._clock.wall_ns()
        token = self._store.create_session(auth.username, terminal, now_ns)
        try:
            await self._record(
                AuditEntryDraft(
                    action="identity.login",
                    result="ok",
                    person=auth.username,
                    parameters={
                        "terminal": terminal,
                        "roles": sorted(role.value for role in auth.roles),
                    },
                )
            )
        except Exception as err:
            # A login the ledger cannot hold does not happen.
            self._store.end_session(token)
            log.error("login of %r refused: the ledger did not take it (%s)", auth.username, err)
            return LoginResult(ok=False, reason=LEDGER_DOWN)
        self._logins += 1
        session = Session(auth.username, auth.roles, token, self._expiry(now_ns, now_ns))
        return LoginResult(ok=True, session=session)

    def _expiry(self, created_ns: int, last_seen_ns: int) -> int:
        return min(
            last_seen_ns + round(self._sessions.inactivity_s * 1e9),
            created_ns + round(self._sessions.absolute_s * 1e9),
        )

    async def check(self, token: str, touch: bool = True) -> Session | None:
        """The session behind a token, with the user's roles now.

        With `touch` the check counts as use and refreshes the inactivity expiry; without, it
        only reads, so a live stream on an open page does not keep an idle session alive.
        """
        if not token or len(token) > _TOKEN_MAX_LENGTH:
            return None
        row = self._store.find_session(token)
        if row is None:
            return None
        now_ns = self._clock.wall_ns()
        if row.disabled or now_ns >= self._expiry(row.created_at_ns, row.last_seen_ns):
            self._store.end_session(token)
            return None
        last_seen = row.last_seen_ns
        if touch and now_ns - last_seen >= _TOUCH_GRANULARITY_NS:
            self._store.touch_session(token, now_ns)
            last_seen = now_ns
        return Session(row.username, row.roles, token, self._expiry(row.created_at_ns, last_seen))

    async def logout(self, token: str) -> None:
        """End a session; idempotent, and recorded when there was one."""
        if not token or len(token) > _TOKEN_MAX_LENGTH:
            return
        username = self._store.end_session(token)
        if username:
            await self._record_quietly(
                AuditEntryDraft(action="identity.logout", result="ok", person=username)
            )

    def end_expired_sessions(self) -> int:
        """Delete sessions past either expiry (they are refused anyway; this keeps it small)."""
        now_ns = self._clock.wall_ns()
        return self._store.end_sessions_before(
            now_ns - round(self._sessions.absolute_s * 1e9),
            now_ns - round(self._sessions.inactivity_s * 1e9),
        )

    async def _record_quietly(self, draft: AuditEntryDraft) -> None:
        try:
            await self._record(draft)
        except Exception as err:
            log.error("the ledger did not take %s for %r: %s", draft.action, draft.person, err)
