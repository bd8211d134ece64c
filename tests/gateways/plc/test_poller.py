"""PlcPoller with a fake clock and an in-memory PLC: publication on change, link loss,
heartbeat staleness in poller time, SUP_HEARTBEAT, degradation tracking, lifecycle."""

from __future__ import annotations

import asyncio
import itertools
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import pytest

from cell import CellStatus, FakeClock, RobotMode, SafetyReason, SafetySnapshot
from gateways.plc import (
    PlcExceptionResponse,
    PlcImageError,
    PlcLinkError,
    PlcPoller,
    SafetyLimits,
)
from gateways.plc._registers import (
    PLC_HEARTBEAT,
    ROBOT_MODE,
    SAFETY_EVENT_COUNTER,
    SAFETY_PLC_HEARTBEAT,
    SAFETY_STATUS,
    SAFETY_STATUS_INV,
)
from tests.gateways.plc.plc_fakes import HEALTHY_SAFETY_WORD, FakePlc

POLL_S = 0.02


@dataclass
class Subscriber:
    """Collects what the poller publishes, with the fake time it arrived."""

    clock: FakeClock
    # Each change (a new revision), with the fake time it arrived.
    safety: list[tuple[int, SafetySnapshot]] = field(default_factory=list)
    # Every push: the changes and the re-confirmations of an unchanged snapshot.
    pushes: list[SafetySnapshot] = field(default_factory=list)
    status: list[CellStatus] = field(default_factory=list)

    async def on_safety(self, snapshot: SafetySnapshot) -> None:
        self.pushes.append(snapshot)
        if not self.safety or self.safety[-1][1].revision != snapshot.revision:
            self.safety.append((self.clock.monotonic_ns(), snapshot))

    async def on_status(self, status: CellStatus) -> None:
        self.status.append(status)

    @property
    def snapshots(self) -> list[SafetySnapshot]:
        return [snapshot for _, snapshot in self.safety]


@dataclass
class Rig:
    clock: FakeClock
    plc: FakePlc
    subscriber: Subscriber
    poller: PlcPoller

    async def run_for(self, seconds: float) -> None:
        """Let the poller run for `seconds` of fake time, one poll period at a time."""
        for _ in range(round(seconds / POLL_S)):
            await self.clock.advance(POLL_S)


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    clock = FakeClock()
    plc = FakePlc()
    subscriber = Subscriber(clock)
    poller = PlcPoller(
        plc,
        clock,
        source="fake://plc",
        on_safety=subscriber.on_safety,
        on_status=subscriber.on_status,
        poll_period_s=POLL_S,
    )
    async with poller:
        await asyncio.sleep(0)  # the first poll runs at once
        yield Rig(clock, plc, subscriber, poller)


async def test_safety_goes_out_every_poll_and_changes_only_on_news(rig: Rig) -> None:
    await rig.run_for(1.0)
    pushes = rig.subscriber.pushes
    # Every poll vouches for the snapshot anew: the check time moves, the revision does not.
    assert len(pushes) == 51
    checks = [push.checked_at_mono_ns for push in pushes]
    assert checks == sorted(checks) and len(set(checks)) == 51
    assert pushes[-1].checked_at_mono_ns == rig.clock.monotonic_ns()
    assert {push.revision for push in pushes[2:]} == {2}
    snapshots = rig.subscriber.snapshots
    # The first poll cannot prove the heartbeats alive yet; the second can; then nothing new.
    assert [s.ok for s in snapshots] == [False, True]
    assert set(snapshots[0].reasons) == {
        SafetyReason.PLC_HEARTBEAT_STALE,
        SafetyReason.SAFETY_PLC_HEARTBEAT_STALE,
    }
    assert [s.revision for s in snapshots] == [1, 2]
    assert snapshots[1].source == "fake://plc"
    assert len(rig.subscriber.status) == 1
    assert rig.subscriber.status[0].robot_mode is RobotMode.IDLE
    stats = rig.poller.statistics()
    assert stats.polls == 51 and stats.failures == 0 and stats.link_up
    assert stats.safety_changes == 2 and stats.safety_publications == 51
    assert rig.poller.view().polled_at_ns == rig.clock.monotonic_ns()


async def test_link_loss_is_published_at_once_and_only_once(rig: Rig) -> None:
    await rig.run_for(0.1)
    rig.plc.is_up = False
    lost_at_ns = rig.clock.monotonic_ns()
    await rig.run_for(0.5)
    down = [(t, s) for t, s in rig.subscriber.safety if not s.link_up]
    assert len(down) == 1
    when_ns, snapshot = down[0]
    assert snapshot.reasons == (SafetyReason.LINK_DOWN,)
    assert when_ns - lost_at_ns <= POLL_S * 1e9  # the very next poll
    assert rig.subscriber.status[-1].link_up is False
    assert rig.poller.statistics().failures == 25
    rig.plc.is_up = True
    await rig.run_for(0.1)
    # Back, and trusted, but not believed until the link has been steady for a second.
    assert rig.poller.safety.reasons == (SafetyReason.LINK_UNSTEADY,)
    assert rig.subscriber.status[-1].link_up
    await rig.run_for(SafetyLimits().steady_after_s)
    assert rig.poller.safety.ok


async def test_a_modbus_exception_on_the_status_read_says_so_not_link_down(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    await rig.run_for(0.1)
    caplog.set_level(logging.INFO, logger="gateways.plc")
    rig.plc.fail = PlcExceptionResponse("refused", function_code=0x83, exception_code=4)
    await rig.run_for(0.5)
    view = rig.poller.view()
    # The PLC answers: the link is up, and the words name the exception, not a lost link.
    assert view.safety.reasons == (SafetyReason.PLC_READ_REFUSED,)
    assert view.safety.link_up and not view.safety.ok
    assert "Modbus exception 4 (server device failure)" in view.safety.detail
    assert view.status.link_up and not view.status.known
    assert view.read_exception_code == 4
    rig.plc.fail = None
    await rig.run_for(0.1)
    assert rig.poller.safety.reasons == (SafetyReason.LINK_UNSTEADY,)
    await rig.run_for(SafetyLimits().steady_after_s)
    assert rig.poller.safety.ok
    messages = [record.getMessage() for record in caplog.records]
    # Once when it starts and once when it ends, for the read and the heartbeat write each.
    for what in ("status read", "SUP_HEARTBEAT write"):
        assert sum(what in m and "failing" in m for m in messages) == 1, messages
        assert sum(what in m and "working again after 500 ms" in m for m in messages) == 1


async def test_good_reads_between_failed_ones_never_read_ok(rig: Rig) -> None:
    await rig.run_for(0.2)
    assert rig.poller.safety.ok
    storm_started = len(rig.subscriber.safety)
    refused = PlcExceptionResponse("refused", function_code=0x83, exception_code=6)
    # One read in five refused for 2 s: four good, fresh images in a row each time, none of
    # them believed.
    for _ in range(20):
        rig.plc.fail = refused
        await rig.run_for(POLL_S)
        rig.plc.fail = None
        await rig.run_for(4 * POLL_S)
    during = [snapshot for _, snapshot in rig.subscriber.safety[storm_started:]]
    assert during and not any(snapshot.ok for snapshot in during)
    assert SafetyReason.LINK_UNSTEADY in {r for snapshot in during for r in snapshot.reasons}
    steady_s = SafetyLimits().steady_after_s
    # The last refused read was 4 polls ago.
    await rig.run_for(steady_s - 6 * POLL_S)
    assert not rig.poller.safety.ok  # it was under a second ago
    await rig.run_for(3 * POLL_S)
    assert rig.poller.safety.ok


@pytest.mark.parametrize(
    ("address", "reason"),
    [
        (PLC_HEARTBEAT.address, SafetyReason.PLC_HEARTBEAT_STALE),
        (SAFETY_PLC_HEARTBEAT.address, SafetyReason.SAFETY_PLC_HEARTBEAT_STALE),
    ],
)
async def test_a_frozen_heartbeat_is_stale_within_threshold_plus_one_poll(
    rig: Rig, address: int, reason: SafetyReason
) -> None:
    await rig.run_for(0.2)
    assert rig.poller.safety.ok
    rig.plc.frozen.add(address)
    # The poll that just ran is the last one that saw the counter move.
    last_change_ns = rig.clock.monotonic_ns()
    await rig.run_for(0.5)
    stale = [(t, s) for t, s in rig.subscriber.safety if t > last_change_ns and reason in s.reasons]
    assert stale, "never reported stale"
    detected_ns, snapshot = stale[0]
    assert snapshot.reasons == (reason,)
    threshold_ns = SafetyLimits().heartbeat_stale_after_ns
    assert threshold_ns < detected_ns - last_change_ns <= threshold_ns + POLL_S * 1e9


async def test_sup_heartbeat_moves_every_100_ms(rig: Rig) -> None:
    await rig.run_for(1.0)
    beats = [values[0] for address, values in rig.plc.writes if address == 100]
    assert beats == list(range(1, len(beats) + 1))
    assert 10 <= len(beats) <= 11
    assert rig.poller.statistics().heartbeat_writes == len(beats)


async def test_a_degradation_is_remembered(rig: Rig) -> None:
    await rig.run_for(0.1)
    assert rig.poller.view().degraded_at_revision == 0
    estop = HEALTHY_SAFETY_WORD & ~1
    rig.plc.registers[SAFETY_STATUS.address] = estop
    rig.plc.registers[SAFETY_STATUS_INV.address] = ~estop & 0xFFFF
    await rig.run_for(0.1)
    view = rig.poller.view()
    assert not view.safety.ok
    assert view.degraded_at_revision == view.safety.revision
    degraded_at = view.degraded_at_revision
    rig.plc.registers[SAFETY_STATUS.address] = HEALTHY_SAFETY_WORD
    rig.plc.registers[SAFETY_STATUS_INV.address] = ~HEALTHY_SAFETY_WORD & 0xFFFF
    await rig.run_for(0.1)
    assert rig.poller.safety.ok
    assert rig.poller.view().degraded_at_revision == degraded_at


async def test_a_safety_event_between_two_ok_polls_counts_as_a_degradation(rig: Rig) -> None:
    await rig.run_for(0.1)
    rig.plc.registers[SAFETY_EVENT_COUNTER.address] += 2  # a trip and a reset we never saw
    await rig.run_for(0.04)
    view = rig.poller.view()
    assert view.safety.ok
    assert view.degraded_at_revision == view.safety.revision


async def test_a_failing_subscriber_does_not_stop_the_poll(rig: Rig) -> None:
    calls = 0

    async def broken(snapshot: SafetySnapshot) -> None:
        nonlocal calls
        calls += 1
        raise RuntimeError("subscriber bug")

    poller = PlcPoller(
        rig.plc, rig.clock, source="fake", on_safety=broken, on_status=rig.subscriber.on_status
    )
    async with poller:
        await asyncio.sleep(0)
        await rig.run_for(0.1)
        rig.plc.registers[ROBOT_MODE.address] = 3
        rig.plc.is_up = False
        await rig.run_for(0.1)
    stats = poller.statistics()
    assert stats.polls >= 10
    assert calls == stats.safety_publications == stats.polls  # each poll tried it, none stopped


async def test_aclose_is_idempotent(rig: Rig) -> None:
    await rig.poller.aclose()
    await rig.poller.aclose()
    polls = rig.poller.statistics().polls
    await rig.run_for(0.1)
    assert rig.poller.statistics().polls == polls


async def test_a_short_answer_is_judged_as_a_corrupt_image(rig: Rig) -> None:
    await rig.run_for(0.1)
    rig.plc.fail = PlcImageError("short", registers=(0x0100, 2, 5))
    await rig.run_for(0.04)
    snapshot = rig.poller.safety
    assert snapshot.reasons == (SafetyReason.IMAGE_CORRUPT,)
    assert snapshot.link_up  # the PLC answered; what it said is garbage


async def test_an_internal_error_publishes_not_ok_instead_of_freezing_ok(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    await rig.run_for(0.1)
    assert rig.poller.safety.ok

    def broken(*args: object, **kwargs: object) -> SafetySnapshot:
        raise RuntimeError("derivation bug")

    monkeypatch.setattr("gateways.plc._poller.derive_safety", broken)
    await rig.run_for(0.1)
    snapshot = rig.poller.safety
    assert not snapshot.ok and snapshot.reasons == (SafetyReason.DATA_STALE,)
    assert rig.subscriber.pushes[-1] == snapshot
    assert rig.poller.view().degraded_at_revision == snapshot.revision
    assert sum(not s.ok for s in rig.subscriber.snapshots[2:]) == 1  # published once


async def test_a_hanging_read_turns_ok_into_data_stale_before_the_link_times_out(
    rig: Rig,
) -> None:
    await rig.run_for(0.1)
    assert rig.poller.safety.ok
    last_read_ns = rig.clock.monotonic_ns()
    rig.plc.hang = asyncio.Event()  # the PLC goes silent; the read would time out at 300 ms
    await rig.run_for(0.28)
    stale = [(t, s) for t, s in rig.subscriber.safety if t > last_read_ns and not s.ok]
    assert len(stale) == 1
    when_ns, snapshot = stale[0]
    assert snapshot.reasons == (SafetyReason.DATA_STALE,)
    limit_ns = SafetyLimits().data_age_limit_ms * 1_000_000
    assert limit_ns < when_ns - last_read_ns <= limit_ns + POLL_S * 1e9
    assert rig.poller.view().degraded_at_revision == snapshot.revision
    # All the while the gateway kept vouching, once a poll period: its consumers can tell a
    # slow PLC (data stale, not safe) from a gateway that went silent (safety unknown).
    hanging = [p for p in rig.subscriber.pushes if p.checked_at_mono_ns > last_read_ns]
    gaps = [b.checked_at_mono_ns - a.checked_at_mono_ns for a, b in itertools.pairwise(hanging)]
    assert len(hanging) >= 12 and max(gaps) <= 2 * POLL_S * 1e9
    assert hanging[-1].age_ms >= 260
    rig.plc.fail = PlcLinkError("timed out")  # what the link says when its timeout strikes
    rig.plc.hang.set()
    await rig.run_for(0.04)
    assert rig.poller.safety.reasons == (SafetyReason.LINK_DOWN,)


class _SwallowingPlc(FakePlc):
    """A link whose status read, like Python 3.11's asyncio.wait_for when the inner call
    completes as the cancellation lands, swallows one cancellation and returns."""

    swallowed: int = 0

    async def read_status_block(self) -> tuple[int, ...]:
        try:
            await asyncio.sleep(3600)
        except asyncio.CancelledError:
            self.swallowed += 1
        return tuple(self.registers[:40])


async def test_aclose_ends_even_when_a_read_swallows_its_cancellation() -> None:
    clock = FakeClock()
    plc = _SwallowingPlc()
    subscriber = Subscriber(clock)
    poller = PlcPoller(
        plc, clock, source="fake", on_safety=subscriber.on_safety, on_status=subscriber.on_status
    )
    async with asyncio.timeout(5):  # a poller that only waited to be cancelled never closes
        async with poller:
            await asyncio.sleep(0)  # the first poll is waiting in its read
    # Closed because the poll loop saw the close, not only the cancellation it swallowed.
    assert plc.swallowed == 1
    assert poller.statistics().polls == 1
