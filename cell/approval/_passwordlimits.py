"""How many wrong passwords are tolerated, for each use a password is checked for.

A password is checked for one use (`CredentialUse`): a login, a signature or a revocation.
Failed logins are limited per source, the client a login came from (an OPC UA client
certificate at an address, an HTTP client address), never per user name and never for the whole
cell: anyone may try any name, so a limit on the name or on the cell would let a stranger lock
the MES or everyone out. A locked source keeps no other source from logging in, with any name.
Wrong passwords at signing and at revoking are limited per person (they need a session, so they
are no stranger's lever), each apart from logins and from the other. The limiters count on
monotonic time passed in by the caller; a source's refusals are logged once a minute with counts.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
from collections import OrderedDict, deque
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

_NS = 1_000_000_000
UNKNOWN_SOURCE = "unknown"
SOURCE_MAX_CHARS = 160


class AuthFailure(enum.Enum):
    """Why credentials were not accepted; for the ledger, never shown to a guesser."""

    NONE = "none"
    NO_USERS = "no_users"
    UNKNOWN_USER = "unknown_user"
    WRONG_PASSWORD = "wrong_password"
    DISABLED = "disabled"
    LOCKED = "locked"  # a login source, or a person for signing, after its own failures


class CredentialUse(enum.Enum):
    """What a password is checked for. Each use has its own failure limits and hash slots, so
    failures or a queue at the login page never hold up a signature or a revocation."""

    LOGIN = "login"  # console and OPC UA logins: anyone can try any name
    SIGNATURE = "signature"  # approve or reject, by the person of a session
    REVOCATION = "revocation"  # ending a cycle lease early, by the person of a session


@dataclass(frozen=True, slots=True)
class LoginLimits:
    """How failed logins are limited per source: `max_failures` within `window_s` lock the
    source for `first_lock_s`, each lock in a row twice as long up to `max_lock_s`; each failure
    short of that is answered only after `first_delay_s`, doubling up to `max_delay_s` (a
    guesser's sequence slows down; a right password right after a typo is not refused). There
    is no lock per name and none for the whole cell."""

    max_failures: int = 5
    window_s: float = 300.0
    first_lock_s: float = 30.0
    max_lock_s: float = 900.0
    first_delay_s: float = 0.25
    max_delay_s: float = 1.0  # well below the MES gateway's 3 s bound on a login
    # Sources remembered at once; beyond this the least recently seen is forgotten, so a spray
    # of sources cannot grow memory without bound.
    tracked_sources: int = 4096
    # A source's refusals are logged at most once in this long, with counts; at most
    # `reported_sources` sources are named in that time, the rest are summed in one line.
    report_every_s: float = 60.0
    reported_sources: int = 20

    def __post_init__(self) -> None:
        numbers = (self.max_failures, self.window_s, self.first_lock_s, self.max_lock_s)
        sizes = (self.tracked_sources, self.report_every_s, self.reported_sources)
        delays = (self.first_delay_s, self.max_delay_s)
        if min(numbers + sizes) <= 0 or min(delays) < 0:
            raise ValueError(f"login limits need positive numbers, got {self}")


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


# What a person is told when a limit refuses them. A login is refused for where it came from,
# whatever the name; a signing name is a session's own person. None of these reveals an account.
LOCKED_TEXT: Mapping[tuple[CredentialUse, AuthFailure], str] = {
    (CredentialUse.LOGIN, AuthFailure.LOCKED): (
        "too many failed logins from this client; try again in {wait_s} s"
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

    def __init__(self, limits: SignatureLimits, attempts: str) -> None:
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


def login_source(source: str) -> str:
    """The key a login is counted under: the source as the relaying service named it
    (`opcua:<thumbprint>@<address>`, `http:<address>`), cut to a bounded length."""
    source = source.strip()[:SOURCE_MAX_CHARS]
    return source or UNKNOWN_SOURCE


@dataclass
class _SourceFailures:
    failures: deque[tuple[int, str]] = field(default_factory=deque)  # (when, name tried)
    locked_until_ns: int = 0
    locks: int = 0  # locks in a row; forgotten after a quiet `max_lock_s`
    last_failure_ns: int = 0
    # Refusals not logged yet, and when this source was last logged.
    wrong: int = 0
    held_back: int = 0  # refused while locked, without a password check
    reported_ns: int | None = None


@dataclass(frozen=True, slots=True)
class LoginLimiterStatistics:
    """How many sources are remembered, and how many are locked right now."""

    sources: int
    locked: int


class LoginLimiter:
    """Counts failed logins per source (never per name, never overall) on monotonic time: a
    short growing delay for each failure, a doubling lock after `max_failures`, bounded memory,
    and a log line per source at most once per `report_every_s` with its counts."""

    def __init__(self, limits: LoginLimits) -> None:
        self._limits = limits
        self._sources: OrderedDict[str, _SourceFailures] = OrderedDict()
        self._window_ns = round(limits.window_s * _NS)
        self._report_ns = round(limits.report_every_s * _NS)
        self._pending: set[str] = set()  # sources with refusals not logged yet
        self._lines_since_ns: int | None = None
        self._lines = 0
        self._unnamed_sources = 0
        self._unnamed_refusals = 0

    def lockout(self, source: str, now_ns: int) -> tuple[AuthFailure, int]:
        """(LOCKED, seconds to wait) while `source` is locked; (NONE, 0) when it may try now."""
        entry = self._sources.get(source)
        locked_s = 0 if entry is None else _seconds_until(entry.locked_until_ns, now_ns)
        return (AuthFailure.LOCKED, locked_s) if locked_s else (AuthFailure.NONE, 0)

    def failed(self, source: str, name: str, now_ns: int) -> float:
        """Count a wrong name or password from `source`, locking it at the limit; the seconds
        to hold this failure's answer back (0 when it locked the source)."""
        limits = self._limits
        entry = self._entry(source, now_ns)
        _trim_pairs(entry.failures, now_ns - self._window_ns)
        entry.failures.append((now_ns, name))
        entry.last_failure_ns = now_ns
        entry.wrong += 1
        if len(entry.failures) >= limits.max_failures:
            entry.locks += 1
            lock_s = min(limits.first_lock_s * 2 ** (entry.locks - 1), limits.max_lock_s)
            entry.locked_until_ns = now_ns + round(lock_s * _NS)
            entry.failures.clear()
            delay_s = 0.0
        else:
            delay_s = min(limits.first_delay_s * 2 ** (len(entry.failures) - 1), limits.max_delay_s)
        self._noted(source, entry, now_ns)
        return delay_s

    def held_back(self, source: str, now_ns: int) -> None:
        """Count a login refused because `source` was locked (no password checked)."""
        entry = self._entry(source, now_ns)
        entry.held_back += 1
        self._noted(source, entry, now_ns)

    def succeeded(self, source: str, name: str) -> None:
        """A right password for `name`: that name's failures from `source` are forgotten. The
        source's other failures and its lock history stay, so logging in to an account of one's
        own does not buy more guesses at another."""
        entry = self._sources.get(source)
        if entry is not None:
            kept = [(at, tried) for at, tried in entry.failures if tried != name]
            entry.failures = deque(kept)

    def report_due(self, now_ns: int) -> None:
        """Log the counts of sources whose minute has passed since their last line (called
        periodically, so the last refusals of a burst are logged too)."""
        for source in list(self._pending):
            entry = self._sources.get(source)
            if entry is None:
                self._pending.discard(source)
            elif entry.reported_ns is None or now_ns - entry.reported_ns >= self._report_ns:
                self._report(source, entry, now_ns)
        self._report_unnamed(now_ns)

    def statistics(self, now_ns: int) -> LoginLimiterStatistics:
        """For diagnostics."""
        locked = sum(1 for entry in self._sources.values() if entry.locked_until_ns > now_ns)
        return LoginLimiterStatistics(sources=len(self._sources), locked=locked)

    def _entry(self, source: str, now_ns: int) -> _SourceFailures:
        entry = self._sources.get(source)
        if entry is None:
            entry = self._sources[source] = _SourceFailures()
            while len(self._sources) > self._limits.tracked_sources:
                self._forget(*self._sources.popitem(last=False))
        else:
            self._sources.move_to_end(source)  # least recently seen first
            quiet_ns = round(self._limits.max_lock_s * _NS)
            if (
                entry.locked_until_ns + quiet_ns <= now_ns
                and entry.last_failure_ns + max(quiet_ns, self._window_ns) <= now_ns
            ):
                entry.locks = 0  # quiet for long enough: the next lock is a first one again
        return entry

    def _forget(self, source: str, entry: _SourceFailures) -> None:
        # The counts of a source forgotten for room are still logged, summed with others.
        self._pending.discard(source)
        if entry.wrong + entry.held_back:
            self._unnamed_sources += 1
            self._unnamed_refusals += entry.wrong + entry.held_back

    def _noted(self, source: str, entry: _SourceFailures, now_ns: int) -> None:
        if entry.reported_ns is None or now_ns - entry.reported_ns >= self._report_ns:
            self._report(source, entry, now_ns)
        else:
            self._pending.add(source)

    def _report(self, source: str, entry: _SourceFailures, now_ns: int) -> None:
        self._pending.discard(source)
        refused = entry.wrong + entry.held_back
        if not refused:
            return
        period_s = (
            self._limits.report_every_s
            if entry.reported_ns is None
            else (now_ns - entry.reported_ns) / _NS
        )
        wrong, held_back = entry.wrong, entry.held_back
        entry.wrong = entry.held_back = 0
        entry.reported_ns = now_ns
        if self._lines_since_ns is None or now_ns - self._lines_since_ns >= self._report_ns:
            self._report_unnamed(now_ns)
            self._lines_since_ns, self._lines = now_ns, 0
        if self._lines >= self._limits.reported_sources:
            self._unnamed_sources += 1
            self._unnamed_refusals += refused
            return
        self._lines += 1
        locked_s = _seconds_until(entry.locked_until_ns, now_ns)
        log.warning(
            "source %s refused %d login%s in the last %.0f s (%d wrong, %d while locked; %s)",
            source,
            refused,
            "" if refused == 1 else "s",
            period_s,
            wrong,
            held_back,
            f"locked {locked_s} s, lock {entry.locks} in a row" if locked_s else "not locked",
        )

    def _report_unnamed(self, now_ns: int) -> None:
        if not self._unnamed_sources:
            return
        if self._lines_since_ns is not None and now_ns - self._lines_since_ns < self._report_ns:
            return
        log.warning(
            "%d more sources refused %d logins in the last %.0f s (not named one by one: at "
            "most %d sources are named per %.0f s)",
            self._unnamed_sources,
            self._unnamed_refusals,
            self._limits.report_every_s,
            self._limits.reported_sources,
            self._limits.report_every_s,
        )
        self._unnamed_sources = self._unnamed_refusals = 0


class SourceTurns:
    """One password check at a time per login source: a burst from one source waits on its own
    turn instead of filling the shared hash slots, so it never queues ahead of other sources."""

    def __init__(self) -> None:
        self._turns: dict[str, tuple[asyncio.Lock, int]] = {}

    @contextlib.asynccontextmanager
    async def turn(self, source: str) -> AsyncIterator[None]:
        """Hold `source`'s turn; the entry goes once nobody holds or waits for it."""
        lock, users = self._turns.get(source, (asyncio.Lock(), 0))
        self._turns[source] = (lock, users + 1)
        try:
            async with lock:
                yield
        finally:
            lock, users = self._turns[source]
            if users <= 1:
                del self._turns[source]
            else:
                self._turns[source] = (lock, users - 1)

    def __len__(self) -> int:
        return len(self._turns)


def _trim_pairs(times: deque[tuple[int, str]], before_ns: int) -> None:
    while times and times[0][0] < before_ns:
        times.popleft()


def _trim(times: deque[int], before_ns: int) -> None:
    while times and times[0] < before_ns:
        times.popleft()
