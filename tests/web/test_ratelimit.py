"""The failed-login limiter: a sliding window per address, on the injected clock, bounded."""

from __future__ import annotations

import pytest

from cell._clock import FakeClock
from web._ratelimit import LoginLimit, LoginLimiter


async def test_the_window_slides() -> None:
    clock = FakeClock()
    limiter = LoginLimiter(LoginLimit(attempts=3, window_s=60), clock)

    assert not limiter.failed("10.0.0.1")
    await clock.advance(20)
    assert not limiter.failed("10.0.0.1")
    assert limiter.failed("10.0.0.1")  # the third blocks
    assert limiter.retry_after_s("10.0.0.1") == 40  # when the first one leaves the window
    assert limiter.retry_after_s("10.0.0.2") == 0

    # The first failure leaves the window after 60 s: one more try, not a fresh ten.
    await clock.advance(40)
    assert limiter.retry_after_s("10.0.0.1") == 0
    assert limiter.failed("10.0.0.1")
    assert limiter.retry_after_s("10.0.0.1") == 20
    assert limiter.statistics().blocked == 1


def test_memory_is_bounded() -> None:
    limiter = LoginLimiter(LoginLimit(attempts=2, max_addresses=100), FakeClock())

    for n in range(1000):
        limiter.failed(f"10.0.{n // 256}.{n % 256}")

    assert limiter.statistics().addresses == 100


def test_a_limit_needs_positive_numbers() -> None:
    with pytest.raises(ValueError):
        LoginLimit(attempts=0)
