"""The control seat: one console session controls the cell at a time; the others watch, ask, get
it handed over or (supervisors) take it over; it is released at logout and when idle. Signing an
approval, resuming and resetting need it; creating, starting and stopping do not."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

import httpx
import pytest
from fastapi import FastAPI

from cell._clock import FakeClock
from cell._jobtypes import JobState
from cell._types import AuditEntryDraft
from tests.web.test_events import TOPICS, read_events
from tests.web.web_support import (
    LoggedIn,
    RunningConsole,
    Services,
    approval_record,
    job_status,
    log_in,
)
from web._seat import ControlSeat, SeatChange, SeatRefusal

WAIT_S = 3.0

# --- The seat itself, on a fake clock ---------------------------------------------------------


def test_one_session_holds_the_seat_and_a_second_is_refused() -> None:
    seat = ControlSeat(FakeClock(), idle_s=60)

    assert seat.take("t1", "op1", "a") == SeatChange("take", "", "op1")
    assert seat.take("t2", "op2", "b") is SeatRefusal.HELD
    # The same person at another console is another session: refused too.
    assert seat.take("t3", "op1", "c") is SeatRefusal.HELD
    assert seat.holds("t1") and not seat.holds("t2") and not seat.holds("t3")
    assert seat.take("t1", "op1", "a") is None  # already held: nothing changes


def test_the_holder_hands_over_only_to_someone_who_asked() -> None:
    seat = ControlSeat(FakeClock(), idle_s=60)
    seat.take("t1", "op1", "a")

    assert seat.hand_over("t1", "op2") is SeatRefusal.NO_REQUEST
    seat.ask("t2", "op2")
    assert [r.username for r in seat.requests] == ["op2"]
    assert seat.hand_over("t2", "op2") is SeatRefusal.NOT_HOLDER
    assert seat.hand_over("t1", "op2") == SeatChange("hand_over", "op1", "op2")
    assert seat.holds("t2") and seat.requests == []


def test_a_take_over_replaces_the_holder() -> None:
    seat = ControlSeat(FakeClock(), idle_s=60)
    seat.take("t1", "op1", "a")

    assert seat.take("t9", "sup1", "s", take_over=True) == SeatChange("take_over", "op1", "sup1")
    assert seat.holds("t9") and not seat.holds("t1")


async def test_an_idle_holder_loses_the_seat_and_activity_keeps_it() -> None:
    clock = FakeClock()
    seat = ControlSeat(clock, idle_s=60)
    seat.take("t1", "op1", "a")

    await clock.advance(59)
    assert seat.expire_idle() is None
    seat.touch("t1")
    await clock.advance(59)
    assert seat.expire_idle() is None  # 59 s since the touch, not 118 s since the take
    await clock.advance(1)
    assert seat.expire_idle() == SeatChange("idle", "op1", "")
    assert seat.holder is None


def test_an_ended_session_loses_the_seat_and_its_request() -> None:
    seat = ControlSeat(FakeClock(), idle_s=60)
    seat.take("t1", "op1", "a")
    seat.ask("t2", "op2")

    assert seat.session_ended("t2") is None
    assert seat.requests == []
    assert seat.session_ended("t1") == SeatChange("session_ended", "op1", "")
    assert seat.holder is None


# --- Over HTTP, with the console's fakes ------------------------------------------------------


@pytest.fixture
def seat_idle_s() -> float:
    """A short idle limit, so the tests can pass it on the fake clock."""
    return 60.0


Login = Callable[[str], Awaitable[LoggedIn]]


@pytest.fixture
async def login(app: FastAPI) -> AsyncIterator[Login]:
    """Log a user in with a client of their own (one browser each)."""
    clients: list[httpx.AsyncClient] = []

    async def log_in_as(user: str) -> LoggedIn:
        client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://c")
        clients.append(client)
        return await log_in(client, user)

    yield log_in_as
    for client in clients:
        await client.aclose()


@pytest.fixture(autouse=True)
def _things_to_act_on(services: Services) -> None:
    services.desk.records["A1"] = approval_record("A1", requester="op9")
    services.jobs.put(job_status("J1", JobState.INTERRUPTED))
    services.jobs.put(job_status("J2", JobState.NOT_ALLOWED_TO_START))


async def test_approving_resuming_and_resetting_need_the_seat(
    login: Login, services: Services, recorded: list[AuditEntryDraft]
) -> None:
    op1 = await login("op1")

    refused = [
        await op1.post("/api/approvals/A1/approve", {"password": "op1-sim"}),
        await op1.post("/api/jobs/J1/resume"),
        await op1.post("/api/alarms/safety.estop/reset", {"comment": "checked"}),
    ]

    for response in refused:
        assert response.status_code == 409, response.text
        assert response.json()["error"] == (
            "you do not hold the control seat (nobody holds it): take control first"
        )
    # Nothing was relayed, and each refusal is in the ledger with the person.
    assert services.desk.called("sign") == []
    assert services.jobs.changes == []
    assert services.alarms.calls == []
    assert [(d.action, d.person) for d in recorded] == [("web.denied", "op1")] * 3

    await op1.take_seat()
    approved = await op1.post("/api/approvals/A1/approve", {"password": "op1-sim"})
    assert approved.status_code == 200, approved.text
    assert (await op1.post("/api/jobs/J1/resume")).status_code == 200
    assert len(services.desk.called("sign")) == 1


async def test_asking_and_stopping_do_not_need_the_seat(login: Login, services: Services) -> None:
    op2 = await login("op2")
    holder = await (await login("op1")).take_seat()
    assert holder.user == "op1"

    created = await op2.post("/api/jobs", {"id": "J3", "program": 2, "runs_planned": 1})
    assert created.status_code == 201
    assert (await op2.post("/api/jobs/J2/start")).status_code == 200
    assert (await op2.post("/api/jobs/J1/stop")).status_code == 200
    assert (await op2.post("/api/alarms/safety.estop/ack", {})).status_code != 409


async def test_take_ask_hand_over_and_take_over(
    login: Login, recorded: list[AuditEntryDraft]
) -> None:
    op1, op2, sup1 = await login("op1"), await login("op2"), await login("sup1")
    viewer = await login("viewer")

    await op1.take_seat()
    taken = await op2.post("/api/seat/take")
    assert taken.status_code == 409
    assert taken.json()["error"] == "the control seat is held by someone else (held by op1)"
    assert (await op2.post("/api/seat/take-over")).status_code == 403  # operators may not
    assert (await viewer.post("/api/seat/take")).status_code == 403  # viewers only watch

    asked = await op2.post("/api/seat/request")
    assert [r["user"] for r in asked.json()["requests"]] == ["op2"]
    seen = (await viewer.get("/api/seat")).json()
    assert seen["holder"]["user"] == "op1" and seen["you_hold"] is False

    handed = await op1.post("/api/seat/hand-over", {"to": "op2"})
    assert handed.status_code == 200
    assert handed.json()["you_hold"] is False
    assert (await op2.get("/api/seat")).json()["you_hold"] is True

    over = await sup1.post("/api/seat/take-over")
    assert over.json()["holder"]["user"] == "sup1"
    assert (await sup1.post("/api/seat/release")).json()["holder"] is None
    assert (await op2.post("/api/seat/release")).status_code == 409  # not the holder any more

    changes = [(d.action, d.person, d.parameters) for d in recorded if d.action.startswith("seat")]
    assert changes == [
        ("seat.take", "op1", {"from": "", "to": "op1"}),
        ("seat.hand_over", "op1", {"from": "op1", "to": "op2"}),
        ("seat.take_over", "sup1", {"from": "op2", "to": "sup1"}),
        ("seat.release", "sup1", {"from": "sup1", "to": ""}),
    ]


async def test_logging_out_releases_the_seat(login: Login) -> None:
    op1, viewer = await login("op1"), await login("viewer")
    await op1.take_seat()

    assert (await op1.delete("/api/session")).status_code == 204

    assert (await viewer.get("/api/seat")).json()["holder"] is None


# --- Live, over a real uvicorn: the sweeper and the event stream ------------------------------


@asynccontextmanager
async def _stream(base_url: str, user: str) -> AsyncIterator[tuple[LoggedIn, AsyncIterator[str]]]:
    async with httpx.AsyncClient(base_url=base_url) as client:
        person = await log_in(client, user)
        async with client.stream("GET", "/api/events") as response:
            events = read_events(response)

            async def names_and_data() -> AsyncIterator[str]:
                async for event in events:
                    if event.event in TOPICS:
                        yield f"{event.event} {event.data}"

            yield person, names_and_data()


async def _next(events: AsyncIterator[str], topic: str) -> str:
    async with asyncio.timeout(WAIT_S):
        async for line in events:
            if line.startswith(f"{topic} "):
                return line.removeprefix(f"{topic} ")
    raise AssertionError(f"the stream ended before a {topic} event")


async def test_an_idle_holder_loses_the_seat_on_a_running_console(
    running_console: RunningConsole, services: Services, recorded: list[AuditEntryDraft]
) -> None:
    async with _stream(running_console.base_url, "op1") as (op1, events):
        assert '"holder":null' in await _next(events, "seat")
        await op1.take_seat()
        assert '"user":"op1"' in await _next(events, "seat")

        # The page's own stream does not count as activity: 60 s later the seat is free.
        for _ in range(62):
            await services.clock.advance(1)
        assert '"holder":null' in await _next(events, "seat")

    assert [(d.action, d.person) for d in recorded if d.action.startswith("seat")] == [
        ("seat.take", "op1"),
        ("seat.idle", "op1"),
    ]


async def test_lists_reach_an_open_stream_when_they_change(
    running_console: RunningConsole, services: Services
) -> None:
    async with _stream(running_console.base_url, "viewer") as (viewer, events):
        await services.clock.advance(0.25)
        first = await _next(events, "approvals")
        assert '"id":"A1"' in first

        services.desk.records["A7"] = approval_record("A7", requester="op2")
        await services.clock.advance(0.25)
        changed = await _next(events, "approvals")
        # The same JSON the GET route answers.
        listed = (await viewer.get("/api/approvals")).json()
        assert {item["id"] for item in listed} == {"A1", "A7"}
        assert '"id":"A7"' in changed

        services.jobs.put(job_status("J5", JobState.RUNNING))
        await services.clock.advance(0.5)
        jobs = await _next(events, "jobs")
        while '"id":"J5"' not in jobs:
            await services.clock.advance(0.5)
            jobs = await _next(events, "jobs")
        assert '"state":"Running"' in jobs
