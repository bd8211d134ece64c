"""Alarms end to end: mock PLC fault → gateway → alarms → web → the operator's HTTP API."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from cell.audit import ledger_paths, search
from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(120)
ESTOP = "safety.estop"
DOOR = "safety.guard_door_open"
LINK = "safety.link_down"


def _alarms(client: httpx.Client) -> dict[str, dict[str, Any]]:
    response = client.get("/api/alarms")
    assert response.status_code == 200, response.text
    return {alarm["key"]: alarm for alarm in response.json()}


def _journal(client: httpx.Client, key: str) -> list[dict[str, Any]]:
    response = client.get("/api/alarms/journal", params={"key": key})
    assert response.status_code == 200, response.text
    return list(response.json())


def _safe_again(cell: RunningCell) -> None:
    assert cell.mockplc("clear", "--all").returncode == 0

    def safe() -> bool:
        status = cell.status()
        if status["safety"]["ok"]:
            return True
        if set(status["safety"]["reasons"]) <= {"safety_reset_required", "safe_outputs_off"}:
            cell.mockplc("inject", "safety-reset")
        return False

    wait_for(safe, 10, interval_s=0.1, what="the cell safe again")


def test_estop_is_critical_latched_first_out_and_needs_a_reset(shared_cell: RunningCell) -> None:
    _safe_again(shared_cell)
    op = shared_cell.client("op1", "op1-sim")
    viewer = shared_cell.client("viewer", "viewer-sim")
    time.sleep(2.1)  # past any start-up cascade, so this trip starts its own
    assert shared_cell.mockplc("inject", "estop").returncode == 0
    alarms = wait_for(lambda: _alarms(op) if ESTOP in _alarms(op) else None, 5, what="e-stop")
    estop = alarms[ESTOP]
    assert (estop["priority"], estop["latched"], estop["first_out"]) == ("critical", True, True)
    assert estop["state"] == "unack_active" and estop["action"]
    assert next(iter(alarms)) == ESTOP, "the first-out critical alarm leads the list"
    assert not any(a["first_out"] for key, a in alarms.items() if key != ESTOP)

    refused = viewer.post(f"/api/alarms/{ESTOP}/ack", json={})
    assert refused.status_code == 403
    # Resets lead back towards motion: they need the console's control seat.
    assert op.post(f"/api/alarms/{ESTOP}/reset", json={}).status_code == 409
    assert op.post("/api/seat/take").status_code == 200
    present = op.post(f"/api/alarms/{ESTOP}/reset", json={"comment": "too early"})
    assert present.status_code == 409 and present.json()["refusal"] == "condition_present"

    _safe_again(shared_cell)
    still = _alarms(op)[ESTOP]
    assert still["latched"] and still["state"] == "unack_active", "a latched alarm waits"
    done = op.post(f"/api/alarms/{ESTOP}/reset", json={"comment": "cell inspected"})
    assert op.post("/api/seat/release").status_code == 200
    assert done.status_code == 200, done.text
    assert done.json()["alarm"]["state"] == "returned_unack"
    assert op.post(f"/api/alarms/{ESTOP}/ack", json={}).status_code == 200
    assert ESTOP not in _alarms(op)
    reset = [e for e in _journal(op, ESTOP) if e["event"] == "reset"]
    assert [(e["person"], e["comment"]) for e in reset] == [("op1", "cell inspected")]
    ledger = search(ledger_paths(shared_cell.settings.state_dir).db, action_prefix="alarm.")
    assert [(r.action, r.person) for r in ledger][-3:] == [
        ("alarm.reset", "op1"),
        ("alarm.reset", "op1"),
        ("alarm.ack", "op1"),
    ]


def test_a_chattering_door_gives_a_handful_of_activations(shared_cell: RunningCell) -> None:
    _safe_again(shared_cell)
    op = shared_cell.client("op1", "op1-sim")
    before = len([e for e in _journal(op, DOOR) if e["event"] == "activate"])
    started = time.monotonic()
    assert shared_cell.mockplc("inject", "chatter", "door", "20").returncode == 0
    wait_for(
        lambda: _alarms(op).get(DOOR, {}).get("chattering"), 5, what="the door flagged chattering"
    )
    time.sleep(max(0.0, 30.0 - (time.monotonic() - started)))  # 20 Hz for 30 s, as specified
    _safe_again(shared_cell)
    activations = [e for e in _journal(op, DOOR) if e["event"] == "activate"][before:]
    assert 1 <= len(activations) <= 3, activations
    assert any(e["event"] == "chattering" for e in _journal(op, DOOR))
    # The door's off-delay (1 s) must pass before the cause counts as gone.
    assert op.post("/api/seat/take").status_code == 200
    wait_for(
        lambda: (
            op.post(f"/api/alarms/{DOOR}/reset", json={"comment": "switch ok"}).status_code == 200
        ),
        5,
        interval_s=0.2,
        what="the door reset accepted",
    )
    assert op.post("/api/seat/release").status_code == 200


def test_a_dropped_link_raises_the_link_alarm_and_returns(shared_cell: RunningCell) -> None:
    _safe_again(shared_cell)
    op = shared_cell.client("op1", "op1-sim")
    log = Path(shared_cell.settings.state_dir) / "logs" / "alarms.jsonl"
    lines_before = len(log.read_text().splitlines()) if log.exists() else 0
    assert shared_cell.mockplc("inject", "drop-link").returncode == 0
    link = wait_for(lambda: _alarms(op).get(LINK), 8, what="the link alarm")
    assert link["priority"] == "high" and not link["latched"]
    time.sleep(1)
    _safe_again(shared_cell)
    returned = wait_for(
        lambda: _alarms(op).get(LINK, {}).get("state") == "returned_unack" or None,
        8,
        what="the link alarm returned",
    )
    assert returned
    assert op.post(f"/api/alarms/{LINK}/ack", json={"comment": "cable"}).status_code == 200
    assert LINK not in _alarms(op)
    events = [e["event"] for e in _journal(op, LINK)][-4:]
    assert events[-3:] == ["activate", "clear", "ack"] or events[-4:-1] == [
        "activate",
        "first_out",
        "clear",
    ]
    lines_after = len(log.read_text().splitlines()) if log.exists() else 0
    assert lines_after - lines_before < 20, "no log flood from the alarms service"
