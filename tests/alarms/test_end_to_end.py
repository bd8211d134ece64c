"""Alarms end to end: mock PLC fault → gateway → alarms → web → the operator's HTTP API; and a
latched alarm across a killed alarm service and a restarted cell."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from cell import Settings
from cell.audit import ledger_paths, search
from tests.conftest import RunningCell, start_cell, wait_for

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


# ---------------------------------------------------------------------- across restarts

# What an operator sees of an alarm that must survive a restart unchanged.
_KEPT = ("state", "latched", "first_out", "since", "text", "priority", "silenced")


def _alarms_answering(client: httpx.Client) -> dict[str, dict[str, Any]] | None:
    """The alarm list, or None while the alarm service is not answering."""
    response = client.get("/api/alarms")
    if response.status_code != 200:
        return None
    return {alarm["key"]: alarm for alarm in response.json()}


def _estop_latched_with_only_the_console_reset_left(cell: RunningCell) -> dict[str, Any]:
    """Trip the e-stop, release it and press the physical reset; the latched alarm as shown."""
    _safe_again(cell)
    op = cell.client("op1", "op1-sim")
    assert cell.mockplc("inject", "estop").returncode == 0
    tripped = wait_for(lambda: _alarms(op).get(ESTOP), 5, what="the e-stop alarm")
    assert tripped["state"] == "unack_active" and tripped["latched"]
    _safe_again(cell)  # e-stop released and the physical reset pressed: the cell is safe
    standing: dict[str, Any] = _alarms(op)[ESTOP]
    assert {k: standing[k] for k in _KEPT} == {k: tripped[k] for k in _KEPT}
    return standing


def _reset_answered(op: httpx.Client) -> httpx.Response | None:
    """The console reset's answer; None while the restarted service has not read the cell yet
    (until then it cannot tell whether the cause is gone, and says so with a 503)."""
    response = op.post(f"/api/alarms/{ESTOP}/reset", json={"comment": "inspected"})
    return None if response.status_code == 503 else response


def _reset_from_the_console(cell: RunningCell, expect_state: str) -> None:
    op = cell.client("op1", "op1-sim")
    assert op.post("/api/seat/take").status_code == 200
    reset = wait_for(lambda: _reset_answered(op), 5, interval_s=0.1, what="the reset answered")
    assert reset.status_code == 200, reset.text
    alarm = reset.json()["alarm"]
    assert (alarm["state"] if alarm else "normal") == expect_state
    if expect_state == "returned_unack":
        assert op.post(f"/api/alarms/{ESTOP}/ack", json={}).status_code == 200
    assert op.post("/api/seat/release").status_code == 200
    assert ESTOP not in _alarms(op)


def _estop_events(cell: RunningCell) -> list[str]:
    return [e["event"] for e in _journal(cell.client("op1", "op1-sim"), ESTOP)]


def test_a_latched_estop_survives_a_killed_alarm_service(running_cell: RunningCell) -> None:
    before = _estop_latched_with_only_the_console_reset_left(running_cell)
    alarms = running_cell.run_info()["services"]["alarms"]  # type: ignore[index]
    os.kill(alarms["pid"], signal.SIGKILL)

    wait_for(
        lambda: running_cell.run_info()["services"]["alarms"]["generation"] == 2,  # type: ignore[index]
        30,
        interval_s=0.1,
        what="the launcher restarting the alarm service",
    )
    op = running_cell.client("op1", "op1-sim")
    after = wait_for(lambda: _alarms_answering(op), 10, what="the alarm service answering")
    assert ESTOP in after, "the latched e-stop alarm is gone after the restart"
    assert {k: after[ESTOP][k] for k in _KEPT} == {k: before[k] for k in _KEPT}
    assert after[ESTOP]["state"] == "unack_active" and after[ESTOP]["latched"]
    # One activation, carried over by a row of its own; nothing doubled.
    assert _estop_events(running_cell).count("activate") == 1
    assert _estop_events(running_cell)[-1] == "restored"

    _reset_from_the_console(running_cell, expect_state="returned_unack")


@pytest.mark.timeout(240)  # two starts and stops of a whole cell (each start 10-20 s on CI)
def test_a_latched_estop_survives_a_restart_of_the_whole_cell(
    sim_settings: Settings, tmp_path: Path
) -> None:
    with start_cell(sim_settings, tmp_path / "first-run.log") as cell:
        _estop_latched_with_only_the_console_reset_left(cell)
        op = cell.client("op1", "op1-sim")
        assert op.post(f"/api/alarms/{ESTOP}/ack", json={"comment": "seen"}).status_code == 200
        before = _alarms(op)[ESTOP]
        assert before["state"] == "ack_active" and before["latched"]

    with start_cell(sim_settings, tmp_path / "second-run.log") as cell:
        after = wait_for(
            lambda: _alarms(cell.client("op1", "op1-sim")).get(ESTOP), 5, what="the e-stop alarm"
        )
        assert {k: after[k] for k in _KEPT} == {k: before[k] for k in _KEPT}
        assert _estop_events(cell).count("activate") == 1
        _reset_from_the_console(cell, expect_state="normal")
