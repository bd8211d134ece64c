"""The failed-login limiter on its own, on an injected clock: per source, never per name or for
the whole cell; a short growing delay, a doubling lock, bounded memory, a log line a minute."""

from __future__ import annotations

import asyncio
import logging

import pytest

from cell import FakeClock
from cell.approval import AuthFailure, LoginLimiter, LoginLimits
from cell.approval._passwordlimits import SourceTurns, login_source

S = 1_000_000_000
GUESSER = "opcua:0123456789abcdef@10.0.0.66"
MES = "opcua:fedcba9876543210@10.0.0.66"  # the real MES: same address, its own certificate
NO_DELAY = LoginLimits(first_delay_s=0.0)


def _refusals(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]


def test_a_locked_source_does_not_lock_the_name_for_another_source() -> None:
    clock = FakeClock()
    limiter = LoginLimiter(NO_DELAY)
    for _ in range(5):
        assert limiter.lockout(GUESSER, clock.monotonic_ns()) == (AuthFailure.NONE, 0)
        limiter.failed(GUESSER, "mes", clock.monotonic_ns())
    assert limiter.lockout(GUESSER, clock.monotonic_ns()) == (AuthFailure.LOCKED, 30)
    assert limiter.lockout(MES, clock.monotonic_ns()) == (AuthFailure.NONE, 0)
    assert limiter.statistics(clock.monotonic_ns()).locked == 1


async def test_each_lock_in_a_row_lasts_twice_as_long_up_to_15_minutes() -> None:
    clock = FakeClock()
    limiter = LoginLimiter(NO_DELAY)
    locks = []
    for _ in range(7):
        for _ in range(5):
            limiter.failed(GUESSER, "mes", clock.monotonic_ns())
        failure, wait_s = limiter.lockout(GUESSER, clock.monotonic_ns())
        assert failure is AuthFailure.LOCKED
        locks.append(wait_s)
        await clock.advance(wait_s)
    assert locks == [30, 60, 120, 240, 480, 900, 900]
    assert limiter.lockout(GUESSER, clock.monotonic_ns()) == (AuthFailure.NONE, 0)


async def test_a_source_quiet_for_15_minutes_starts_over_with_a_short_lock() -> None:
    clock = FakeClock()
    limiter = LoginLimiter(NO_DELAY)
    for _ in range(2):
        for _ in range(5):
            limiter.failed(GUESSER, "mes", clock.monotonic_ns())
        await clock.advance(limiter.lockout(GUESSER, clock.monotonic_ns())[1])
    await clock.advance(900)
    for _ in range(5):
        limiter.failed(GUESSER, "mes", clock.monotonic_ns())
    assert limiter.lockout(GUESSER, clock.monotonic_ns()) == (AuthFailure.LOCKED, 30)


async def test_failures_leave_the_window_after_five_minutes() -> None:
    clock = FakeClock()
    limiter = LoginLimiter(NO_DELAY)
    for _ in range(4):
        limiter.failed(GUESSER, "mes", clock.monotonic_ns())
    await clock.advance(301)
    limiter.failed(GUESSER, "mes", clock.monotonic_ns())
    assert limiter.lockout(GUESSER, clock.monotonic_ns()) == (AuthFailure.NONE, 0)


def test_each_failure_is_answered_a_little_later_until_the_lock() -> None:
    limiter = LoginLimiter(LoginLimits(first_delay_s=0.5, max_delay_s=1.5))
    delays = [limiter.failed(GUESSER, "mes", 0) for _ in range(5)]
    assert delays == [0.5, 1.0, 1.5, 1.5, 0.0], "the locking failure is answered at once"
    assert limiter.lockout(GUESSER, 0)[0] is AuthFailure.LOCKED


def test_logging_in_to_ones_own_account_buys_no_more_guesses_at_another() -> None:
    limiter = LoginLimiter(NO_DELAY)
    for _ in range(4):
        limiter.failed(GUESSER, "mes", 0)
    limiter.succeeded(GUESSER, "viewer")
    limiter.failed(GUESSER, "mes", 0)
    assert limiter.lockout(GUESSER, 0)[0] is AuthFailure.LOCKED
    # The account's own failures are forgotten at its right password.
    for _ in range(4):
        limiter.failed(MES, "mes", 0)
    limiter.succeeded(MES, "mes")
    limiter.failed(MES, "mes", 0)
    assert limiter.lockout(MES, 0) == (AuthFailure.NONE, 0)


def test_memory_is_bounded_under_a_spray_of_sources() -> None:
    limiter = LoginLimiter(LoginLimits(first_delay_s=0.0, tracked_sources=100))
    for n in range(10_000):
        limiter.failed(f"http:10.{n // 65536}.{n // 256 % 256}.{n % 256}", "mes", 0)
    assert limiter.statistics(0).sources == 100
    # The most recent are the ones kept, and nothing of the spray touches another source.
    assert limiter.lockout(MES, 0) == (AuthFailure.NONE, 0)


async def test_refusals_are_logged_once_a_minute_per_source_with_counts(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="cell.approval._passwordlimits")
    clock = FakeClock()
    limiter = LoginLimiter(LoginLimits(first_delay_s=0.0, first_lock_s=120.0))

    def attempt(source: str) -> None:
        if limiter.lockout(source, clock.monotonic_ns())[1]:
            limiter.held_back(source, clock.monotonic_ns())
        else:
            limiter.failed(source, "mes", clock.monotonic_ns())

    attempt(GUESSER)  # the first refusal of a quiet source is logged at once
    assert _refusals(caplog) == [
        f"source {GUESSER} refused 1 login in the last 60 s (1 wrong, 0 while locked; not locked)"
    ]
    for _ in range(36):
        attempt(GUESSER)
        await clock.advance(0.5)
    attempt(MES)
    assert len(_refusals(caplog)) == 2, "one line for the other source, none per attempt"
    await clock.advance(60 - 18)
    limiter.report_due(clock.monotonic_ns())
    assert _refusals(caplog)[2] == (
        f"source {GUESSER} refused 36 logins in the last 60 s "
        "(4 wrong, 32 while locked; locked 62 s, lock 1 in a row)"
    )
    limiter.report_due(clock.monotonic_ns())
    await clock.advance(120)
    limiter.report_due(clock.monotonic_ns())
    assert len(_refusals(caplog)) == 3, "nothing new, nothing logged"


async def test_at_most_20_sources_are_named_a_minute_and_the_rest_are_summed(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="cell.approval._passwordlimits")
    clock = FakeClock()
    limiter = LoginLimiter(NO_DELAY)
    for n in range(500):
        limiter.failed(f"http:10.0.{n // 256}.{n % 256}", "mes", clock.monotonic_ns())
    assert len(_refusals(caplog)) == 20
    await clock.advance(60)
    limiter.report_due(clock.monotonic_ns())
    assert _refusals(caplog)[-1] == (
        "480 more sources refused 480 logins in the last 60 s "
        "(not named one by one: at most 20 sources are named per 60 s)"
    )


def test_a_source_is_a_bounded_text() -> None:
    assert login_source("  http:10.0.0.1 ") == "http:10.0.0.1"
    assert login_source("") == "unknown"
    assert len(login_source("opcua:" + "x" * 100_000)) == 160


def test_limits_need_positive_numbers() -> None:
    with pytest.raises(ValueError):
        LoginLimits(max_failures=0)
    with pytest.raises(ValueError):
        LoginLimits(tracked_sources=0)
    with pytest.raises(ValueError):
        LoginLimits(first_delay_s=-1)


async def test_turns_let_one_check_at_a_time_per_source_and_are_forgotten() -> None:
    turns = SourceTurns()
    order: list[str] = []
    gate = asyncio.Event()

    async def check(source: str, name: str) -> None:
        async with turns.turn(source):
            order.append(name)
            if name == "first":
                await gate.wait()

    guesses = [asyncio.ensure_future(check(GUESSER, name)) for name in ("first", "second")]
    await asyncio.sleep(0)
    await asyncio.wait_for(check(MES, "mes"), 1)  # another source does not wait
    assert order == ["first", "mes"]
    gate.set()
    await asyncio.gather(*guesses)
    assert order == ["first", "mes", "second"]
    assert len(turns) == 0
