"""The password limits against a real `cell run --sim`: a flood of failed logins for a
supervisor's name, sent by anyone to the console's login page, holds back the flooding address
only: it does not keep that supervisor, already logged in, from revoking the lease in force."""

from __future__ import annotations

from typing import Any

import httpx
import pytest

from cell.audit import ledger_paths, search
from tests.conftest import RunningCell, wait_for
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(180)

ROBOT_MODE = 20  # register; 3 running, 2 idle
RUNNING, IDLE = 3, 2
FLOOD = 200


def _lease_for(client: httpx.Client, approval_id: str) -> Any:
    response = client.get("/api/leases")
    assert response.status_code == 200, response.text
    mine = [lease for lease in response.json() if lease["approval_id"] == approval_id]
    return mine[0] if mine else None


def _pending_for(client: httpx.Client, job_id: str) -> Any:
    response = client.get("/api/approvals", params={"state": "pending"})
    assert response.status_code == 200, response.text
    mine = [approval for approval in response.json() if approval["job_id"] == job_id]
    return mine[0] if mine else None


def _safe(cell: RunningCell) -> bool:
    safety = cell.status()["safety"]
    assert isinstance(safety, dict)
    return bool(safety["ok"])


def test_a_login_flood_for_a_supervisors_name_does_not_stop_their_revocation(
    running_cell: RunningCell,
) -> None:
    mock = MockPlc(
        running_cell.settings.mockplc_control, "127.0.0.1", running_cell.settings.plc_port
    )
    wait_for(lambda: _safe(running_cell), 10, what="safe")
    # Everyone logs in before the flood: afterwards this address may not log in for a while.
    sup1 = running_cell.client("sup1", "sup1-sim")
    op1, op2 = running_cell.client("op1", "op1-sim"), running_cell.client("op2", "op2-sim")

    # Program 5 runs 5 s cycles: ten runs keep the lease in force well past the flood.
    created = op1.post(
        "/api/jobs", json={"id": "J-FLOOD", "program": 5, "runs_planned": 10, "start": True}
    )
    assert created.status_code == 201, created.text
    approval = wait_for(lambda: _pending_for(op1, "J-FLOOD"), 10, what="a pending approval")
    assert op2.post("/api/seat/take").status_code == 200
    signed = op2.post(f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"})
    assert signed.status_code == 200, signed.text
    lease = wait_for(lambda: _lease_for(sup1, approval["id"]), 10, what="a lease in force")
    wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == RUNNING, 10, what="robot running")

    # Anyone at the login page, without an account, guesses sup1's password.
    with httpx.Client(base_url=running_cell.base_url, timeout=10.0) as stranger:
        answers = [
            stranger.post(
                "/api/session", json={"username": "sup1", "password": f"guess-{n}"}
            ).status_code
            for n in range(FLOOD)
        ]
    # 401 for a wrong password (each a little later than the one before), 429 once the
    # identity service locked the address after five.
    assert len(answers) == FLOOD and set(answers) <= {401, 429}, set(answers)
    assert answers.count(401) == 5 and answers.count(429) == FLOOD - 5
    login_failures = [
        record.parameters["reason"]
        for record in search(ledger_paths(running_cell.settings.state_dir).db, limit=100_000)
        if record.action == "identity.login_failed" and record.person == "sup1"
    ]
    assert len(login_failures) == FLOOD, "every attempt is in the ledger"
    assert login_failures.count("locked") == FLOOD - 5, "the flood's address was locked"
    assert _lease_for(sup1, approval["id"]) is not None, "the lease is still in force"

    revoked = sup1.post(
        f"/api/leases/{lease['id']}/revoke",
        json={"password": "sup1-sim", "comment": "revoked during a login flood"},
    )
    assert revoked.status_code == 200, revoked.text
    assert revoked.json()["revoked"] is True
    wait_for(lambda: _lease_for(sup1, approval["id"]) is None, 5, what="the lease gone")
    wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] == IDLE, 10, what="robot stopped")
    records = search(ledger_paths(running_cell.settings.state_dir).db, limit=100_000)
    revocations = [r for r in records if r.action == "approval.lease_revoke"]
    assert [r.person for r in revocations] == ["sup1"]
