"""Failed logins per client address, so one address cannot guess passwords at network speed."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from cell._clock import Clock

_NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class LoginLimit:
    """At most `attempts` failed logins per address in any `window_s`."""

    attempts: int = 10
    window_s: float = 60.0
    # Addresses remembered at once; beyond this the oldest are forgotten, so a flood of
    # spoofed sources cannot grow memory without bound.
    max_addresses: int = 4096

    def __post_init__(self) -> None:
        if self.attempts < 1 or self.window_s <= 0 or self.max_addresses < 1:
            raise ValueError(f"a login limit needs positive numbers, got {self}")


@dataclass(frozen=True, slots=True)
class LimiterStatistics:
    """How many addresses are being watched and how many are blocked right now."""

    addresses: int
    blocked: int


class LoginLimiter:
    """Counts failed logins per client address in a sliding window on the injected clock."""

    def __init__(self, limit: LoginLimit, clock: Clock) -> None:
        self._limit = limit
        self._clock = clock
        self._failures: dict[str, deque[int]] = {}

    def retry_after_s(self, address: str) -> int:
        """0 when `address` may try to log in now, else the whole seconds until it may."""
        now = self._clock.monotonic_ns()
        failures = self._recent(address, now)
        if len(failures) < self._limit.attempts:
            return 0
        oldest_counted = failures[-self._limit.attempts]
        free_at = oldest_counted + int(self._limit.window_s * _NS)
        return max(1, math.ceil((free_at - now) / _NS))

    def failed(self, address: str) -> bool:
        """Count one failed login from `address`; True when this one blocks the address."""
        now = self._clock.monotonic_ns()
        failures = self._recent(address, now)
        failures.append(now)
        # Only the newest `attempts` failures can ever matter.
        while len(failures) > self._limit.attempts:
            failures.popleft()
        self._failures[address] = failures
        while len(self._failures) > self._limit.max_addresses:
            del self._failures[next(iter(self._failures))]
        return len(failures) == self._limit.attempts

    def statistics(self) -> LimiterStatistics:
        """For diagnostics."""
        blocked = sum(1 for address in list(self._failures) if self.retry_after_s(address))
        return LimiterStatistics(addresses=len(self._failures), blocked=blocked)

    def _recent(self, address: str, now: int) -> deque[int]:
        failures = self._failures.pop(address, deque())
        cutoff = now - int(self._limit.window_s * _NS)
        while failures and failures[0] <= cutoff:
            failures.popleft()
        if failures:
            # Re-inserted last, so iteration order is least recently seen first.
            self._failures[address] = failures
        return failures
