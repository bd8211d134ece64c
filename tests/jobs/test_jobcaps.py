"""The JobOrders and JobResults facades over real Cap'n Proto: values survive the wire both
ways, refusals are values, and the client refuses what the wire cannot carry without calling."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import AsyncIterator, Coroutine
from typing import Any

import capnp
import pytest

from cell import (
    Actor,
    AuditEntryDraft,
    Feed,
    HolderBinding,
    JobOrdersClient,
    JobOrdersServer,
    JobResultsClient,
    JobResultsServer,
    job_orders_minter,
    schema,
)
from cell._jobtypes import (
    JobParameter,
    JobResult,
    JobState,
    JobStatus,
    JobSubstate,
    Refusal,
    Transition,
)
from tests.jobs.conftest import MES, OPERATOR, Harness, order, settle

pytestmark = pytest.mark.timeout(10)


class _Tasks:
    def __init__(self) -> None:
        self.tasks: set[asyncio.Task[None]] = set()

    def create_task(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = asyncio.ensure_future(coro)
        self.tasks.add(task)
        return task


@dataclasses.dataclass
class Caps:
    orders: JobOrdersClient  # as granted to gateways.mes
    web: JobOrdersClient  # as granted to the web
    results: JobResultsClient
    harness: Harness
    ledger: list[AuditEntryDraft]


@pytest.fixture
async def caps(harness: Harness) -> AsyncIterator[Caps]:
    """JobOrders and JobResults served by the harness's control, reached through capnp."""
    tasks = _Tasks()
    ledger: list[AuditEntryDraft] = []

    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    def bound(holder: str) -> JobOrdersClient:
        binding = HolderBinding("jobOrders", holder, record)
        server = JobOrdersServer(harness.control, tasks, binding)
        return JobOrdersClient(schema.jobs.JobOrders._new_client(server))

    async with capnp.kj_loop():
        results = schema.jobs.JobResults._new_client(JobResultsServer(harness.control))
        yield Caps(bound("gateways.mes"), bound("web"), JobResultsClient(results), harness, ledger)
        for task in tasks.tasks:
            task.cancel()
        await settle()


FULL = order(
    "PO-2024/0001 ü",
    program=3,
    runs_planned=4,
    priority=-7,
    start_time_ns=1,
    end_time_ns=2**62,
    name="Halter links, Ø 12",
    parameters=(JobParameter("speed", "80", "%"), JobParameter("fixture", "B")),
)


async def test_an_order_round_trips_with_every_field(caps: Caps) -> None:
    result = await caps.orders.submit(MES, FULL, start=False)
    assert result.ok
    got = await caps.orders.get(FULL.job_order_id)
    assert got is not None
    assert got.order == FULL
    assert (got.state, got.substate) == (JobState.NOT_ALLOWED_TO_START, JobSubstate.NONE)
    assert got.history[0].actor == MES
    assert await caps.orders.list() == [got]


async def test_a_running_job_round_trips_with_its_results(caps: Caps) -> None:
    await caps.harness.running(order(runs_planned=2))
    await caps.harness.publish(cycles=1, good=2, bad=1)
    got = await caps.orders.get("J-1")
    assert got == caps.harness.job()
    assert (got.approval_id, got.runs_completed, got.parts_bad) == ("A-1", 1, 1)
    assert (await caps.web.control(OPERATOR, "J-1", Transition.STOP, "shift end")).ok
    ended = await caps.results.results("J-1")
    assert ended is not None and ended.result is JobResult.UNSUCCESSFUL
    assert await caps.results.ended(0) == [ended]


async def test_every_transition_and_state_crosses_the_wire(caps: Caps) -> None:
    await caps.web.submit(OPERATOR, order(), start=False)
    for transition in (Transition.START, Transition.REVOKE_START, Transition.ABORT):
        assert (await caps.web.control(OPERATOR, "J-1", transition)).ok
    result = await caps.web.control(OPERATOR, "J-1", Transition.PAUSE)
    assert result.refusal is Refusal.INVALID_STATE
    assert "is Aborted" in result.detail
    assert (await caps.web.control(OPERATOR, "J-1", Transition.CLEAR)).ok
    cleared = await caps.results.results("J-1")
    assert cleared is not None and cleared.removed
    assert cleared == caps.harness.job("J-1")  # history, substates, actors: all of it
    states = [h.state for h in cleared.history]
    assert states[0] is JobState.NOT_ALLOWED_TO_START
    assert JobState.ALLOWED_TO_START in states
    assert states[-2:] == [JobState.ABORTED, JobState.ABORTED]


async def test_refusals_come_back_as_values_naming_the_field(caps: Caps) -> None:
    too_long = await caps.web.submit(OPERATOR, order(name="n" * 10_000), start=True)
    assert (too_long.refusal, too_long.field_name) == (Refusal.INVALID_REQUEST, "name")
    no_runs = await caps.web.submit(OPERATOR, order(runs_planned=0), start=True)
    assert no_runs.field_name == "runs_planned"
    unknown = await caps.web.control(OPERATOR, "ghost", Transition.STOP)
    assert unknown.refusal is Refusal.UNKNOWN_JOB_ORDER_ID
    assert await caps.orders.get("ghost") is None
    assert await caps.results.results("ghost") is None
    assert await caps.results.results("") is None


@pytest.mark.parametrize(
    ("changes", "field_name"),
    [
        ({"program": "1"}, "program"),
        ({"program": 70_000}, "program"),
        ({"runs_planned": -1}, "runs_planned"),
        ({"runs_planned": 2.0}, "runs_planned"),
        ({"priority": 40_000}, "priority"),
        ({"job_order_id": None}, "job_order_id"),
        ({"parameters": (JobParameter("k", 5),)}, "parameters[0].value"),  # type: ignore[arg-type]
    ],
)
async def test_the_client_refuses_what_the_wire_cannot_carry(
    caps: Caps, changes: dict[str, object], field_name: str
) -> None:
    bad = dataclasses.replace(order(), **changes)  # type: ignore[arg-type]
    result = await caps.web.submit(OPERATOR, bad, start=True)
    assert (result.refusal, result.field_name) == (Refusal.INVALID_REQUEST, field_name)
    assert (await caps.web.update(OPERATOR, bad)).field_name == field_name
    await settle()
    assert caps.harness.ledger.entries == []  # nothing reached the service


async def test_the_client_refuses_a_bad_actor_or_transition(caps: Caps) -> None:
    result = await caps.orders.control("olga", "J-1", Transition.STOP)  # type: ignore[arg-type]
    assert result.field_name == "actor"
    result = await caps.web.control(OPERATOR, "J-1", "stop")  # type: ignore[arg-type]
    assert result.field_name == "transition"


async def test_subscribers_get_every_change_including_removal(caps: Caps) -> None:
    seen: list[JobStatus] = []

    async def on_change(job: JobStatus) -> None:
        seen.append(job)

    subscription = await caps.orders.subscribe(on_change)
    feed: Feed[JobStatus | None] = Feed(None)
    mirror = await caps.orders.mirror_into(feed)
    await caps.web.submit(OPERATOR, order(), start=False)
    await caps.web.control(OPERATOR, "J-1", Transition.CANCEL)
    for _ in range(20):
        await settle()
        if len(seen) == 2:
            break
    assert [(j.order.job_order_id, j.removed) for j in seen] == [("J-1", False), ("J-1", True)]
    assert feed.latest is not None and feed.latest.removed
    await subscription.cancel()
    await subscription.cancel()  # twice is fine
    await mirror.cancel()
    await caps.web.submit(OPERATOR, order("J-2"), start=False)
    await settle()
    assert len(seen) == 2
    assert caps.harness.book.statistics().followers == 0  # nothing collects for them any more


async def test_a_call_naming_another_service_than_the_holder_is_refused_and_ledgered(
    caps: Caps,
) -> None:
    forged = Actor(service="web", person="op1", terminal="console-1")
    result = await caps.orders.submit(forged, order("J-F"), start=True)
    assert result.refusal is Refusal.INVALID_REQUEST
    assert result.field_name == "actor.service"
    assert "granted to gateways.mes" in result.detail
    assert await caps.orders.get("J-F") is None
    assert [(e.action, e.parameters["claimed_service"]) for e in caps.ledger] == [
        ("actor.forged", "web")
    ]


async def test_the_minter_binds_each_capability_to_the_holder_it_was_minted_for(
    harness: Harness,
) -> None:
    ledger: list[AuditEntryDraft] = []

    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    tasks = _Tasks()
    async with capnp.kj_loop():
        minter = schema.jobs.JobOrdersMinter._new_client(
            job_orders_minter(harness.control, tasks, record)
        )
        minted = (await minter.forHolder("gateways.mes")).cap
        orders = JobOrdersClient(minted)
        unnamed = Actor(service="", person="mes-line-3", terminal="opc-session-7")
        assert (await orders.submit(unnamed, order("J-M"), start=False)).ok
        job = await orders.get("J-M")
        assert job is not None and job.history[0].actor.service == "gateways.mes"
        refused = await orders.control(OPERATOR, "J-M", Transition.CANCEL)
        assert refused.field_name == "actor.service"
        assert [e.action for e in ledger] == ["actor.forged"]
        for task in tasks.tasks:
            task.cancel()
        await settle()
