"""The identity service: logins, sessions, and password checks for signatures and revocations.

A password is checked for one use (`CredentialUse`) at a time, each with its own limiter (in
`_passwordlimits`) and hash slots of its own: a flood at the login page can neither lock nor
delay a signer or a supervisor revoking a lease. Failed logins are limited per source (where the
relaying service says the login came from), never per name: a flood from one client locks that
client, not the account for anyone else. An unknown name costs the same hash as a known one, and
a login never replaces a stronger hash with a weaker one. Every login, failed login and logout
goes to the ledger. The users and sessions themselves live in the identity store
(`_identitystore`).
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import sqlite3
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from argon2 import PasswordHasher, extract_parameters
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

from cell._approvaltypes import LoginResult, Role, Session
from cell._clock import Clock
from cell._types import AuditEntryDraft
from cell.approval._accounts import MAX_PASSWORD_LENGTH, MAX_USER_NAME_LENGTH, normalize_user_name
from cell.approval._certsessions import CERTIFICATE_ROLES, CertificateSessionBook
from cell.approval._identitystore import IdentityStore
from cell.approval._passwordlimits import (
    LOCKED_TEXT,
    AuthFailure,
    CredentialUse,
    LoginLimiter,
    LoginLimits,
    NameLimiter,
    SignatureLimits,
    SourceTurns,
    login_source,
)

log = logging.getLogger(__name__)

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]

WRONG_CREDENTIALS = "wrong user name or password"
NO_USERS = "no users exist yet: create an admin with `cell user add --role admin NAME`"
LEDGER_DOWN = "the audit ledger cannot record this right now; nothing was done, try again"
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


@dataclass(frozen=True, slots=True)
class Authentication:
    """The verdict on a user name and password: who, with which roles, or why not."""

    username: str
    failure: AuthFailure
    reason: str = ""  # what the person is told
    roles: frozenset[Role] = frozenset()
    retry_after_s: int = 0  # set when a limit refused the attempt before any password check

    @property
    def ok(self) -> bool:
        """True when the password was right for an enabled user."""
        return self.failure is AuthFailure.NONE


@dataclass(frozen=True, slots=True)
class SessionPolicy:
    """How long a session lives: idle time, refreshed by each touching check, and a hard limit."""

    inactivity_s: float = 15 * 60.0
    absolute_s: float = 12 * 3600.0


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
        # Anyone can send logins for any name, so they are counted per source, never per name;
        # signatures and revocations come from a person already logged in and are counted per
        # person. The counts are apart, so a stranger at the login page can lock neither a
        # signer nor a supervisor about to revoke a lease.
        signing = signature_limits or SignatureLimits()
        self._logins_limiter = LoginLimiter(limits or LoginLimits())
        self._turns = SourceTurns()
        self._limiters: dict[CredentialUse, NameLimiter] = {
            CredentialUse.SIGNATURE: NameLimiter(signing, "wrong passwords at signing"),
            CredentialUse.REVOCATION: NameLimiter(signing, "wrong passwords at revoking"),
        }
        self._sessions = sessions or SessionPolicy()
        self._certificates = CertificateSessionBook(
            clock, self._sessions.inactivity_s, self._sessions.absolute_s
        )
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
        sources = self._logins_limiter.statistics(self._clock.monotonic_ns())
        return {
            "login_sources": sources.sources,
            "login_sources_locked": sources.locked,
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
        self, username: str, password: str, *, use: CredentialUse, source: str = ""
    ) -> Authentication:
        """Check a user name and password for one use, rate-limited by that use's limiter and
        hashed in that use's slots; records nothing in the ledger.

        A login is limited per `source`, where the relaying service says it came from; for a
        signature or a revocation, `username` is the person of the session that signs.
        """
        name = normalize_user_name(username)[: MAX_USER_NAME_LENGTH + 1]
        if not self.has_users():
            return Authentication(name, AuthFailure.NO_USERS, NO_USERS)
        if use is CredentialUse.LOGIN:
            return await self._authenticate_login(name, password, login_source(source))
        limiter = self._limiters[use]
        # The lock is checked inside the hash slot, so a burst of parallel guesses cannot all
        # pass the check before the first of them is counted.
        async with self._hash_slots[use]:
            lock, wait_s = limiter.lockout(name, self._clock.monotonic_ns())
            if wait_s:
                text = LOCKED_TEXT[(use, lock)].format(name=name, wait_s=wait_s)
                return Authentication(name, lock, text, retry_after_s=wait_s)
            stored = self._store.password_hash(name)
            failure = await self._mismatch(name, stored, password, use)
            if failure is not None:
                limiter.failed(name, self._clock.monotonic_ns())
                return Authentication(name, failure, WRONG_CREDENTIALS)
        limiter.succeeded(name)
        return self._verdict_for(name, stored, password)

    async def _authenticate_login(self, name: str, password: str, source: str) -> Authentication:
        limiter = self._logins_limiter
        # A source that is locked is refused before it waits for anything; one that is not
        # waits for its own turn (one check at a time per source), and the lock is checked
        # again then, so a burst of parallel guesses is counted like a sequence.
        held_back = self._held_back(name, source)
        if held_back is not None:
            return held_back
        delay_s = 0.0
        async with self._turns.turn(source):
            held_back = self._held_back(name, source)
            if held_back is not None:
                return held_back
            async with self._hash_slots[CredentialUse.LOGIN]:
                stored = self._store.password_hash(name)
                failure = await self._mismatch(name, stored, password, CredentialUse.LOGIN)
            if failure is None:
                limiter.succeeded(source, name)
            else:
                delay_s = limiter.failed(source, name, self._clock.monotonic_ns())
        if failure is not None:
            # Answered a moment later, growing with each failure; the turn is free meanwhile,
            # so the next try (a right password after a typo) is not refused for it.
            if delay_s:
                await self._clock.sleep(delay_s)
            return Authentication(name, failure, WRONG_CREDENTIALS)
        return self._verdict_for(name, stored, password)

    def _held_back(self, name: str, source: str) -> Authentication | None:
        now_ns = self._clock.monotonic_ns()
        lock, wait_s = self._logins_limiter.lockout(source, now_ns)
        if not wait_s:
            return None
        self._logins_limiter.held_back(source, now_ns)
        text = LOCKED_TEXT[(CredentialUse.LOGIN, lock)].format(wait_s=wait_s)
        return Authentication(name, lock, text, retry_after_s=wait_s)

    async def _mismatch(
        self, name: str, stored: str | None, password: str, use: CredentialUse
    ) -> AuthFailure | None:
        # Called holding a hash slot. An unknown name costs the same hash as a known one, so
        # timing reveals nothing.
        matches = len(password) <= MAX_PASSWORD_LENGTH and await self._verify(
            stored or await self._dummy(), password
        )
        if stored is not None and matches:
            return None
        self._failed_checks[use] += 1
        return AuthFailure.UNKNOWN_USER if stored is None else AuthFailure.WRONG_PASSWORD

    def _verdict_for(self, name: str, stored: str | None, password: str) -> Authentication:
        # After a right password: the account as it stands now.
        user = self._store.user(name)
        if user is None or stored is None:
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

    def requester_roles(self, username: str) -> frozenset[Role] | None:
        """The roles a requester holds now: an enabled account's, or a certificate user's as
        the OPC UA gateway last vouched for it; None for anyone else."""
        roles = self.roles_of(username)
        if roles is not None or self._store.user(username) is not None:
            return roles
        role = self._certificates.vouched_role(username)
        return frozenset({role}) if role is not None else None

    async def open_certificate_session(
        self, name: str, role: Role, thumbprint: str, terminal: str
    ) -> LoginResult:
        """A session for an X.509 user the OPC UA gateway verified; refused for a name of an
        account, a role beyond mes or viewer, or a ledger that cannot record it."""
        username = normalize_user_name(name)[:MAX_USER_NAME_LENGTH]
        terminal = terminal[:128]
        parameters: dict[str, object] = {
            "thumbprint": thumbprint[:64],
            "terminal": terminal,
            "role": role.value,
        }
        refusal = ""
        if not username or len(name.strip()) > MAX_USER_NAME_LENGTH:
            refusal = "a certificate user needs a name of 1 to 64 characters"
        elif role not in CERTIFICATE_ROLES:
            refusal = f"a certificate user may be mes or viewer, not {role.value}"
        elif self._store.user(username) is not None:
            refusal = (
                f"{username!r} is an account of the identity store; a certificate cannot act "
                "as an account"
            )
        if refusal:
            await self._record_quietly(
                AuditEntryDraft(
                    action="identity.certificate_session_refused",
                    result="refused",
                    person=username,
                    parameters=parameters | {"reason": refusal},
                )
            )
            return LoginResult(ok=False, reason=refusal)
        session = self._certificates.open(username, role, thumbprint[:64], terminal)
        try:
            await self._record(
                AuditEntryDraft(
                    action="identity.certificate_session",
                    result="ok",
                    person=username,
                    parameters=parameters,
                )
            )
        except Exception as err:
            self._certificates.end(session.token)
            log.error("certificate session of %r refused: the ledger did not take it", username)
            log.debug("ledger error: %s", err)
            return LoginResult(ok=False, reason=LEDGER_DOWN)
        return LoginResult(ok=True, session=session)

    # -- sessions --------------------------------------------------------------------------

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Check the credentials and open a session; every outcome goes to the ledger.

        `source` is where the login came from, as the relaying service saw it (its failures
        are counted per source); without one, the terminal stands for it.
        """
        terminal = terminal[:128]
        source = login_source(source or terminal)
        auth = await self.authenticate(username, password, use=CredentialUse.LOGIN, source=source)
        if not auth.ok:
            self._failed_logins += 1
            if auth.failure is AuthFailure.NO_USERS:
                log.warning("a login was tried but no users exist; %s", NO_USERS)
            await self._record_quietly(
                AuditEntryDraft(
                    action="identity.login_failed",
                    result=auth.failure.value,
                    person=auth.username[:MAX_USER_NAME_LENGTH],
                    parameters={
                        "reason": auth.failure.value,
                        "terminal": terminal,
                        "source": source,
                    },
                )
            )
            return LoginResult(ok=False, reason=auth.reason, retry_after_s=auth.retry_after_s)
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
                        "source": source,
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
        certificate = self._certificates.find(token, touch)
        if certificate is not None:
            return certificate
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
        username = self._certificates.end(token) or self._store.end_session(token)
        if username:
            await self._record_quietly(
                AuditEntryDraft(action="identity.logout", result="ok", person=username)
            )

    def report_refused_logins(self) -> None:
        """Log the counts of login sources whose minute since their last line has passed (the
        housekeeping calls it, so the tail of a burst is logged once the burst stops)."""
        self._logins_limiter.report_due(self._clock.monotonic_ns())

    def end_expired_sessions(self) -> int:
        """Delete sessions past either expiry (they are refused anyway; this keeps it small)."""
        now_ns = self._clock.wall_ns()
        self._certificates.end_expired()
        return self._store.end_sessions_before(
            now_ns - round(self._sessions.absolute_s * 1e9),
            now_ns - round(self._sessions.inactivity_s * 1e9),
        )

    async def _record_quietly(self, draft: AuditEntryDraft) -> None:
        try:
            await self._record(draft)
        except Exception as err:
            log.error("the ledger did not take %s for %r: %s", draft.action, draft.person, err)
