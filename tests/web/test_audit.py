"""`/api/audit` on an in-memory ledger: what the filters accept, one verification at a time, who
asked for it in the ledger, and an export a spreadsheet cannot run.

The live ledger of a real cell is in `test_audit_live.py`; these check what is hard to make
happen there (a verification still running when the second one comes in)."""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import io
import secrets
from collections.abc import AsyncIterator

import httpx
import pytest
from fastapi import FastAPI

from cell._audittypes import AuditQuery, AuditRecord, AuditVerdict
from cell._types import AuditEntryDraft
from tests.web.web_support import Feeds, LoggedIn, Services, log_in
from web import create_app

# 2023-11-14T22:13:20Z and on, one entry a second.
T0_NS = 1_700_000_000_000_000_000
S_NS = 1_000_000_000


class FakeLedger:
    """The ledger reader's contract in memory: filters like the ledger service, newest first."""

    def __init__(self, records: list[AuditRecord]) -> None:
        self.records = records
        self.queries: list[AuditQuery] = []
        self.release = asyncio.Event()
        self.release.set()
        self.started = asyncio.Event()

    async def search(self, query: AuditQuery) -> list[AuditRecord]:
        """The newest `limit` records that match every filter."""
        self.queries.append(query)
        found = [
            r
            for r in self.records
            if (not query.from_ns or r.time_ns >= query.from_ns)
            and (not query.to_ns or r.time_ns < query.to_ns)
            and (not query.person or r.person == query.person)
            and r.action.startswith(query.action_prefix)
            and (not query.source or r.source == query.source)
        ]
        return sorted(found, key=lambda r: -r.seq)[: query.limit]

    async def verify(self) -> AuditVerdict:
        """Intact, once `release` is set."""
        self.started.set()
        await self.release.wait()
        return AuditVerdict(ok=True, entries=len(self.records), first_bad_seq=None, reason="ok")


def _record(seq: int, action: str, person: str, **parameters: object) -> AuditRecord:
    return AuditRecord(
        seq=seq,
        time_ns=T0_NS + seq * S_NS + 123_456_789,
        source="jobs" if action.startswith("job.") else "cell.approval",
        action=action,
        person=person,
        parameters=parameters,
        result="ok",
        cell_mode="auto",
        safety_revision=7,
        approval_id="A-9" if action == "job.start" else "",
    )


_READS = ("/api/audit", "/api/audit/export.csv", "/api/audit/export.json")


@pytest.fixture
def ledger() -> FakeLedger:
    """Five entries: two logins, a job stored and started, and a login by a spreadsheet trick."""
    return FakeLedger(
        [
            _record(1, "identity.login", "op1", terminal="10.0.0.5"),
            _record(2, "job.store", "op1", job_order_id="J-1"),
            _record(3, "identity.login", "op2"),
            _record(4, "job.start", "op2", job_order_id="J-1"),
            _record(5, "identity.login_failed", "=HYPERLINK(1)", reason="unknown_user"),
        ]
    )


@pytest.fixture
def app(
    feeds: Feeds, services: Services, ledger: FakeLedger, recorded: list[AuditEntryDraft]
) -> FastAPI:
    """The console on the fakes, with the in-memory ledger and a recorder that keeps entries."""

    async def record(draft: AuditEntryDraft) -> int:
        recorded.append(draft)
        return len(ledger.records) + len(recorded)

    return create_app(
        safety=feeds.safety,
        cell=feeds.cell,
        sim=True,
        identity=services.identity,
        approvals=services.desk,
        jobs=services.jobs,
        alarms=services.alarms,
        audit=ledger,
        record=record,
        secret=secrets.token_bytes(32),
        clock=services.clock,
    )


@pytest.fixture
async def auditor(client: httpx.AsyncClient) -> AsyncIterator[LoggedIn]:
    """A viewer account, which is how an auditor reads."""
    yield await log_in(client, "viewer")


async def test_a_search_answers_the_entries_newest_first_with_their_details(
    auditor: LoggedIn,
) -> None:
    response = await auditor.get("/api/audit", params={"person": "op2"})

    assert response.status_code == 200, response.text
    assert response.json() == [
        {
            "seq": 4,
            "time": "2023-11-14T22:13:24.123456Z",
            "source": "jobs",
            "person": "op2",
            "action": "job.start",
            "parameters": {"job_order_id": "J-1"},
            "result": "ok",
            "cell_mode": "auto",
            "safety_revision": 7,
            "approval_id": "A-9",
        },
        {
            "seq": 3,
            "time": "2023-11-14T22:13:23.123456Z",
            "source": "cell.approval",
            "person": "op2",
            "action": "identity.login",
            "parameters": {},
            "result": "ok",
            "cell_mode": "auto",
            "safety_revision": 7,
            "approval_id": None,
        },
    ]


async def test_paging_with_the_oldest_time_shown_gives_the_next_older_entries(
    auditor: LoggedIn,
) -> None:
    first = (await auditor.get("/api/audit", params={"limit": 2})).json()
    older = await auditor.get("/api/audit", params={"limit": 2, "to": first[-1]["time"]})

    assert [e["seq"] for e in first] == [5, 4]
    assert [e["seq"] for e in older.json()] == [3, 2]


async def test_a_time_with_its_offset_bounds_the_search(auditor: LoggedIn) -> None:
    # Entry 2 is at 22:13:22.123 UTC, which is 23:13:22.123 in +01:00.
    response = await auditor.get(
        "/api/audit", params={"from": "2023-11-14T23:13:22+01:00", "to": "2023-11-14T22:13:24Z"}
    )

    assert [e["seq"] for e in response.json()] == [3, 2]


@pytest.mark.parametrize(
    ("params", "field", "words"),
    [
        ({"limit": 0}, "limit", "greater than or equal to 1"),
        ({"limit": 1001}, "limit", "less than or equal to 1000"),
        ({"from": "yesterday"}, "from", "datetime"),
        ({"to": "2023-11-14T22:13:24"}, "to", "UTC offset"),
        ({"from": "2023-11-14T22:13:24Z", "to": "2023-11-14T22:13:20Z"}, "to", "later than from"),
        ({"person": "x" * 201}, "person", "at most 200"),
        # Beyond what an Int64 of nanoseconds holds (found by the Schemathesis run).
        ({"from": "6120-10-06T02:13:37Z"}, "from", "between 1678 and 2261"),
    ],
)
async def test_a_bad_filter_is_refused_naming_its_field(
    auditor: LoggedIn, ledger: FakeLedger, params: dict[str, object], field: str, words: str
) -> None:
    # The exports take the same filters; only their limit goes higher (see the test below).
    paths = ["/api/audit"] if params == {"limit": 1001} else list(_READS)
    for path in paths:
        response = await auditor.get(path, params=params)

        assert response.status_code == 422, (path, response.text)
        assert response.json()["field"] == field
        assert words in response.json()["error"]
    assert ledger.queries == []


async def test_an_export_may_ask_for_up_to_5000_entries(
    auditor: LoggedIn, ledger: FakeLedger
) -> None:
    for path in _READS[1:]:
        assert (await auditor.get(path, params={"limit": 5000})).status_code == 200
        refused = await auditor.get(path, params={"limit": 5001})
        assert refused.status_code == 422
        assert refused.json()["field"] == "limit"
    assert [q.limit for q in ledger.queries] == [5000, 5000]


async def test_a_second_verification_while_one_runs_is_refused_with_409(
    auditor: LoggedIn, ledger: FakeLedger, recorded: list[AuditEntryDraft]
) -> None:
    ledger.release.clear()
    first = asyncio.create_task(auditor.post("/api/audit/verify"))
    async with asyncio.timeout(5):
        await ledger.started.wait()

    second = await auditor.post("/api/audit/verify")
    ledger.release.set()
    done = await first
    third = await auditor.post("/api/audit/verify")

    assert second.status_code == 409
    assert "already running" in second.json()["error"]
    assert done.json() == {"ok": True, "entries": 5, "first_bad_seq": None, "reason": "ok"}
    assert third.status_code == 200
    assert [(d.action, d.person, d.result) for d in recorded] == [
        ("ledger.verify", "viewer", "ok"),
        ("ledger.verify", "viewer", "ok"),
    ]
    assert recorded[0].parameters["entries"] == 5


async def test_the_csv_export_has_a_header_and_no_cell_a_spreadsheet_would_run(
    auditor: LoggedIn,
) -> None:
    response = await auditor.get("/api/audit/export.csv", params={"action": "identity."})

    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/csv")
    disposition = response.headers["content-disposition"]
    assert disposition.startswith('attachment; filename="audit-ledger-')
    assert disposition.endswith('.csv"')
    rows = list(csv.reader(io.StringIO(response.text)))
    assert rows[0] == [
        "seq",
        "time",
        "source",
        "person",
        "action",
        "parameters",
        "result",
        "cell_mode",
        "safety_revision",
        "approval_id",
    ]
    assert [row[0] for row in rows[1:]] == ["5", "3", "1"]
    assert rows[1][3] == "'=HYPERLINK(1)"
    assert rows[1][5] == '{"reason": "unknown_user"}'


async def test_the_json_export_is_the_search_as_a_file(auditor: LoggedIn) -> None:
    search = await auditor.get("/api/audit", params={"person": "op1"})
    export = await auditor.get("/api/audit/export.json", params={"person": "op1"})

    assert export.headers["content-disposition"].endswith('.json"')
    assert export.json() == search.json()


async def test_without_a_session_every_audit_route_answers_401(client: httpx.AsyncClient) -> None:
    for method, path in (
        ("GET", "/api/audit"),
        ("POST", "/api/audit/verify"),
        ("GET", "/api/audit/export.csv"),
        ("GET", "/api/audit/export.json"),
    ):
        response = await client.request(method, path)
        assert response.status_code == 401, (method, path)


async def test_a_console_without_the_ledger_says_the_audit_service_is_unavailable(
    feeds: Feeds, services: Services
) -> None:
    app = create_app(
        safety=feeds.safety,
        cell=feeds.cell,
        sim=True,
        identity=services.identity,
        approvals=services.desk,
        jobs=services.jobs,
        secret=secrets.token_bytes(32),
        clock=services.clock,
    )
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://console") as client:
        viewer = await log_in(client, "viewer")
        response = await viewer.get("/api/audit")

    assert response.status_code == 503
    assert response.json() == {"error": "the audit service is unavailable, try again"}


async def test_an_export_says_whether_older_entries_were_left_out(
    auditor: LoggedIn, ledger: FakeLedger
) -> None:
    whole = await auditor.get("/api/audit/export.json")
    assert whole.headers["x-audit-entries"] == "5"
    assert whole.headers["x-audit-complete"] == "true"

    newest = await auditor.get("/api/audit/export.csv", params={"limit": 3})
    assert newest.headers["x-audit-entries"] == "3"
    assert newest.headers["x-audit-complete"] == "false"
    # Exactly as many as match: nothing was left out.
    logins = await auditor.get(
        "/api/audit/export.json", params={"limit": 3, "action": "identity.login"}
    )
    assert len(logins.json()) == 3
    assert logins.headers["x-audit-complete"] == "true"

    # Two entries at the same time, the limit taking only one: the other is not lost silently.
    twin = dataclasses.replace(ledger.records[0], seq=6, action="job.store")
    ledger.records.append(dataclasses.replace(twin, time_ns=ledger.records[0].time_ns))
    ledger.records[0] = dataclasses.replace(ledger.records[0], action="job.store")
    same_time = await auditor.get(
        "/api/audit/export.json", params={"limit": 2, "action": "job.store"}
    )
    assert len(same_time.json()) == 2
    assert same_time.headers["x-audit-complete"] == "false"
