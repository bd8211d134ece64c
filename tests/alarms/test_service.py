"""The alarm service over real Cap'n Proto: fed by feeds, acting for people, recording to the
ledger, with every field of the alarm list, the journal and the KPIs crossing the wire; and
what it carries over a restart."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import sqlite3
from collections.abc import AsyncIterator, Callable, Coroutine
from pathlib import Path
from typing import Any

import capnp
import pytest

from alarms._definitions import DEFINITIONS
from alarms._journal import journal_path, open_journal
from alarms._service import START_SETTLE_S, AlarmService
from alarms._snapshots import PointSnapshot
from cell import (
    ActionRefusal,
    ActiveAlarms,
    Actor,
    AlarmAction,
    AlarmActionsClient,
    AlarmActionsServer,
    AlarmInfo,
    AlarmState,
    AlarmViewClient,
    AlarmViewServer,
    AuditEntryDraft,
    CellStatus,
    FakeClock,
    Feed,
    HolderBinding,
    JournalQuery,
    Role,
    SafetyReason,
    SafetySnapshot,
    schema,
    unknown_safety,
)
from tests.alarms.alarm_support import running_status, snapshot

pytestmark = pytest.mark.timeout(20)
R = SafetyReason
OP1 = Actor("web", "op1", "t1")
OPERATOR = frozenset({Role.OPERATOR})


class _Tasks:
    def __init__(self) -> None:
        self.tasks: set[asyncio.Task[None]] = set()

    def create_task(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = asyncio.ensure_future(coro)
        self.tasks.add(task)
        return task


@dataclasses.dataclass
class Harness:
    """The service, its feeds and clients, and what it recorded to the ledger."""

    safety: Feed[SafetySnapshot]
    status: Feed[CellStatus]
    service: AlarmService
    view: AlarmViewClient
    actions: AlarmActionsClient
    ledger: list[AuditEntryDraft]
    clock: FakeClock


async def until(predicate: Callable[[], bool], what: str) -> None:
    """Wait (real time, at most 5 s) until the predicate holds."""
    deadline = asyncio.get_running_loop().time() + 5
    for _ in range(1000):
        if predicate():
            return
        assert asyncio.get_running_loop().time() < deadline, f"no {what} within 5 s"
        await asyncio.sleep(0.005)
    raise AssertionError(f"no {what}")


@pytest.fixture
async def harness(tmp_path: Path) -> AsyncIterator[Harness]:
    """The service on feeds and a fake clock, reached through capnp."""
    clock = FakeClock()
    ledger: list[AuditEntryDraft] = []

    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    safety = Feed(snapshot())
    status = Feed(running_status())
    tasks = _Tasks()
    async with capnp.kj_loop(), open_journal(journal_path(tmp_path)) as journal:
        service = AlarmService(DEFINITIONS, journal, clock, record)
        runner = asyncio.create_task(service.run(safety, status))
        view = schema.alarms.AlarmView._new_client(AlarmViewServer(service.alarms, service, tasks))
        binding = HolderBinding("alarmActions", "web", record)
        actions = schema.alarms.AlarmActions._new_client(AlarmActionsServer(service, binding))
        yield Harness(
            safety,
            status,
            service,
            AlarmViewClient(view),
            AlarmActionsClient(actions),
            ledger,
            clock,
        )
        runner.cancel()
        for task in tasks.tasks:
            task.cancel()
        await asyncio.gather(runner, *tasks.tasks, return_exceptions=True)


async def test_an_estop_crosses_the_wire_first_out_and_latched(harness: Harness) -> None:
    await harness.safety.publish(snapshot(R.ESTOP, R.SAFETY_RESET_REQUIRED, R.SAFE_OUTPUTS_OFF))
    await until(lambda: len(harness.service.alarms.latest) == 3, "three alarms")
    alarms = await harness.view.active()
    assert alarms == list(harness.service.alarms.latest)
    first = alarms[0]
    assert (first.key, first.priority.value, first.first_out, first.latched) == (
        "safety.estop",
        "critical",
        True,
        True,
    )
    assert not any(a.first_out for a in alarms[1:])


async def test_actions_are_role_checked_and_recorded_with_the_person(harness: Harness) -> None:
    await harness.safety.publish(snapshot(R.ESTOP))
    await until(lambda: bool(harness.service.alarms.latest), "the e-stop alarm")
    viewer = await harness.actions.act(
        "safety.estop", AlarmAction.ACK, Actor("web", "viewer"), frozenset({Role.VIEWER})
    )
    assert viewer.refusal is ActionRefusal.ROLE and not viewer.done
    present = await harness.actions.act("safety.estop", AlarmAction.RESET, OP1, OPERATOR, "now")
    assert present.refusal is ActionRefusal.CONDITION_PRESENT
    await harness.safety.publish(snapshot())
    await asyncio.sleep(0.02)
    done = await harness.actions.act("safety.estop", AlarmAction.RESET, OP1, OPERATOR, "checked")
    assert done.done and done.refusal is None
    assert [(d.action, d.person, d.result.split(":")[0]) for d in harness.ledger] == [
        ("alarm.ack", "viewer", "refused"),
        ("alarm.reset", "op1", "refused"),
        ("alarm.reset", "op1", "done"),
    ]
    assert harness.ledger[-1].parameters["comment"] == "checked"
    info = harness.service.engine.info("safety.estop")
    assert info is not None and info.state is AlarmState.RETURNED_UNACK
    anonymous = await harness.actions.act("safety.estop", AlarmAction.ACK, Actor("web"), OPERATOR)
    assert anonymous.refusal is ActionRefusal.ROLE


async def test_journal_kpis_and_subscription_over_the_wire(harness: Harness) -> None:
    mirrored: Feed[ActiveAlarms] = Feed(())
    subscription = await harness.view.mirror_into(mirrored)
    await harness.safety.publish(snapshot(R.IMAGE_CORRUPT))
    await until(lambda: len(mirrored.latest) == 1, "a pushed alarm list")
    assert mirrored.latest[0].key == "safety.image_corrupt"
    await harness.clock.advance(4)
    await harness.actions.act("safety.image_corrupt", AlarmAction.ACK, OP1, OPERATOR, "seen")
    entries = await harness.view.journal(JournalQuery(key="safety.image_corrupt"))
    assert [e.event for e in entries] == ["activate", "first_out", "ack"]
    assert entries[-1].person == "op1" and entries[-1].comment == "seen"
    kpis = await harness.view.kpis()
    assert kpis.activations == 1 and kpis.acks == 1
    assert kpis.ack_latency_median_s == pytest.approx(4)
    assert kpis.top_ten == (("safety.image_corrupt", 1),)
    await subscription.cancel()


async def test_a_timed_shelve_expires_on_the_service_clock(harness: Harness) -> None:
    await harness.safety.publish(snapshot(R.IMAGE_CORRUPT))
    await until(lambda: bool(harness.service.alarms.latest), "the alarm")
    sup = Actor("web", "sup1")
    shelved = await harness.actions.act(
        "safety.image_corrupt",
        AlarmAction.SHELVE,
        sup,
        frozenset({Role.SUPERVISOR}),
        "swap",
        30,
    )
    assert shelved.done
    await asyncio.sleep(0.02)
    await harness.clock.advance(30)
    await until(
        lambda: (
            harness.service.alarms.latest[0].state is AlarmState.UNACK_ACTIVE
            and not harness.service.alarms.latest[0].shelved
        ),
        "the shelve to expire",
    )


# ---------------------------------------------------------------------- across a restart

ESTOP = "safety.estop"
IMAGE = "safety.image_corrupt"
RESTARTED = "supervisor.service_restarted"


@contextlib.asynccontextmanager
async def service_on(
    path: Path,
    clock: FakeClock,
    safety: Feed[SafetySnapshot],
    status: Feed[CellStatus],
    *,
    events_told: bool = False,
) -> AsyncIterator[AlarmService]:
    """The service as `build` starts it: on the journal at `path`, restored, then running."""
    async with open_journal(path) as journal:
        service = AlarmService(DEFINITIONS, journal, clock, None, events_told=events_told)
        await service.restore()
        runner = asyncio.create_task(service.run(safety, status))
        try:
            yield service
        finally:
            runner.cancel()
            await asyncio.gather(runner, return_exceptions=True)


def present(service: AlarmService, key: str) -> bool:
    """Whether the engine holds the point's condition present."""
    return next(p.condition for p in service.engine.snapshots() if p.key == key)


def listed(service: AlarmService) -> dict[str, AlarmInfo]:
    """The alarm list as the console last got it, by key."""
    return {alarm.key: alarm for alarm in service.alarms.latest}


async def journal_events(service: AlarmService, key: str) -> list[str]:
    """The stored events of one point, oldest first."""
    return [e.event for e in await service.journal(JournalQuery(key=key))]


def later(clock: FakeClock, seconds: float) -> FakeClock:
    """The clock of a machine that started again `seconds` later."""
    return FakeClock(wall_ns=clock.wall_ns() + int(seconds * 1e9), monotonic_ns=3_000_000_000)


async def test_a_restarted_service_shows_the_latched_estop_as_it_was(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    clock = FakeClock()
    safety, status = Feed(snapshot()), Feed(running_status())
    async with service_on(path, clock, safety, status) as first:
        await safety.publish(snapshot(R.ESTOP))
        await until(lambda: ESTOP in listed(first), "the e-stop alarm")
        await safety.publish(snapshot())  # released at the cell, still latched
        await until(lambda: not present(first, ESTOP), "the release read")
        before = listed(first)[ESTOP]

    again = later(clock, 90)
    async with service_on(path, again, Feed(snapshot()), Feed(running_status())) as second:
        assert listed(second)[ESTOP] == before
        assert before.state is AlarmState.UNACK_ACTIVE and before.latched
        assert await journal_events(second, ESTOP) == ["activate", "first_out", "restored"]
        await until(lambda: not present(second, ESTOP), "a reading")
        reset = await second.act(ESTOP, AlarmAction.RESET, OP1, OPERATOR, "inspected", 0)
        assert reset.done, reset.reason
        ack = await second.act(ESTOP, AlarmAction.ACK, OP1, OPERATOR, "", 0)
        assert ack.done and ESTOP not in listed(second)

    async with service_on(path, later(again, 5), Feed(snapshot()), Feed(running_status())) as third:
        assert third.alarms.latest == ()  # reset and acknowledged: nothing carried over


async def test_carried_over_alarms_wait_for_live_readings_and_are_not_raised_twice(
    tmp_path: Path,
) -> None:
    path = journal_path(tmp_path)
    clock = FakeClock()
    safety = Feed(snapshot())
    async with service_on(path, clock, safety, Feed(running_status())) as first:
        await first.set_events(frozenset({RESTARTED}))
        await safety.publish(snapshot(R.IMAGE_CORRUPT))
        await until(lambda: {IMAGE, RESTARTED} <= set(listed(first)), "both alarms")

    # The feeds of a service just started say "unknown" until its mirrors connect, and no
    # supervisor event is known until the launcher has spoken.
    safety = Feed(unknown_safety())
    status = Feed(CellStatus.unknown())
    async with service_on(path, later(clock, 5), safety, status, events_told=True) as second:
        await asyncio.sleep(0.05)
        assert {listed(second)[key].state for key in (IMAGE, RESTARTED)} == {
            AlarmState.UNACK_ACTIVE
        }
        await safety.publish(snapshot(R.IMAGE_CORRUPT, R.MUTING_ACTIVE))
        await status.publish(running_status())
        await second.set_events(frozenset({RESTARTED}))
        await until(lambda: "safety.muting_active" in listed(second), "a live reading")
        for key in (IMAGE, RESTARTED):
            assert listed(second)[key].state is AlarmState.UNACK_ACTIVE
            stored = await journal_events(second, key)
            assert stored.count("activate") == 1 and "clear" not in stored, (key, stored)
            assert stored[-1] == "restored"


async def test_with_no_plc_data_carried_over_alarms_are_judged_after_the_settle_time(
    tmp_path: Path,
) -> None:
    path = journal_path(tmp_path)
    clock = FakeClock()
    safety = Feed(snapshot())
    async with service_on(path, clock, safety, Feed(running_status())) as first:
        await safety.publish(snapshot(R.IMAGE_CORRUPT))
        await until(lambda: IMAGE in listed(first), "the image alarm")

    again = later(clock, 5)
    unknown = (Feed(unknown_safety()), Feed(CellStatus.unknown()))
    async with service_on(path, again, *unknown) as second:
        await asyncio.sleep(0.05)
        assert listed(second)[IMAGE].state is AlarmState.UNACK_ACTIVE
        await again.advance(START_SETTLE_S)
        # Judged as on a lost link: the PLC's own alarms are unknown, so this one returns.
        await until(lambda: listed(second)[IMAGE].state is AlarmState.RETURNED_UNACK, "the clear")
        assert (await journal_events(second, IMAGE))[-2:] == ["restored", "clear"]


async def test_an_action_answered_done_is_already_on_disk(harness: Harness, tmp_path: Path) -> None:
    await harness.safety.publish(snapshot(R.ESTOP))
    await until(lambda: bool(harness.service.alarms.latest), "the e-stop alarm")
    done = await harness.actions.act(ESTOP, AlarmAction.ACK, OP1, OPERATOR, "seen")
    assert done.done
    # Straight from the file, with no flush: a SIGKILL now would not lose the ack.
    db = sqlite3.connect(journal_path(tmp_path))
    try:
        events = [
            row[0] for row in db.execute("SELECT event FROM transitions WHERE key = ?", (ESTOP,))
        ]
        state = db.execute("SELECT state, latched FROM points WHERE key = ?", (ESTOP,)).fetchone()
    finally:
        db.close()
    assert events[-1] == "ack"
    assert state == ("ack_active", 1)


async def test_a_stored_point_without_a_definition_now_is_dropped(tmp_path: Path) -> None:
    path = journal_path(tmp_path)
    async with open_journal(path) as journal:
        retired = PointSnapshot("safety.retired", AlarmState.UNACK_ACTIVE, since_ns=1, latched=True)
        await journal.append_many([], [retired])
    async with service_on(path, FakeClock(), Feed(snapshot()), Feed(running_status())) as service:
        assert "safety.retired" not in listed(service)
        assert await service.journal(JournalQuery(key="safety.retired")) == []
    async with open_journal(path) as journal:
        assert await journal.standing() == []
