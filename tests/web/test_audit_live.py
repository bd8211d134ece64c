"""The audit API of a real `cell run --sim`, as an auditor uses it: who did what, when.

Every process is real: op1's login and job go through the identity and jobs services into the
ledger (`cell.audit`), and a viewer reads them back through the console's AuditReader grant.
"""

from __future__ import annotations

import csv
import io
import sqlite3
from typing import Any

import httpx
import pytest

from cell.audit import ledger_paths
from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(180)

JOB_ID = "AUD-1"


def _entries(client: httpx.Client, **params: str | int) -> list[dict[str, Any]]:
    response = client.get("/api/audit", params=params)
    assert response.status_code == 200, response.text
    return list(response.json())


def _one(client: httpx.Client, **params: str | int) -> dict[str, Any] | None:
    found = _entries(client, **params)
    return found[0] if found else None


def _create_job(cell: RunningCell, job_id: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """op1 logs in and stores a job; the ledger's entries of the login and the store."""
    op1 = cell.client("op1", "op1-sim")
    created = op1.post("/api/jobs", json={"id": job_id, "program": 2, "runs_planned": 1})
    assert created.status_code == 201, created.text
    viewer = cell.client()
    # The jobs service queues its ledger entries; they land a moment later.
    store = wait_for(
        lambda: next(
            (
                e
                for e in _entries(viewer, person="op1", action="job.store")
                if e["parameters"].get("job_order_id") == job_id
            ),
            None,
        ),
        10,
        what=f"the ledger entry of storing {job_id}",
    )
    login = _one(viewer, person="op1", action="identity.login", to=store["time"])
    assert login is not None
    return login, store


@pytest.fixture(scope="module")
def op1_job(shared_cell: RunningCell) -> tuple[dict[str, Any], dict[str, Any]]:
    """The entries of op1's login and of the job op1 stored, on the module's cell."""
    return _create_job(shared_cell, JOB_ID)


def test_a_search_by_person_finds_what_they_did(
    shared_cell: RunningCell, op1_job: tuple[dict[str, Any], dict[str, Any]]
) -> None:
    login, store = op1_job
    viewer = shared_cell.client()

    found = _entries(viewer, person="op1")

    assert {e["action"] for e in found} >= {"identity.login", "job.store"}
    assert {e["person"] for e in found} == {"op1"}
    assert [e["seq"] for e in found] == sorted((e["seq"] for e in found), reverse=True)
    assert login["source"] == "cell.approval"
    assert login["result"] == "ok"
    assert store["source"] == "jobs"
    assert store["parameters"]["job_order_id"] == JOB_ID
    assert store["parameters"]["program"] == 2
    assert store["time"] > login["time"]


def test_the_time_and_action_filters_narrow_the_search(
    shared_cell: RunningCell, op1_job: tuple[dict[str, Any], dict[str, Any]]
) -> None:
    login, store = op1_job
    viewer = shared_cell.client()

    jobs_only = _entries(viewer, person="op1", action="job.")
    since_store = _entries(viewer, person="op1", **{"from": store["time"]})
    before_store = _entries(viewer, person="op1", to=store["time"])
    window = _entries(viewer, person="op1", **{"from": login["time"], "to": store["time"]})

    assert jobs_only and all(e["action"].startswith("job.") for e in jobs_only)
    assert store["seq"] in [e["seq"] for e in jobs_only]
    assert login["seq"] not in [e["seq"] for e in jobs_only]
    assert store["seq"] in [e["seq"] for e in since_store]
    assert login["seq"] not in [e["seq"] for e in since_store]
    assert login["seq"] in [e["seq"] for e in before_store]
    assert store["seq"] not in [e["seq"] for e in before_store]
    assert [e["seq"] for e in window] == [login["seq"]]
    assert len(_entries(viewer, limit=1)) == 1


def test_verify_says_intact_with_the_entry_count_and_is_recorded(
    shared_cell: RunningCell, op1_job: tuple[dict[str, Any], dict[str, Any]]
) -> None:
    _, store = op1_job
    viewer = shared_cell.client()

    response = viewer.post("/api/audit/verify")

    assert response.status_code == 200, response.text
    verdict = response.json()
    assert verdict["ok"] is True
    assert verdict["first_bad_seq"] is None
    assert verdict["reason"] == "ok"
    assert verdict["entries"] >= store["seq"]
    recorded = _one(viewer, person="viewer", action="ledger.verify", source="web")
    assert recorded is not None
    assert recorded["result"] == "ok"
    assert recorded["parameters"]["entries"] == verdict["entries"]


def test_the_csv_export_has_a_header_and_neutralises_formulas(shared_cell: RunningCell) -> None:
    # A failed login records the name that was typed: the kind of text an attacker controls.
    with httpx.Client(base_url=shared_cell.base_url, timeout=5.0) as anonymous:
        for name in ("=1+2", "@sum(1)"):
            refused = anonymous.post("/api/session", json={"username": name, "password": "x"})
            assert refused.status_code in (401, 403), refused.text
    viewer = shared_cell.client()
    wait_for(
        lambda: len(_entries(viewer, action="identity.login_failed", person="@sum(1)")) == 1,
        10,
        what="the failed logins in the ledger",
    )

    response = viewer.get("/api/audit/export.csv", params={"action": "identity.login_failed"})

    assert response.status_code == 200
    assert response.headers["content-disposition"].startswith("attachment; filename=")
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert list(rows[0]) == [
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
    people = {row["person"] for row in rows}
    assert {"'=1+2", "'@sum(1)"} <= people
    assert not any(cell[:1] in "=+-@" for row in rows for cell in row.values() if cell)


def test_the_json_export_is_the_same_search(
    shared_cell: RunningCell, op1_job: tuple[dict[str, Any], dict[str, Any]]
) -> None:
    _, store = op1_job
    viewer = shared_cell.client()
    params = {"person": "op1", "to": store["time"], "limit": 50}

    exported = viewer.get("/api/audit/export.json", params=params)

    assert exported.status_code == 200
    assert exported.headers["content-disposition"].endswith('.json"')
    assert exported.json() == _entries(viewer, **params)


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"limit": 0}, "limit"),
        ({"limit": 1001}, "limit"),
        ({"from": "last tuesday"}, "from"),
        ({"to": "2026-01-31T14:00:00"}, "to"),
    ],
)
def test_bad_parameters_are_refused_naming_the_field(
    shared_cell: RunningCell, params: dict[str, str | int], field: str
) -> None:
    response = shared_cell.client().get("/api/audit", params=params)

    assert response.status_code == 422
    assert response.json()["field"] == field
    assert response.json()["error"].startswith(f"{field}: ")


def test_without_a_session_the_ledger_is_not_shown(shared_cell: RunningCell) -> None:
    with httpx.Client(base_url=shared_cell.base_url, timeout=5.0) as anonymous:
        for method, path in (
            ("GET", "/api/audit"),
            ("POST", "/api/audit/verify"),
            ("GET", "/api/audit/export.csv"),
            ("GET", "/api/audit/export.json"),
        ):
            response = anonymous.request(method, path)
            assert response.status_code == 401, (method, path, response.text)
            assert "seq" not in response.text


def test_verify_names_the_entry_someone_edited_in_the_database(
    running_cell: RunningCell,
) -> None:
    _, store = _create_job(running_cell, "AUD-2")
    # What an insider with file access would do: drop the guard trigger and rewrite history.
    with sqlite3.connect(ledger_paths(running_cell.settings.state_dir).db) as db:
        db.execute("DROP TRIGGER IF EXISTS ledger_no_update")
        db.execute("UPDATE ledger SET person = 'mallory' WHERE seq = ?", (store["seq"],))
    viewer = running_cell.client()

    response = viewer.post("/api/audit/verify")

    assert response.status_code == 200, response.text
    verdict = response.json()
    assert verdict["ok"] is False
    assert verdict["first_bad_seq"] == store["seq"]
    assert "mac" in verdict["reason"]
    recorded = _one(viewer, person="viewer", action="ledger.verify")
    assert recorded is not None
    assert recorded["result"] == "failed"
    assert recorded["parameters"]["first_bad_seq"] == store["seq"]
