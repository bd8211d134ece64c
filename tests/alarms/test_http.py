"""`/api/alarms` on the real alarm service (in process): the fields integrators script against,
journal search and CSV, KPIs, and each refusal as its HTTP status."""

from __future__ import annotations

import asyncio
import secrets
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest

from alarms._definitions import DEFINITIONS
from alarms._journal import journal_path, open_journal
from alarms._service import AlarmService
from cell import AuditEntryDraft, Feed, SafetyReason, SafetySnapshot
from tests.alarms.alarm_support import running_status, snapshot
from tests.web.web_support import (
    SIM_USERS,
    FakeApprovalDesk,
    FakeIdentity,
    FakeJobOrders,
    LoggedIn,
    log_in,
)
from web import create_app

pytestmark = pytest.mark.timeout(20)
R = SafetyReason
FIELDS = {
    "key",
    "text",
    "priority",
    "state",
    "latched",
    "shelved",
    "suppressed",
    "out_of_service",
    "first_out",
    "chattering",
    "silenced",
    "since",
    "shelved_until",
    "action",
}


class Console:
    """An in-process console on the real alarm service."""

    def __init__(self, client: httpx.AsyncClient, safety: Feed[SafetySnapshot]) -> None:
        self.client = client
        self.safety = safety
        self.ledger: list[AuditEntryDraft] = []

    async def as_user(self, user: str) -> LoggedIn:
        """The client, logged in as `user`."""
        return await log_in(self.client, user)

    async def trip(self, *reasons: SafetyReason) -> None:
        """Publish a snapshot with these reasons and let the engine take it."""
        await self.safety.publish(snapshot(*reasons))
        await asyncio.sleep(0.05)


@pytest.fixture
async def console(tmp_path: Path) -> AsyncIterator[Console]:
    """The console app on the real alarm service, fed by a safety feed."""
    from cell import FakeClock

    clock = FakeClock()
    identity = FakeIdentity(clock, SIM_USERS)
    safety = Feed(snapshot())
    ledger: list[AuditEntryDraft] = []

    async def record(draft: AuditEntryDraft) -> int:
        ledger.append(draft)
        return len(ledger)

    async with open_journal(journal_path(tmp_path)) as journal:
        service = AlarmService(DEFINITIONS, journal, clock, record)
        runner = asyncio.create_task(service.run(safety, Feed(running_status())))
        app = create_app(
            safety=safety,
            cell=Feed(running_status()),
            sim=True,
            identity=identity,
            approvals=FakeApprovalDesk(identity, clock),
            jobs=FakeJobOrders(clock),
            alarms=service,
            secret=secrets.token_bytes(32),
            clock=clock,
        )
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
            made = Console(client, safety)
            made.ledger = ledger
            yield made
        runner.cancel()
        await asyncio.gather(runner, return_exceptions=True)


async def test_the_list_has_every_field_sorted_by_priority(console: Console) -> None:
    viewer = await console.as_user("viewer")
    await console.trip(R.MUTING_ACTIVE)
    await console.trip(R.MUTING_ACTIVE, R.ESTOP)
    alarms = (await viewer.get("/api/alarms")).json()
    assert [a["key"] for a in alarms] == ["safety.estop", "safety.muting_active"]
    assert set(alarms[0]) == FIELDS
    assert alarms[0]["priority"] == "critical" and alarms[0]["latched"]


async def test_refusals_map_to_statuses(console: Console) -> None:
    await console.trip(R.IMAGE_CORRUPT)
    viewer = await console.as_user("viewer")
    assert (await viewer.post("/api/alarms/safety.image_corrupt/ack", {})).status_code == 403
    sup = await console.as_user("sup1")
    no_reason = await sup.post("/api/alarms/safety.image_corrupt/shelve", {"duration_s": 60})
    assert no_reason.status_code == 422
    assert no_reason.json()["refusal"] == "reason_required"
    too_long = await sup.post(
        "/api/alarms/safety.image_corrupt/shelve", {"comment": "x", "duration_s": 9 * 3600}
    )
    assert too_long.status_code == 422 and too_long.json()["field"] == "duration_s"
    assert (await sup.post("/api/alarms/no.such/ack", {})).status_code == 404
    await sup.take_seat()  # resets need the control seat
    nothing = await sup.post("/api/alarms/safety.image_corrupt/reset", {})
    assert nothing.status_code == 409 and nothing.json()["refusal"] == "not_latched"
    shelved = await sup.post(
        "/api/alarms/safety.image_corrupt/shelve", {"comment": "PLC swap", "duration_s": 600}
    )
    assert shelved.status_code == 200, shelved.text
    assert shelved.json()["alarm"]["shelved"] and shelved.json()["alarm"]["shelved_until"]
    assert [(d.action, d.person, d.parameters["comment"]) for d in console.ledger][-1] == (
        "alarm.shelve",
        "sup1",
        "PLC swap",
    )


async def test_journal_search_csv_and_kpis(console: Console) -> None:
    op = await console.as_user("op1")
    await console.trip(R.IMAGE_CORRUPT)
    assert (await op.post("/api/alarms/safety.image_corrupt/ack", {"comment": "seen"})).is_success
    entries = (await op.get("/api/alarms/journal", params={"key": "safety.image_corrupt"})).json()
    assert [e["event"] for e in entries] == ["activate", "first_out", "ack"]
    assert entries[-1]["person"] == "op1" and entries[-1]["comment"] == "seen"
    high = (await op.get("/api/alarms/journal", params={"priority": "high"})).json()
    assert len(high) == 3
    assert (await op.get("/api/alarms/journal", params={"priority": "low"})).json() == []
    future = (await op.get("/api/alarms/journal", params={"from": "2100-01-01T00:00:00Z"})).json()
    assert future == []
    csv = await op.get("/api/alarms/journal.csv")
    assert csv.headers["content-type"].startswith("text/csv")
    assert csv.text.splitlines()[0].startswith("at_ns,key,priority")
    kpis = (await op.get("/api/alarms/kpis")).json()
    assert kpis["activations"] == 1 and kpis["acks"] == 1
    assert kpis["top_ten"] == [{"key": "safety.image_corrupt", "count": 1}]


@pytest.mark.parametrize(
    "path", ["/api/alarms/journal", "/api/alarms/journal.csv", "/api/alarms/kpis"]
)
async def test_a_time_past_what_the_journal_holds_is_a_422_naming_the_field(
    console: Console, path: str
) -> None:
    op = await console.as_user("viewer")
    # Nanoseconds since 1970 in 64 bits end in 2262.
    response = await op.get(
        path, params={"from": "2000-01-01T00:00:00Z", "to": "6120-10-06T02:13:37Z"}
    )

    assert response.status_code == 422
    assert response.json() == {"error": "to: give a time between 1678 and 2261", "field": "to"}
