"""Drives hold the cell, against a real `cell run --sim`: while a drive is faulted a start is
not asked for and a pending run is not approved; a drive heartbeat lost mid-cycle stops the robot
(the mock's registers) and suspends the job, naming the drive; an approved fault reset brings the
drive back (web -> jobs -> approval -> CANopen gateway -> the mock's simulated drives).

One cell for the module; every test leaves it safe, idle and with both drives healthy.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.cell.approval.drives_support import (
    drive_cell,
    drives,
    fault_reset,
    latched_alarms,
    safe,
    sign,
    sign_when_safe,
)
from tests.cell_flow import ROBOT_MODE, RUNNING, Operators, job_of, job_where, make_safe, mock_of
from tests.conftest import RunningCell, wait_for

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningCell]:
    """One simulated cell for the module."""
    with drive_cell(tmp_path_factory.mktemp("drivehold")) as running:
        yield running


def test_a_start_waits_and_a_run_is_not_approved_while_a_drive_is_faulted(
    cell: RunningCell,
) -> None:
    mock = mock_of(cell)
    make_safe(cell)
    with Operators.of(cell) as operators:
        # A start asked before the fault: its approval is refused at signing.
        created = operators.op1.post(
            "/api/jobs", json={"id": "DRV-1", "program": 1, "runs_planned": 2, "start": True}
        )
        assert created.status_code == 201, created.text
        pending = wait_for(
            lambda: _pending_for(operators.op1, "DRV-1"), 15, what="DRV-1's approval"
        )
        mock.inject("drive-fault", drive="gripper")
        wait_for(lambda: drives(cell)["gripper"]["condition"] == "fault", 5, what="gripper faulted")
        refused = _sign_refused_once_safe(operators, pending["id"])
        assert refused.status_code == 403, refused.text
        assert "the drives hold the cell: drive gripper in fault" in refused.text
        assert _pending_for(operators.op1, "DRV-1") is not None, "it stays pending"
        assert mock.registers(ROBOT_MODE, 1)[0] != RUNNING
        operators.op1.post("/api/jobs/DRV-1/abort", json={"reason": "test over"})

        # A start asked while it is faulted is not even asked for: the job says why it waits.
        created = operators.op1.post(
            "/api/jobs", json={"id": "DRV-2", "program": 1, "runs_planned": 2, "start": True}
        )
        assert created.status_code == 201, created.text
        waits = wait_for(
            lambda: [
                c for c in job_of(operators.op1, "DRV-2")["history"] if "waits:" in c["reason"]
            ],
            10,
            what="DRV-2 says why it waits",
        )
        assert "drive gripper in fault" in waits[0]["reason"]
        assert _pending_for(operators.op1, "DRV-2") is None
        mock.clear("drive-fault")
        fault_reset(cell, operators, "gripper")
        # Back: the waiting job asks now, and runs once approved.
        approval = wait_for(lambda: _pending_for(operators.op1, "DRV-2"), 15, what="asked")
        sign_when_safe(cell, operators.op2, approval["id"])
        wait_for(lambda: job_where(operators.op1, "DRV-2", "Ended"), 60, what="DRV-2 ended")


def _sign_refused_once_safe(operators: Operators, approval_id: str) -> httpx.Response:
    """op2 signs while the cell is safe (a refusal for a moment's unsafe read is signed again)."""
    for _ in range(3):
        wait_for(lambda: safe(operators.op2), 15, what="a safe cell")
        answer = sign(operators.op2, approval_id, "op2-sim")
        if "safety is not ok" not in answer.text:
            return answer
    raise AssertionError("refused three times: the cell was not safe")


def _pending_for(client: httpx.Client, job_id: str) -> Any:
    response = client.get("/api/approvals", params={"state": "pending"})
    mine = [a for a in response.json() if a["job_id"] == job_id]
    return mine[0] if mine else None


def _suspended_by_heartbeat_loss(cell: RunningCell, operators: Operators, job_id: str) -> Any:
    """Run a job, lose the conveyor's heartbeat mid-cycle, and return the suspended job; None
    when a safety glitch of these loaded cores (a PLC read failing) suspended it first."""
    mock = mock_of(cell)
    make_safe(cell)
    operators.run_job(cell, job_id, program=1, runs=50)
    mock.inject("drive-heartbeat-loss", drive="conveyor")
    job = wait_for(
        lambda: job_where(operators.op1, job_id, "Interrupted", "Suspended"),
        10,
        what=f"{job_id} suspended",
    )
    if "drive problem" in job["history"][-1]["reason"]:
        return job
    assert job["history"][-1]["reason"].startswith("safety trip"), job["history"][-1]
    # Not what this test is about: bring the drive back and try again.
    wait_for(lambda: not drives(cell)["conveyor"]["healthy"], 10, what="the loss seen")
    mock.clear("drive-heartbeat-loss")
    operators.op1.post(f"/api/jobs/{job_id}/abort", json={"reason": "safety glitch"})
    fault_reset(cell, operators, "conveyor")
    return None


def test_a_heartbeat_loss_mid_cycle_stops_the_robot_and_suspends_the_job(
    cell: RunningCell,
) -> None:
    mock = mock_of(cell)
    with Operators.of(cell) as operators:
        job = None
        for attempt in range(3):
            job_id = f"DRV-3-{attempt}"
            job = _suspended_by_heartbeat_loss(cell, operators, job_id)
            if job is not None:
                break
        assert job is not None, "a safety glitch suspended the job three times"
        reason = job["history"][-1]["reason"]
        assert reason.startswith("drive problem: drive conveyor heartbeat lost"), reason
        assert reason.endswith("resuming needs a fresh approval")
        wait_for(lambda: mock.registers(ROBOT_MODE, 1)[0] != RUNNING, 5, what="robot stopped")
        time.sleep(1.0)
        assert mock.registers(ROBOT_MODE, 1)[0] != RUNNING, "it stays stopped"
        assert job_where(operators.op1, job_id, "Interrupted", "Suspended")

        # Cleared at the drive, the loss stays latched until an approved fault reset.
        mock.clear("drive-heartbeat-loss")
        time.sleep(0.5)
        assert not drives(cell)["conveyor"]["healthy"]
        # Its latched alarm does not hold the fault reset: clearing its cause is what it is for.
        wait_for(
            lambda: (
                latched_alarms(operators.op1, "drive.conveyor.") == ["drive.conveyor.heartbeat"]
            ),
            5,
            what="the latched heartbeat alarm",
        )
        fault_reset(cell, operators, "conveyor")
        assert latched_alarms(operators.op1, "drive.") == []
        aborted = operators.op1.post(f"/api/jobs/{job_id}/abort", json={"reason": "test over"})
        assert aborted.status_code == 200, aborted.text
