"""The alarm service over real Cap'n Proto: fed by feeds, acting for people, recording to the
ledger, with every field of the alarm list, the journal and the KPIs crossing the wire."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import AsyncIterator, Callable, Coroutine
from pathlib import Path
from typing import Any

import capnp
import pytest

from alarms._definitions import DEFINITIONS
from alarms._journal import journal_path, open_journal
from alarms._service import AlarmService
from cell import (
    ActionRefusal,
    ActiveAlarms,
    Actor,
    AlarmAction,
    AlarmActionsClient,
    AlarmActionsServer,
    AlarmState,
    AlarmViewClient,
    AlarmViewServer,
    AuditEntryDraft,
    CellStatus,
    FakeClock,
    Feed,
    JournalQuery,
    Role,
    SafetyReason,
    SafetySnapshot,
    schema,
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
        actions = schema.alarms.AlarmActions._new_client(AlarmActionsServer(service))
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
