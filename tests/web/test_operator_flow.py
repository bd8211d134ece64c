"""The operator flow over the HTTP API of a real `cell run --sim`, as an integrator scripts it.

Every process is real: web → jobs → approval → PLC gateway → mock PLC over Modbus TCP, and the
ledger is read back at the end, against the mock PLC's own journal of what it executed.
"""

from __future__ import annotations

import time
from typing import Any

import httpx
import pytest

from cell.audit import ledger_paths, search, verify
from tests.cell_flow import settled_cross_check, supervisor_commands
from tests.conftest import RunningCell, wait_for
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(180)
# Where a command leaves its mark, none of which may change before the approval: PROG_REQ, CMD,
# CMD_SEQ, SPEED_OVERRIDE_PCT (not 100, the heartbeat, written all the time); ACTIVE_PROGRAM and
# PROG_SEL_ACK.
_COMMAND_REGISTERS = (101, 4)
_SELECTION_REGISTERS = (22, 2)


@pytest.fixture(params=["modbus", "opcua"])
def plc_protocol(request: pytest.FixtureRequest) -> str:
    """Every test here runs on both PLC links (the OPC UA one is the issue's must-hold)."""
    return str(request.param)


def _job(client: httpx.Client, job_id: str) -> dict[str, Any]:
    response = client.get(f"/api/jobs/{job_id}")
    assert response.status_code == 200, response.text
    return dict(response.json())


def _job_where(client: httpx.Client, job_id: str, state: str, substate: str | None = None) -> Any:
    job = _job(client, job_id)
    if job["state"] == state and (substate is None or job["substate"] == substate):
        return job
    return None


def _pending_for(client: httpx.Client, job_id: str) -> Any:
    response = client.get("/api/approvals", params={"state": "pending"})
    assert response.status_code == 200, response.text
    mine = [a for a in response.json() if a["job_id"] == job_id]
    return mine[0] if mine else None


def _mock(cell: RunningCell) -> MockPlc:
    return MockPlc(cell.settings.mockplc_control, "127.0.0.1", cell.settings.plc_port)


def _take_seat(client: httpx.Client) -> None:
    # Signing and resuming need the control seat; the other person gives it up first.
    taken = client.post("/api/seat/take")
    assert taken.status_code == 200, taken.text


def _release_seat(client: httpx.Client) -> None:
    assert client.post("/api/seat/release").status_code == 200


def _ledger(cell: RunningCell) -> list[Any]:
    return search(ledger_paths(cell.settings.state_dir).db, limit=100_000)


def _latched(client: httpx.Client, key: str) -> bool:
    return any(a["key"] == key and a["latched"] for a in client.get("/api/alarms").json())


def _command_image(mock: MockPlc) -> list[int]:
    return mock.registers(*_COMMAND_REGISTERS) + mock.registers(*_SELECTION_REGISTERS)


def _commands_but_stops(mock: MockPlc) -> list[dict[str, object]]:
    # The cell is this test's own, so its whole journal is this job's.
    return [e for e in mock.journal(since=0) if e["command_name"] != "STOP"]


def _assert_journal_agrees(cell: RunningCell) -> list[dict[str, Any]]:
    """The mock's journal of supervisor commands against the ledger; the journal."""
    problems, journal = settled_cross_check(cell)
    print(
        f"\nthe mock executed {dict(supervisor_commands(journal))}; {len(problems)} disagreements"
    )
    assert not problems, "the mock's journal and the ledger disagree:\n" + "\n".join(problems)
    return [e for e in journal if e["source"] == "supervisor"]


def test_a_job_runs_only_after_a_second_person_signs(running_cell: RunningCell) -> None:
    op1, op2, viewer = (
        running_cell.client("op1", "op1-sim"),
        running_cell.client("op2", "op2-sim"),
        running_cell.client(),
    )
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="safe")
    created = op1.post(
        "/api/jobs", json={"id": "J-1", "program": 2, "runs_planned": 3, "start": True}
    )
    assert created.status_code == 201, created.text

    approval = wait_for(lambda: _pending_for(op1, "J-1"), 10, what="a pending approval")
    assert _job(op1, "J-1")["state"] == "AllowedToStart"
    assert _job(op1, "J-1")["substate"] == "Waiting"
    assert approval["requested_by"] == "op1"
    assert approval["requested_via"] == "web"
    assert approval["program"] == 2
    assert approval["safety_then"]["ok"] and approval["safety_now"]["ok"]
    mock = _mock(running_cell)
    untouched = _command_image(mock)
    assert _commands_but_stops(mock) == [], "nothing selected or started before the approval"

    unseated = op2.post(f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim"})
    assert unseated.status_code == 409, "approving needs the control seat"
    _take_seat(op1)
    own = op1.post(f"/api/approvals/{approval['id']}/approve", json={"password": "op1-sim"})
    assert own.status_code == 403
    assert "four-eyes" in own.json()["error"].lower() or "own request" in own.json()["error"]
    by_viewer = viewer.post(f"/api/approvals/{approval['id']}/approve", json={"password": "x"})
    assert by_viewer.status_code == 403
    _release_seat(op1)
    _take_seat(op2)
    wrong = op2.post(f"/api/approvals/{approval['id']}/approve", json={"password": "nope"})
    assert wrong.status_code == 403
    # Four refused signatures later, the PLC still has nothing from this job.
    assert _commands_but_stops(mock) == [], "nothing selected or started before the approval"
    assert _command_image(mock) == untouched, "no command register written before the approval"

    signed = op2.post(
        f"/api/approvals/{approval['id']}/approve", json={"password": "op2-sim", "comment": "ok"}
    )
    assert signed.status_code == 200, signed.text
    wait_for(lambda: _job_where(op1, "J-1", "Running"), 10, what="running")
    assert _mock(running_cell).registers(22, 1)[0] == 2  # ACTIVE_PROGRAM
    job = wait_for(lambda: _job_where(op1, "J-1", "Ended"), 30, interval_s=0.2, what="ended")
    assert job["result"] == "successful"
    assert job["runs_completed"] == 3
    plc_good, plc_bad = _mock(running_cell).registers(33, 2)
    assert (job["parts_good"], job["parts_bad"]) == (plc_good, plc_bad)
    assert job["parts_good"] + job["parts_bad"] == 3 * 4  # program 2 palletizes four a cycle

    records = _ledger(running_cell)
    by_action = {r.action for r in records}
    assert {
        "approval.request",
        "approval.approve",
        "approval.sign_refused",
        "web.denied",
    } <= by_action
    refused = [r for r in records if r.action == "approval.sign_refused"]
    assert {r.person for r in refused} >= {"op1", "op2"}
    starts = [r for r in records if r.action == "cell.command.start" and r.result == "accepted"]
    assert [r.approval_id for r in starts] == [approval["id"]]
    denied = {r.person: r.parameters["reason"] for r in records if r.action == "web.denied"}
    assert denied["viewer"].startswith("your roles (viewer) may not do this")
    assert denied["op2"].startswith("you do not hold the control seat")
    paths = ledger_paths(running_cell.settings.state_dir)
    assert verify(paths.db, paths.key).ok
    journal = _assert_journal_agrees(running_cell)
    selects_and_starts = [e for e in journal if e["command_name"] in ("SELECT_PROGRAM", "START")]
    assert [(e["command_name"], e["program"], e["result"]) for e in selects_and_starts] == [
        ("SELECT_PROGRAM", 2, "OK"),
        ("START", 2, "OK"),
    ]


def test_an_estop_suspends_the_job_and_resuming_needs_a_fresh_approval(
    running_cell: RunningCell,
) -> None:
    op1, op2 = running_cell.client("op1", "op1-sim"), running_cell.client("op2", "op2-sim")
    mock = _mock(running_cell)
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="safe")
    assert (
        op1.post(
            "/api/jobs", json={"id": "J-2", "program": 1, "runs_planned": 50, "start": True}
        ).status_code
        == 201
    )
    first = wait_for(lambda: _pending_for(op1, "J-2"), 10, what="approval")
    _take_seat(op2)
    assert (
        op2.post(f"/api/approvals/{first['id']}/approve", json={"password": "op2-sim"}).status_code
        == 200
    )
    wait_for(lambda: _job_where(op1, "J-2", "Running"), 10, what="running")

    mock.inject("estop")
    wait_for(lambda: _job_where(op1, "J-2", "Interrupted", "Suspended"), 5, what="suspended")
    seq = mock.registers(103, 1)[0]
    time.sleep(1.5)  # a window in which a wrong implementation would still send commands
    assert mock.registers(103, 1)[0] == seq, "a command was sent after the trip"
    assert not [
        lease for lease in op1.get("/api/leases").json() if lease["approval_id"] == first["id"]
    ]

    mock.clear("estop")
    mock.inject("safety-reset")
    wait_for(lambda: running_cell.status()["safety"]["ok"], 5, what="safe again")
    # The e-stop alarm stays latched until a person resets it, and no approval is asked before.
    reset = op2.post("/api/alarms/safety.estop/reset", json={"comment": "door checked"})
    assert reset.status_code == 200, reset.text
    wait_for(lambda: not _latched(op1, "safety.estop"), 5, what="the alarm reset")
    # Resuming needs the seat, which op2 holds; op2 hands it over when op1 asks.
    assert op1.post("/api/jobs/J-2/resume", json={"reason": "door checked"}).status_code == 409
    assert op1.post("/api/seat/request").status_code == 200
    assert op2.post("/api/seat/hand-over", json={"to": "op1"}).status_code == 200
    assert op1.post("/api/jobs/J-2/resume", json={"reason": "door checked"}).status_code == 200
    _release_seat(op1)
    _take_seat(op2)
    second = wait_for(lambda: _pending_for(op1, "J-2"), 10, what="a new approval")
    assert second["id"] != first["id"]
    assert second["action"] == "resume_after_trip"
    assert _job(op1, "J-2")["state"] != "Running"
    assert (
        op2.post(f"/api/approvals/{second['id']}/approve", json={"password": "op2-sim"}).status_code
        == 200
    )
    wait_for(lambda: _job_where(op1, "J-2", "Running"), 10, what="running again")

    # Stop needs no approval and does not wait.
    started = time.monotonic()
    stopped = op1.post("/api/jobs/J-2/stop", json={"reason": "end of shift"})
    assert stopped.status_code == 200, stopped.text
    assert time.monotonic() - started < 2.0
    job = wait_for(lambda: _job_where(op1, "J-2", "Ended"), 5, what="ended")
    assert job["result"] == "unsuccessful"
    wait_for(lambda: mock.registers(20, 1)[0] == 2, 5, what="robot idle")  # ROBOT_MODE idle
    # Two approvals, each selected and started once; the stop was ledgered too.
    executed = supervisor_commands(_assert_journal_agrees(running_cell))
    assert (executed["SELECT_PROGRAM"], executed["START"]) == (2, 2), executed
    assert executed["STOP"] >= 1, executed


def test_abort_works_at_once_for_the_second_operator(running_cell: RunningCell) -> None:
    op1, op2 = running_cell.client("op1", "op1-sim"), running_cell.client("op2", "op2-sim")
    mock = _mock(running_cell)
    wait_for(lambda: running_cell.status()["safety"]["ok"], 10, what="safe")
    assert (
        op1.post(
            "/api/jobs", json={"id": "J-3", "program": 1, "runs_planned": 50, "start": True}
        ).status_code
        == 201
    )
    pending = wait_for(lambda: _pending_for(op1, "J-3"), 10, what="approval")
    _take_seat(op2)
    assert (
        op2.post(
            f"/api/approvals/{pending['id']}/approve", json={"password": "op2-sim"}
        ).status_code
        == 200
    )
    wait_for(lambda: _job_where(op1, "J-3", "Running"), 10, what="running")
    aborted = op2.post("/api/jobs/J-3/abort", json={})
    assert aborted.status_code == 200, aborted.text
    assert wait_for(lambda: _job_where(op1, "J-3", "Aborted"), 5, what="aborted")
    wait_for(lambda: mock.registers(20, 1)[0] == 2, 5, what="robot idle")
    executed = supervisor_commands(_assert_journal_agrees(running_cell))
    assert (executed["SELECT_PROGRAM"], executed["START"]) == (1, 1), executed


# Refusing bad requests happens in the console and the jobs service; the PLC link plays no part.
@pytest.mark.parametrize("plc_protocol", ["modbus"])
def test_bad_requests_are_clear_and_change_nothing(running_cell: RunningCell) -> None:
    op1 = running_cell.client("op1", "op1-sim")
    before = op1.get("/api/jobs").json()
    cases = [
        ({"program": 2, "runs_planned": 3}, "id"),
        ({"id": "B-1", "program": 9, "runs_planned": 3}, "program"),
        ({"id": "B-2", "program": 2, "runs_planned": 0}, "runs_planned"),
        ({"id": "B-3", "program": 2, "runs_planned": -4}, "runs_planned"),
        ({"id": "B-4", "program": 2, "runs_planned": "three"}, "runs_planned"),
        ({"id": "x" * 10_000, "program": 2, "runs_planned": 3}, "id"),
    ]
    for body, field in cases:
        response = op1.post("/api/jobs", json=body)
        assert 400 <= response.status_code < 500, (body, response.text)
        assert response.json()["field"] == field, (body, response.json())
        assert "Traceback" not in response.text
    no_csrf = httpx.post(
        running_cell.base_url + "/api/jobs",
        json={"id": "B-5", "program": 2, "runs_planned": 3},
        cookies=op1.cookies,
    )
    assert no_csrf.status_code == 403
    assert op1.get("/api/jobs").json() == before
