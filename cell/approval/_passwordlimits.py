"""How many wrong passwords are tolerated, for each use a password is checked for.

A password is checked for one use (`CredentialUse`): a login, a signature or a revocation.
Failed logins are limited per user name and for the whole cell; wrong passwords at signing and
at revoking are limited per person, each apart from logins and from the other, with no overall
lock. The limiters count on monotonic time, and a name is locked whether it exists or not.
"""

from __future__ import annotations

import enum
import logging
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field

log = logging.getLogger(__name__)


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


# What a person is told when a limit refuses them; a name is locked whether it exists or not,
# so none of these reveals an account.
LOCKED_TEXT: Mapping[tuple[CredentialUse, AuthFailure], str] = {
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
