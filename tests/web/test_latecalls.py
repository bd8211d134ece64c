"""Calls a person's answer stops waiting for: bounded on the console's clock, not withdrawn when
the bound passes, given up after a while, all ended when the console stops."""

from __future__ import annotations

import asyncio
import logging

import pytest

from cell import ServiceUnavailable
from cell._clock import FakeClock
from web._latecalls import LateCalls


async def _answered_after(gate: asyncio.Event, value: str) -> str:
    await gate.wait()
    return value


async def _timed_out(
    clock: FakeClock, calls: LateCalls, what: str, call: asyncio.Future[str], wait_s: float
) -> None:
    """Start a call, let its bound pass on the clock, see it time out; it goes on."""
    waiting = asyncio.ensure_future(calls.answer_within(what, call, wait_s))
    await _settle()
    await clock.advance(wait_s)
    with pytest.raises(TimeoutError):
        await waiting
    await _settle()


async def _settle() -> None:
    # Let the loop run the tasks in play (a call starts, a timer is set); no time passes.
    for _ in range(10):
        await asyncio.sleep(0)


async def test_an_answer_in_time_is_returned_and_nothing_is_left_over() -> None:
    calls = LateCalls(FakeClock())

    async def now() -> str:
        return "done"

    assert await calls.answer_within("quick", now(), 1.0) == "done"
    assert calls.pending == 0


async def test_a_failure_in_time_is_raised_to_the_caller() -> None:
    calls = LateCalls(FakeClock())

    async def down() -> str:
        raise ServiceUnavailable("gone")

    with pytest.raises(ServiceUnavailable):
        await calls.answer_within("down", down(), 1.0)
    assert calls.pending == 0


async def test_a_call_past_its_bound_times_out_then_goes_on_until_it_answers(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    calls = LateCalls(clock, late_s=30.0)
    gate = asyncio.Event()
    waiting = asyncio.ensure_future(calls.answer_within("slow", _answered_after(gate, "ok"), 1.0))
    await _settle()

    await clock.advance(0.999)
    assert not waiting.done()
    await clock.advance(0.001)
    assert waiting.done()
    with pytest.raises(TimeoutError, match="slow: no answer within 1 s"):
        await waiting
    assert calls.pending == 1

    with caplog.at_level(logging.INFO, logger="web._latecalls"):
        gate.set()
        await _settle()
    assert calls.pending == 0
    assert "slow: answered late: ok" in caplog.text


async def test_a_late_call_is_given_up_after_late_s(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    calls = LateCalls(clock, late_s=30.0)
    never = asyncio.Event()
    call = asyncio.ensure_future(_answered_after(never, "never"))
    await _timed_out(clock, calls, "stuck", call, 1.0)

    with caplog.at_level(logging.WARNING, logger="web._latecalls"):
        await clock.advance(29.9)
        assert calls.pending == 1 and not call.done()
        await clock.advance(0.1)
    assert call.cancelled()
    assert calls.pending == 0
    assert "stuck: given up after 30 s without an answer" in caplog.text


async def test_closing_cancels_what_is_still_going_on_and_may_be_done_twice() -> None:
    clock = FakeClock()
    calls = LateCalls(clock)
    never = asyncio.Event()
    call = asyncio.ensure_future(_answered_after(never, "never"))
    await _timed_out(clock, calls, "stuck", call, 0.5)
    assert calls.pending == 1

    await calls.aclose()
    await calls.aclose()

    assert call.cancelled()
    assert calls.pending == 0
    # Once closed, a call that outlives its bound is not kept going.
    later = asyncio.ensure_future(_answered_after(never, "later"))
    await _timed_out(clock, calls, "later", later, 0.5)
    await _settle()
    assert later.cancelled()
    assert calls.pending == 0
